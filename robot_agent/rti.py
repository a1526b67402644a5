"""The NMPC-LBF problem solved by real-time iteration: a few SQP steps on the condensed QP.

IPOPT's own per-solve work is most of a solve (docs/decisions.md, "Where a solve goes"). Here each
control step linearizes the problem around the shifted previous plan and solves one dense QP in
the inputs and slacks (qpOASES), repeating from the new plan while the true barrier condition is
broken (at most `rti_iterations` times):

- condensing: the plan's states are the exact rollout of its inputs from the current state, so a
  change du of the inputs moves the states by G du (G from the model's Jacobians along the plan);
- cost: the NLP's, Gauss-Newton (its exact Hessian in the inputs; the side bias's switch held at
  the plan's h), slack weight as in the NLP;
- the barrier condition h(k+1) - (1 - gamma) h(k) + s(k) >= 0 and each tracked obstacle's, with
  h and g and their gradients at the plan's points (h's by central differences: any BarrierModel);
- bounds on v and w.

The returned plan is the rollout of the inputs, and its slack the true condition's shortfall along
it (the model's h, not the linearization), so the NMPC's acceptance rules apply unchanged.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass

import casadi
import numpy as np

from robot_agent.nmpc_model import (
    NU,
    NX,
    BarrierModel,
    NmpcSettings,
    barrier_condition_values,
    rollout,
    track_distances,
    value_and_gradient,
)

GRADIENT_STEP = 1e-5  # m, central differences of the barrier
SLACK_REGULARIZATION = 1e-9  # on the slacks' diagonal (their cost is linear)


@contextlib.contextmanager
def _stdout_silenced():
    """File descriptor 1 to /dev/null for the block (C libraries write there, not to sys.stdout)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class RtiSolution:
    """The inputs of one real-time iteration solve, their rollout and the condition's shortfall."""

    inputs: np.ndarray  # (Np, 2)
    states: np.ndarray  # (Np + 1, 3)
    slack: np.ndarray  # (Np,) max(0, -condition) along the rollout, the tracks' included
    success: bool  # every QP solved
    iterations: int
    status: str


class RtiSolver:
    """Solves NMPC-LBF by real-time iteration; one per Nmpc, QPs built once per track count."""

    def __init__(self, settings: NmpcSettings, barrier: BarrierModel, n_tracks: int):
        self.s = settings  # NmpcSettings refuses state_bounds with solver rti
        self.barrier = barrier
        self._qps = {k: self._qp(k) for k in sorted({0, n_tracks})}

    def _qp(self, n_tracks: int) -> casadi.Function:
        n = self.s.horizon
        nz, na = 3 * n, n * (int(self.s.barrier_condition) + n_tracks)
        h = casadi.Sparsity.dense(nz, nz)
        a = casadi.Sparsity.dense(na, nz)
        options = {"printLevel": "none", "sparse": False, "error_on_fail": False, "enableRegularisation": True}
        with _stdout_silenced():  # qpOASES prints its copyright notice when a problem is made
            return casadi.conic(f"rti_{n_tracks}", "qpoases", {"h": h, "a": a}, options)

    def solve(
        self,
        state: np.ndarray,
        reference: np.ndarray,
        barrier_params: np.ndarray,
        heading_weight: float,
        position_weight_scale: float,
        tracks: np.ndarray,
        inputs: np.ndarray,
    ) -> RtiSolution:
        """From `inputs` (the warm start, (Np, 2)), up to rti_iterations SQP steps."""
        s = self.s
        inputs = np.array(inputs, dtype=float)
        states = rollout(state, inputs, s.dt, s.lookahead)
        status, iterations, solved, slack = "", 0, True, None
        while iterations < s.rti_iterations and (slack is None or slack.max() > 1e-6):
            iterations += 1
            step, status, solved = self._step(
                states, inputs, reference, barrier_params, heading_weight, position_weight_scale, tracks
            )
            if not solved:
                break
            inputs = inputs + step
            states = rollout(state, inputs, s.dt, s.lookahead)
            slack = self._shortfall(states, barrier_params, tracks)
        if slack is None:  # the first QP failed: the warm start's own shortfall
            slack = self._shortfall(states, barrier_params, tracks)
        return RtiSolution(inputs, states, slack, solved, iterations, status)

    # ---- one SQP step ----------------------------------------------------------------------------

    def _step(self, states, inputs, reference, params, heading_weight, scale, tracks):
        """The QP's step du along the plan: (du (Np, 2), status, solved)."""
        s, n = self.s, self.s.horizon
        g_mat = self._sensitivities(states, inputs)  # (Np + 1, 3, 2 Np)
        hess, grad = self._cost(states, inputs, reference, heading_weight, scale, g_mat, params)
        rows, lower = self._conditions(states, params, tracks, g_mat)
        v_lo = -s.v_max if s.allow_reverse else 0.0
        lbx = np.concatenate([(np.array([v_lo, -s.w_max]) - inputs).ravel(), np.zeros(n)])
        ubx = np.concatenate([(np.array([s.v_max, s.w_max]) - inputs).ravel(), np.full(n, np.inf)])
        qp = self._qps[len(tracks)]
        out = qp(h=hess, g=grad, a=rows, lba=lower, uba=np.full(len(lower), np.inf), lbx=lbx, ubx=ubx)
        stats = qp.stats()
        z = np.asarray(out["x"]).ravel()
        ok = bool(stats.get("success", False)) and np.all(np.isfinite(z))
        return z[: NU * n].reshape(n, NU), str(stats.get("return_status", "")), ok

    def _sensitivities(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """G[k] = d x(k) / d u (3 x 2 Np) of the rollout: G[0] = 0, G[k+1] = A_k G[k] + B_k E_k."""
        s, n = self.s, self.s.horizon
        dt, a = s.dt, s.lookahead
        g_mat = np.zeros((n + 1, NX, NU * n))
        for k in range(n):
            th = states[k, 2]
            v, w = inputs[k]
            c, si = np.cos(th), np.sin(th)
            a_k = np.eye(NX)
            a_k[0, 2] = dt * (-v * si - a * w * c)
            a_k[1, 2] = dt * (v * c - a * w * si)
            b_k = dt * np.array([[c, -a * si], [si, a * c], [0.0, 1.0]])
            g_mat[k + 1] = a_k @ g_mat[k]
            g_mat[k + 1][:, NU * k : NU * (k + 1)] += b_k
        return g_mat

    def _cost(self, states, inputs, reference, heading_weight, scale, g_mat, params):
        """The QP's Hessian (3 Np)^2 and gradient in z = (du, s): Gauss-Newton of the NLP's cost."""
        s, n = self.s, self.s.horizon
        qx, qy, _ = s.q_weights
        q = np.array([scale * qx, scale * qy, heading_weight])
        r = np.tile(np.array(s.r_weights), n)
        error = states[1:] - reference  # (Np, 3)
        gk = g_mat[1:]  # (Np, 3, 2 Np)
        weighted = gk * q[None, :, None]
        hess_u = 2.0 * np.einsum("kia,kib->ab", gk, weighted) + 2.0 * np.diag(r)
        grad_u = 2.0 * np.einsum("kia,ki->a", weighted, error) + 2.0 * r * inputs.ravel()
        if s.barrier_condition and s.side_bias > 0:
            h_now = self.barrier.evaluate(params, states[:n, :2])
            active = 1.0 / (1.0 + np.exp((h_now - s.side_bias_h_on) / s.side_bias_h_width))
            grad_u[1::2] += s.side_bias * active
        hess = np.zeros((3 * n, 3 * n))
        hess[: NU * n, : NU * n] = hess_u
        hess[NU * n :, NU * n :] = SLACK_REGULARIZATION * np.eye(n)
        grad = np.concatenate([grad_u, np.full(n, s.slack_weight)])
        return hess, grad

    def _conditions(self, states, params, tracks, g_mat):
        """Rows of A z >= lower: the barrier condition at each stage, then every track's."""
        s, n = self.s, self.s.horizon
        gp = g_mat[:, :2, :]  # (Np + 1, 2, 2 Np): the points' sensitivities
        slack = np.eye(n)
        blocks, lowers = [], []
        if s.barrier_condition:
            h, grad = value_and_gradient(self.barrier, params, states[:, :2], GRADIENT_STEP)
            blocks.append(self._condition_rows(grad, gp, s.gamma, slack))
            lowers.append(-barrier_condition_values(h, s.gamma))
        times = np.arange(n + 1) * s.dt
        for track in tracks:
            g = track_distances(states[:, :2], times, track[None])[0]
            centres = track[:2] + np.outer(times, track[2:4])
            offset = states[:, :2] - centres
            grad = offset / np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-9)[:, None]
            blocks.append(self._condition_rows(grad, gp, s.track_gamma, slack))
            lowers.append(-barrier_condition_values(g, s.track_gamma))
        if not blocks:
            return np.zeros((0, 3 * n)), np.zeros(0)
        return np.vstack(blocks), np.concatenate(lowers)

    @staticmethod
    def _condition_rows(gradients, gp, gamma, slack) -> np.ndarray:
        """d/dz of c(k) = f(k+1) - (1 - gamma) f(k) + s(k), f's gradient at each point given."""
        df = np.einsum("ki,kia->ka", gradients, gp)  # (Np + 1, 2 Np)
        return np.hstack([barrier_condition_values(df, gamma), slack])

    def _shortfall(self, states: np.ndarray, params, tracks: np.ndarray) -> np.ndarray:
        """max(0, -condition) per stage along the plan, over the barrier's and every track's."""
        s, n = self.s, self.s.horizon
        short = np.zeros(n)
        if s.barrier_condition:
            h = np.asarray(self.barrier.evaluate(params, states[:, :2]))
            short = np.maximum(short, -barrier_condition_values(h, s.gamma))
        if len(tracks):
            g = track_distances(states[:, :2], np.arange(n + 1) * s.dt, tracks)
            short = np.maximum(short, np.max(-barrier_condition_values(g.T, s.track_gamma), axis=1))
        return np.maximum(short, 0.0)
