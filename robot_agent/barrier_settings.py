"""What the barrier learner is configured by and what an update reports: BarrierSettings and
TrainStats, apart from the learner (robot_agent.barrier) so that a process that only passes them
on, the agent with its learner in a process of its own, does not import torch (200 MB and 2 s of
start-up a process: docs/decisions.md, "The agent without torch")."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from robot_agent.barrier_export import PAPER_LAYER_SIZES, n_weights

__all__ = ["BarrierSettings", "Batching", "Optimizer", "TrainStats"]

Batching = Literal["minibatch", "full"]
Optimizer = Literal["adam", "lm"]


@dataclass(frozen=True)
class BarrierSettings:
    """The network and how it learns. Network, optimizer and epochs default to the paper's."""

    layer_sizes: tuple[int, ...] = PAPER_LAYER_SIZES
    """Network layer sizes, input (2) to output (1).
    In neurons."""
    learning_rate: float = 0.01
    """Adam's learning rate."""
    epochs: int = 20
    """Adam steps per update once the barrier is ready.
    "full": each step is the whole newest scan; "minibatch": batch_size samples from the replay buffer."""
    batching: Batching = "minibatch"
    """Training: recent-scan replay, or full (the paper's).
    "minibatch" draws from a replay of recent scans; "full" trains on the newest scan, as the paper does.
    "full" trains on the whole newest scan."""
    batch_size: int = 512
    """Samples per Adam step in "minibatch" mode."""
    optimizer: Optimizer = "lm"
    """Training steps: Levenberg-Marquardt, or Adam.
    "lm": Levenberg-Marquardt steps of 256 samples, 5 in start-up, then 1 or 2 (robot_agent.barrier);
    "adam": epochs steps of batch_size samples (the paper's optimizer)."""
    replay_scans: int = 4
    """Newest scans minibatches are drawn from.
    "minibatch" samples come from this many of the newest scans (1: the newest only)."""
    input_scale: float = 1.0 / 1.5
    """Network input scale, 1/m.
    The input is (p - offset) * input_scale.
    1 / d_max maps the samples to the unit disc."""
    startup_epochs_per_call: int = 20
    """Adam steps per update in start-up.
    Start-up lasts until the barrier is ready.
    It bounds each call's time while the robot waits."""
    trust_margin: float = 0.05
    """Depth in the unsafe band that counts against trust, m.
    A false safe deeper than this in the band counts against trust.
    Shallower false safes (label >= -trust_margin) still leave the body clear, and every smooth fit
    errs there."""
    max_false_safe_rate: float = 0.05
    """Largest deep false-safe share of a trusted update.
    The share of the deep unsafe samples with h_hat >= 0 at which an update is still trusted."""
    max_false_safe_rate_near: float = 0.02
    """The same, for samples within near_radius.
    The share of the deep unsafe samples within near_radius of the robot."""
    ready_after: int = 3
    """Trusted updates in a row that end start-up.
    After them the barrier is ready.
    Several, so that one lucky pass does not end it."""
    near_radius: float = 0.5
    """Radius around the robot of the near false-safe rate, m.
    It covers the region the plan can reach in one horizon, with margin."""
    eval_samples: int = 1024
    """About how many samples an update is judged on.
    Of the newest scan's samples; the number bounds the cost of judging it.
    Every unsafe one, then every k-th safe one from a seeded random start: trust, which only the
    unsafe ones decide, does not depend on it; the loss and accuracy are estimates from the safe ones."""
    fit_check: bool = True
    """Skip an update when the network fits the new scan.
    Only once the barrier is ready and trusted.
    "minibatch" only; the check uses a few hundred samples, and a skip counts as fresh (the
    snapshot takes the scan's stamp). False trains on every scan."""
    fit_check_samples: int = 256
    """Samples per part of the fit check.
    The parts: unsafe, unsafe near the robot, and random ones."""
    fit_tolerance: float = 0.5
    """Fit check's share of the trust thresholds, in (0, 1].
    The fraction of the trust thresholds the fit check's rates may reach.
    Below 1, so that a subset's noise still leaves the whole scan within the trust thresholds."""
    max_skipped_updates: int = 3
    """Most updates skipped in a row by the fit check.
    Then the scan is trained on whatever the check says.
    So the weights never lag the scans by more than this many."""
    seed: int = 0
    """Seed of the initial weights and the mini-batches.
    A run is reproducible."""

    def __post_init__(self) -> None:
        if self.batching not in ("minibatch", "full"):
            raise ValueError(f"batching must be 'minibatch' or 'full', got {self.batching!r}")
        if self.optimizer not in ("adam", "lm"):
            raise ValueError(f"optimizer must be 'adam' or 'lm', got {self.optimizer!r}")
        counts = (
            self.epochs,
            self.batch_size,
            self.replay_scans,
            self.startup_epochs_per_call,
            self.ready_after,
            self.fit_check_samples,
        )
        if min(counts) < 1:
            raise ValueError(
                "epochs, batch_size, replay_scans, startup_epochs_per_call, ready_after, fit_check_samples must be >= 1"
            )
        if self.max_skipped_updates < 0 or not 0 < self.fit_tolerance <= 1:
            raise ValueError("max_skipped_updates must be >= 0 and fit_tolerance in (0, 1]")
        n_weights(self.layer_sizes)  # validates the sizes


@dataclass(frozen=True)
class TrainStats:
    """One update, judged on the newest scan's samples after training."""

    loss: float
    """Mean squared error of h_hat against the labels."""
    accuracy: float
    """Share of samples where sign(h_hat) agrees with sign(label) (>= 0 counted safe)."""
    false_safe_rate: float
    """Share of unsafe samples (label < 0) with h_hat >= 0; 0 when there are none."""
    false_safe_rate_near: float
    """The same over the unsafe samples within near_radius of the robot."""
    deep_false_safe_rate: float
    """Share of the deep unsafe samples (label < -trust_margin) with h_hat >= 0: what trust uses."""
    deep_false_safe_rate_near: float
    """The same within near_radius of the robot."""
    epochs: int
    """Optimizer steps taken in this update (Adam or Levenberg-Marquardt)."""
    train_ms: float
    """Wall time of this update (training and judging), milliseconds."""
    trusted: bool
    """Whether the barrier met the trust thresholds after this update."""
    skipped: bool = False
    """The network already fitted the scan (BarrierSettings.fit_check): not trained, and the figures
    above are estimates from the check's samples (loss and accuracy from its random share)."""
