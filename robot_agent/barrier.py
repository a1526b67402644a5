"""The barrier network h_hat(x, y) and its online (incremental) training from labelled samples.

Sign convention: h >= 0 safe, h < 0 unsafe (labels from robot_agent.sampling).

Decisions (the measurements behind them: docs/decisions.md, "Barrier learner"):
- The paper's network (2-32-32-16-16-8-1, tanh, linear output), float32, warm-started across
  calls: one learner per agent, `update` once per scan. Levenberg-Marquardt steps by default
  (robot_agent.barrier_lm): once ready, the update is judged after its first step and takes a
  second only where the first leaves the barrier untrusted (fewer untrusted steps than two always,
  and most updates take one: docs/decisions.md, "One Levenberg-Marquardt step where it is
  enough"); the paper's Adam (lr 0.01) is `optimizer = "adam"`.
- "minibatch" (default): an update's steps (Levenberg-Marquardt's, or `epochs` Adam steps of
  batch_size) draw their samples from the newest `replay_scans` scans; "full" is the paper's
  (full-batch steps on the newest scan).
- Inputs centred on the robot and scaled by 1/d_max; re-centring is exact (the first layer's bias
  absorbs the shift), and the offset and scale are exported with the weights.
- Trust is judged on the newest scan by deep false-safe rates (label < -trust_margin but h_hat >=
  0), overall and near the robot, not by sign accuracy (an untrained network is 87-91 % accurate).
  `ready` (start-up over: the robot may move) after `ready_after` trusted updates in a row.
- `fit_check`: an update is skipped when the network already fits the new scan; the scan still
  enters the replay, and the snapshot's stamp advances to it (a checked barrier is a fresh one).
- The gradient of the squared error is written by hand (no autograd graph) into one flat vector
  that a fused Adam step updates: the same numbers as autograd, about 1.7x faster.
- No background training thread: beside the solver it doubled the solve time (GIL, 2 cores).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from robot_agent.barrier_export import PAPER_LAYER_SIZES, BarrierSnapshot, n_weights
from robot_agent.barrier_lm import forward_with_inputs, lm_step
from robot_agent.barrier_settings import BarrierSettings, TrainStats
from robot_agent.sampling import Samples

__all__ = ["BarrierLearner", "BarrierNet", "BarrierSettings", "BarrierSnapshot", "TrainStats"]

#: Levenberg-Marquardt's damping before its first step (it adapts from there).
_INITIAL_DAMPING = 0.1
#: Samples per Levenberg-Marquardt step: a step solves a system this size (its cost grows with
#: the cube; 512 took a step 2-3x longer, 128 trusted fewer updates: docs/decisions.md).
_LM_BATCH_SIZE = 256
#: Levenberg-Marquardt steps per update once ready, at most (the second only where the first left
#: the barrier untrusted). Each costs about what 5 Adam steps of 512 samples cost; 2 fit as well
#: as 20 Adam steps, and 3 (tighter still) lost doorways in the robust suite (docs/decisions.md,
#: "Levenberg-Marquardt on 25 samples a ray").
_LM_STEPS = 2
#: Levenberg-Marquardt steps per start-up update (ready came after 7-8 updates on the bench).
_LM_STARTUP_STEPS = 5


class BarrierNet(torch.nn.Module):
    """Fully connected, tanh on every hidden layer, linear output; float32."""

    def __init__(self, layer_sizes: tuple[int, ...] = PAPER_LAYER_SIZES) -> None:
        super().__init__()
        n_weights(layer_sizes)
        self.layer_sizes = tuple(layer_sizes)
        self.linears = torch.nn.ModuleList(
            torch.nn.Linear(n_in, n_out) for n_in, n_out in zip(layer_sizes[:-1], layer_sizes[1:])
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # addmm rather than calling the modules: ~10% less per Adam step on this tiny network
        for linear in self.linears[:-1]:
            x = torch.addmm(linear.bias, x, linear.weight.t()).tanh_()
        last = self.linears[-1]
        return torch.addmm(last.bias, x, last.weight.t())[:, 0]

    def flat_weights(self) -> np.ndarray:
        """Every layer's weight (out x in, row-major) then bias, float64: the export order."""
        with torch.no_grad():
            return np.concatenate(
                [t.detach().double().numpy().ravel() for lin in self.linears for t in (lin.weight, lin.bias)]
            )


class BarrierLearner:
    """Online learner of h_hat: `update(samples, stamp)` per scan, warm-started across calls.

    Until the first time it is trusted the learner is in start-up (`ready` is False) and the robot
    must not move; `trusted` tells whether the newest update met the thresholds.
    """

    def __init__(self, settings: BarrierSettings = BarrierSettings()) -> None:
        self.settings = settings
        self._generator = torch.Generator().manual_seed(settings.seed)
        self._eval_rng = np.random.default_rng(settings.seed)
        with torch.random.fork_rng(devices=[]):  # seeded weights without touching the global RNG
            torch.manual_seed(settings.seed)
            self.net = BarrierNet(settings.layer_sizes)
        self._flat, self._grad, self._layers = _flatten_parameters(self.net)
        self._adam: torch.optim.Adam | None = None  # made at the first Adam step (see _optimizer)
        self._damping = _INITIAL_DAMPING  # Levenberg-Marquardt's, carried from step to step
        self._offset = np.zeros(2)
        # per scan an (N, 3) table: global x, y, label
        self._replay: list[torch.Tensor] = []
        self._stamp = float("nan")
        self.trusted = False
        self.ready = False
        self._trusted_streak = 0
        self._check_rng = np.random.default_rng([settings.seed, 1])  # its own stream: off, nothing changes
        self._skipped_streak = 0
        self.skipped_total = 0
        #: stamp of the newest scan the network was trained on (the snapshot's may be newer: checked)
        self.trained_stamp = float("nan")
        self.epochs_total = 0
        self.epochs_to_ready: int | None = None
        self.last_stats: TrainStats | None = None
        self._exported: tuple[tuple, np.ndarray, np.ndarray] | None = None  # see snapshot()

    # -- public API ---------------------------------------------------------------------------

    def update(self, samples: Samples, stamp: float | None = None) -> TrainStats:
        """Train on a new scan's samples; returns how well h_hat fits them afterwards.

        With `fit_check` (once ready and trusted, "minibatch" only) the network is first checked
        on a subset of the samples and not trained if it already fits them (`skipped` in the
        result), at most `max_skipped_updates` times in a row. The scan still enters the replay
        buffer, and the snapshot's stamp advances to it: the barrier in use was checked against
        this scan, so its age is measured from it (`trained_stamp` keeps the newest trained one).
        """
        if len(samples) == 0:
            raise ValueError("no samples to learn from (a scan without one valid ray)")
        start = time.perf_counter()
        s = self.settings
        self._stamp = float(samples.stamp if stamp is None else stamp)
        may_skip = self._may_skip()
        self._remember(samples)  # every scan is labelled and replayed, skipped or not
        stats = self._check_fit(samples) if may_skip else None
        if stats is not None:
            self._skipped_streak += 1
            self.skipped_total += 1
        else:
            self._recenter(samples.origin)  # only before training: a skip keeps the weights as exported
            self._skipped_streak = 0
            stats = self._train_and_judge(samples)
            self.epochs_total += stats.epochs
            self.trained_stamp = self._stamp
        self.trusted = stats.trusted
        self._trusted_streak = self._trusted_streak + 1 if stats.trusted else 0
        if not self.ready and self._trusted_streak >= s.ready_after:
            self.ready = True
            self.epochs_to_ready = self.epochs_total
        stats = TrainStats(**{**stats.__dict__, "train_ms": (time.perf_counter() - start) * 1e3})
        self.last_stats = stats
        return stats

    def assess(self, samples: Samples) -> TrainStats:
        """Judge the current network on samples without training it (epochs = 0)."""
        start = time.perf_counter()
        stats = self._judge(self._judged_samples(samples), 0)
        return TrainStats(**{**stats.__dict__, "train_ms": (time.perf_counter() - start) * 1e3})

    def snapshot(self) -> BarrierSnapshot:
        """The current network with its input transform, for export and for the wire."""
        # Exported again only when the weights changed: by training, re-centring (both drop the
        # cache) or from outside (a parameter's version counter moves); a skip changes nothing.
        versions = tuple(p._version for p in self.net.parameters())
        if self._exported is None or self._exported[0] != versions:
            # the flat parameter is the export order: one conversion, not one a tensor
            self._exported = (versions, self._flat.detach().double().numpy(), self._offset.copy())
        _, weights, offset = self._exported
        return BarrierSnapshot(
            layer_sizes=self.settings.layer_sizes,
            weights=weights,
            input_offset=offset,
            input_scale=self.settings.input_scale,
            stamp=self._stamp,
        )

    def value(self, points: np.ndarray) -> np.ndarray:
        """h_hat at global points (N, 2), float64 (computed in float32)."""
        return self._h(np.atleast_2d(points))

    # -- internals ----------------------------------------------------------------------------

    def _h(self, points: np.ndarray) -> np.ndarray:
        """h_hat at global points (N, 2), float64, by the training steps' own forward pass (its
        tanh is numpy's: judging ~4,000 samples 1.1 -> 0.4 ms against the module's)."""
        return self._forward(self._inputs(torch.as_tensor(points, dtype=torch.float32)))

    def _forward(self, inputs: torch.Tensor) -> np.ndarray:
        """h_hat at network inputs (N, 2), float64 (computed in float32)."""
        with torch.no_grad():
            return forward_with_inputs(self._layers, inputs)[0][:, 0].double().numpy()

    def _train_and_judge(self, samples: Samples) -> TrainStats:
        """Train on the replay and judge the result on the new scan. A ready Levenberg-Marquardt
        barrier is judged after its first step and takes the second (on a batch of its own, judged
        again on the same samples) only if the first left it untrusted."""
        judged = self._judged_samples(samples)
        if self.settings.optimizer == "lm" and self.ready:
            self._train(1)
            stats = self._judge(judged, 1)
            if stats.trusted:
                return stats
            self._train(_LM_STEPS - 1)
            return self._judge(judged, _LM_STEPS)
        epochs = self._steps()
        self._train(epochs)
        return self._judge(judged, epochs)

    def _steps(self) -> int:
        """Optimizer steps of the next training update: start-up's or a ready barrier's."""
        s = self.settings
        if s.optimizer == "lm":
            return _LM_STEPS if self.ready else _LM_STARTUP_STEPS
        return s.epochs if self.ready else s.startup_epochs_per_call

    def _may_skip(self) -> bool:
        s = self.settings
        return (
            s.fit_check
            and s.batching == "minibatch"
            and self.ready
            and self.trusted
            and self._skipped_streak < s.max_skipped_updates
        )

    def _check_fit(self, samples: Samples) -> TrainStats | None:
        """The network judged on a random subset of samples; the stats of a skip if it fits, else None.

        Drawn: fit_check_samples of the unsafe samples, as many of those within near_radius (the
        false-safe rates judge only unsafe samples, so drawing among them estimates the rates
        with few evaluations), and as many from the whole scan for loss and accuracy, which only a
        skip reports (evaluated only then: a failed check, the trained update's, costs a third less).
        """
        s = self.settings
        k, rng = s.fit_check_samples, self._check_rng
        negative = samples.negative_labels()  # min(label, 0): the unsafe samples' labels
        unsafe = np.flatnonzero(negative < 0)
        near = unsafe[samples.distances[unsafe] <= s.near_radius]
        overall = unsafe if len(unsafe) <= k else rng.choice(unsafe, k, replace=False)
        near = near if len(near) <= k else rng.choice(near, k, replace=False)
        uniform = rng.integers(len(samples), size=k)
        h_overall, h_near = np.split(self._h(samples.points[np.concatenate([overall, near])]), [len(overall)])
        l_overall, l_near = negative[overall], negative[near]
        deep_fsr = _false_safe_rate(h_overall, l_overall < -s.trust_margin)
        deep_fsr_near = _false_safe_rate(h_near, l_near < -s.trust_margin)
        if (
            deep_fsr > s.fit_tolerance * s.max_false_safe_rate
            or deep_fsr_near > s.fit_tolerance * s.max_false_safe_rate_near
        ):
            return None
        h_uniform, l_uniform = self._h(samples.points[uniform]), samples.labels_at(uniform)  # a skip's loss, accuracy
        return TrainStats(
            loss=float(np.mean((h_uniform - l_uniform) ** 2)),
            accuracy=float(np.mean((h_uniform >= 0) == (l_uniform >= 0))),
            false_safe_rate=_false_safe_rate(h_overall, l_overall < 0),
            false_safe_rate_near=_false_safe_rate(h_near, l_near < 0),
            deep_false_safe_rate=deep_fsr,
            deep_false_safe_rate_near=deep_fsr_near,
            epochs=0,
            train_ms=0.0,
            trusted=True,
            skipped=True,
        )

    def _remember(self, samples: Samples) -> None:
        """Label the scan in full and put it into the replay buffer."""
        s = self.settings
        self._replay = (self._replay + [self._table(samples)])[-(s.replay_scans if s.batching == "minibatch" else 1) :]

    def _table(self, samples: Samples) -> torch.Tensor:
        """(n, 3) float32 rows of the training table: global x, y, label."""
        labels = torch.as_tensor(samples.labels, dtype=torch.float32)
        return torch.cat([torch.as_tensor(samples.points, dtype=torch.float32), labels[:, None]], 1)

    def _draw(self, steps: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """steps batches of `size` replay rows drawn at random (steps x size x 3: x, y, label), and
        their network inputs (steps x size x 2)."""
        n = sum(len(entry) for entry in self._replay)
        batches = self._batches(torch.randint(n, (steps, min(size, n)), generator=self._generator))
        return batches, self._inputs(batches[..., :2])

    def _batches(self, draws: torch.Tensor) -> torch.Tensor:
        """The replay rows drawn (indices into the scans one after the other), (*draws.shape, 3)."""
        table = torch.cat(self._replay) if len(self._replay) > 1 else self._replay[0]
        return table[draws]  # one gather per update, then only the drawn points are transformed

    def _inputs(self, points: torch.Tensor) -> torch.Tensor:
        offset = torch.as_tensor(self._offset, dtype=torch.float32)
        return (points - offset) * self.settings.input_scale

    def _recenter(self, origin: np.ndarray) -> None:
        """Move the input offset to origin without changing the function: the first bias absorbs it.

        W ((p - o_new) s) + b' = W ((p - o_old) s) + b  <=>  b' = b + s W (o_new - o_old).
        In numpy on the first layer's views (a fifth of torch's per-operation cost on a 32 x 2 layer),
        the same float64 product rounded to float32 as torch's.
        """
        shift = np.asarray(origin, dtype=np.float64) - self._offset
        self._exported = None  # numpy moves no parameter's version counter: the export cache goes here
        first = self._layers[0]
        bias = first.bias.numpy()
        moved = (first.weight.numpy().astype(np.float64) @ shift).astype(np.float32)  # W (o_new - o_old)
        bias += np.float32(self.settings.input_scale) * moved
        self._offset = np.asarray(origin, dtype=np.float64).copy()

    def _train(self, epochs: int) -> None:
        s = self.settings
        self._exported = None
        if s.optimizer == "lm":
            self._train_lm(epochs)
            return
        if s.batching == "minibatch":
            batches, inputs = self._draw(epochs, s.batch_size)
        else:
            table = self._replay[0]
            batches = table[None].expand(epochs, *table.shape)
            inputs = self._inputs(table[:, :2])[None].expand(epochs, len(table), 2)
        with torch.no_grad():
            for epoch in range(epochs):
                _mse_gradient(self._layers, inputs[epoch], batches[epoch][:, 2])
                self._optimizer().step()

    def _optimizer(self) -> torch.optim.Adam:
        """Adam over the flat parameter, made when first needed: building it imports torch's compiler
        stack (1.7 s, 70 MB and 117,000 objects for the collector to scan), which "lm" never uses.
        Adam is elementwise: one fused step over the flat vector is the per-layer Adam, cheaper."""
        if self._adam is None:
            self._adam = torch.optim.Adam([self._flat], lr=self.settings.learning_rate, fused=True)
        return self._adam

    def _train_lm(self, steps: int) -> None:
        """steps Levenberg-Marquardt steps, each on its own draw of _LM_BATCH_SIZE replay rows."""
        batches, inputs = self._draw(steps, _LM_BATCH_SIZE)
        with torch.no_grad():
            for step in range(steps):
                self._damping = lm_step(self._layers, inputs[step], batches[step][:, 2], self._damping)

    def _judged_samples(self, samples: Samples) -> _JudgedSamples:
        """The samples of the new scan an update is judged on, chosen once however often it is judged
        (their network inputs too: the offset stays while an update trains)."""
        s = self.settings
        idx, share = self._eval_indices(samples)
        labels = samples.labels[idx]
        near, unsafe, deep = samples.distances[idx] <= s.near_radius, labels < 0, labels < -s.trust_margin
        return _JudgedSamples(
            inputs=self._inputs(torch.as_tensor(samples.points[idx], dtype=torch.float32)),
            labels=labels,
            weights=share / share.sum(),
            safe=~unsafe,
            unsafe=unsafe,
            deep=deep,
            near_unsafe=near & unsafe,
            near_deep=near & deep,
        )

    def _judge(self, judged: _JudgedSamples, epochs: int) -> TrainStats:
        s = self.settings
        h = self._forward(judged.inputs)
        deep_fsr = _false_safe_rate(h, judged.deep)
        deep_fsr_near = _false_safe_rate(h, judged.near_deep)
        return TrainStats(
            loss=float(judged.weights @ np.square(h - judged.labels)),
            accuracy=float(judged.weights @ ((h >= 0) == judged.safe)),
            false_safe_rate=_false_safe_rate(h, judged.unsafe),
            false_safe_rate_near=_false_safe_rate(h, judged.near_unsafe),
            deep_false_safe_rate=deep_fsr,
            deep_false_safe_rate_near=deep_fsr_near,
            epochs=epochs,
            train_ms=0.0,
            trusted=deep_fsr <= s.max_false_safe_rate and deep_fsr_near <= s.max_false_safe_rate_near,
        )

    def _eval_indices(self, samples: Samples) -> tuple[np.ndarray, np.ndarray]:
        """Every unsafe sample, then a random share of the safe ones, about eval_samples in all
        and at least eval_samples / 8 safe ones.

        Returns the indices and each one's weight (how many samples it stands for): the
        false-safe rates, which only look at unsafe samples, are exact, and loss and accuracy
        remain means over the whole scan. The floor keeps them estimates where the unsafe
        samples alone exceed eval_samples (a cluttered scan): one safe sample stood for 14,000.
        """
        n = len(samples)
        if n <= self.settings.eval_samples:
            return np.arange(n), np.ones(n)
        unsafe = samples.labels < 0
        safe = np.flatnonzero(~unsafe)
        n_safe = max(self.settings.eval_samples - int(unsafe.sum()), self.settings.eval_samples // 8, 1)
        stride = max(len(safe) // n_safe, 1)
        chosen = safe[int(self._eval_rng.integers(stride)) :: stride]
        idx = np.concatenate([np.flatnonzero(unsafe), chosen])
        share = np.concatenate([np.ones(int(unsafe.sum())), np.full(len(chosen), len(safe) / max(len(chosen), 1))])
        return idx, share


@dataclass(frozen=True)
class _JudgedSamples:
    """The new scan's samples an update is judged on (BarrierLearner._eval_indices): their network
    inputs and labels, each one's weight in the scan's means (its share, normalised), and which are
    safe, unsafe, deep in the unsafe band, and unsafe or deep within near_radius of the robot."""

    inputs: torch.Tensor
    labels: np.ndarray
    weights: np.ndarray
    safe: np.ndarray
    unsafe: np.ndarray
    deep: np.ndarray
    near_unsafe: np.ndarray
    near_deep: np.ndarray


def _flatten_parameters(net: BarrierNet) -> tuple[torch.nn.Parameter, torch.Tensor, list[_Layer]]:
    """Re-seat every weight and bias of net as a view into one flat parameter (export order), and
    return it with a gradient buffer of the same layout and, per layer, the tensors a training step
    uses (weight, bias, weight transposed, and their gradients' views into the buffer)."""
    params = [t for lin in net.linears for t in (lin.weight, lin.bias)]
    flat = torch.nn.Parameter(torch.cat([t.detach().reshape(-1) for t in params]))
    flat.grad = torch.zeros_like(flat)
    layers, k = [], 0
    for lin in net.linears:
        views = {}
        for name in ("weight", "bias"):
            t = getattr(lin, name)
            setattr(lin, name, torch.nn.Parameter(flat.data[k : k + t.numel()].view(t.shape)))
            views[name] = flat.grad[k : k + t.numel()].view(t.shape)
            k += t.numel()
        weight, bias = lin.weight.detach(), lin.bias.detach()
        layers.append(_Layer(weight, bias, weight.t(), views["weight"], views["bias"]))
    return flat, flat.grad, layers


@dataclass(frozen=True)
class _Layer:
    """One linear layer's tensors for a training step: views of the flat parameter and gradient,
    seated once (every update writes them in place, so they stay valid)."""

    weight: torch.Tensor
    bias: torch.Tensor
    weight_t: torch.Tensor
    grad_weight: torch.Tensor
    grad_bias: torch.Tensor


def _mse_gradient(layers: list[_Layer], x: torch.Tensor, labels: torch.Tensor) -> None:
    """Gradient of mean((net(x) - labels)^2) into the layers' gradient views, by hand.

    The same numbers as autograd (tests compare them) at about half the per-step cost on this tiny
    network: no graph is recorded, and every product writes straight into its gradient view.
    """
    out, activations = forward_with_inputs(layers, x)
    delta = out.sub_(labels[:, None])  # (B, 1)
    delta.mul_(2.0 / len(labels))  # d loss / d out
    for i in range(len(layers) - 1, -1, -1):
        layer, a_in = layers[i], activations[i]
        torch.mm(delta.t(), a_in, out=layer.grad_weight)
        torch.sum(delta, 0, out=layer.grad_bias)
        if i:
            delta = torch.ops.aten.tanh_backward(torch.mm(delta, layer.weight), a_in)  # * (1 - a^2)


def _false_safe_rate(h: np.ndarray, unsafe: np.ndarray) -> float:
    n_unsafe = int(unsafe.sum())
    return float(np.count_nonzero(h[unsafe] >= 0) / n_unsafe) if n_unsafe else 0.0
