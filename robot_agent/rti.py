"""The NMPC-LBF problem solved by real-time iteration: a few SQP steps on the condensed QP.

IPOPT's own per-solve work is most of a solve (docs/decisions.md, "Where a solve goes"). Here each
control step linearizes the problem around the shifted previous plan and solves one dense QP in
the inputs and slacks (robot_agent.slack_qp, by quadprog), repeating from the new plan while the
true barrier condition is broken (at most `rti_iterations` times):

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

from dataclasses import dataclass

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
from robot_agent.slack_qp import SlackQp
from robot_agent.slack_qp import solve as solve_qp

GRADIENT_STEP = 1e-5  # m, central differences of the barrier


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
    """Solves NMPC-LBF by real-time iteration; one per Nmpc."""

    def __init__(self, settings: NmpcSettings, barrier: BarrierModel):
        self.s = settings  # NmpcSettings refuses state_bounds with solver rti
        self.barrier = barrier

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
        h, grad_h = (
            value_and_gradient(self.barrier, params, states[:, :2], GRADIENT_STEP)
            if s.barrier_condition
            else (None, None)
        )
        hess, grad = self._cost(states, inputs, reference, heading_weight, scale, g_mat, h)
        rows, lower = self._conditions(states, h, grad_h, tracks, g_mat)
        v_lo = -s.v_max if s.allow_reverse else 0.0
        du_lower = (np.array([v_lo, -s.w_max]) - inputs).ravel()
        du_upper = (np.array([s.v_max, s.w_max]) - inputs).ravel()
        du, status = solve_qp(SlackQp(hess, grad, rows, lower, du_lower, du_upper, s.slack_weight, n))
        ok = du is not None and bool(np.all(np.isfinite(du)))
        return (du.reshape(n, NU) if ok else np.zeros((n, NU))), status, ok

    def _sensitivities(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """G[k] = d x(k) / d u (3 x 2 Np) of the rollout, in closed form (no loop over stages).

        With A_k = I + (a0_k, a1_k, 0) e_theta^T and B_k the input Jacobian, G[k+1] = A_k G[k] +
        B_k E_k gives, for j < k (0 elsewhere): theta's row dt at w_j; x's and y's rows B_j's at v_j;
        at w_j, B_j's plus dt times the sum of a_i for j < i < k (a cumulative sum)."""
        s, n = self.s, self.s.horizon
        dt, a = s.dt, s.lookahead
        th = states[:n, 2]
        v, w = inputs[:, 0], inputs[:, 1]
        c, si = np.cos(th), np.sin(th)
        lower = np.tri(n + 1, n, -1, dtype=bool)  # [k, j]: j < k
        g_mat = np.zeros((n + 1, NX, n, NU))
        for row, (b_v, b_w, a_row) in enumerate(((c, -a * si, -v * si - a * w * c), (si, a * c, v * c - a * w * si))):
            total = np.concatenate([[0.0], np.cumsum(dt * a_row)])  # total[k] = sum of dt a_i, i < k
            g_mat[:, row, :, 0] = np.where(lower, dt * b_v, 0.0)
            g_mat[:, row, :, 1] = np.where(lower, dt * (b_w + total[:, None] - total[None, 1:]), 0.0)
        g_mat[:, 2, :, 1] = np.where(lower, dt, 0.0)
        return g_mat.reshape(n + 1, NX, NU * n)

    def _cost(self, states, inputs, reference, heading_weight, scale, g_mat, h):
        """The QP's Hessian (2 Np)^2 and gradient in du: Gauss-Newton of the NLP's cost (the slacks'
        is slack_qp's). h: the barrier along the plan (Np + 1,), for the side bias's switch (None
        without it)."""
        s, n = self.s, self.s.horizon
        qx, qy, _ = s.q_weights
        q = np.tile(np.array([scale * qx, scale * qy, heading_weight]), n)  # per row (k, i) of gk
        r = np.tile(np.array(s.r_weights), n)
        gk = g_mat[1:].reshape(NX * n, NU * n)
        weighted = gk * q[:, None]
        hess = gk.T @ weighted
        hess *= 2.0
        hess.flat[:: NU * n + 1] += 2.0 * r
        grad_u = 2.0 * (weighted.T @ (states[1:] - reference).ravel()) + 2.0 * r * inputs.ravel()
        if s.barrier_condition and s.side_bias > 0:
            active = 1.0 / (1.0 + np.exp((h[:n] - s.side_bias_h_on) / s.side_bias_h_width))
            grad_u[1::2] += s.side_bias * active
        return hess, grad_u

    def _conditions(self, states, h, grad_h, tracks, g_mat):
        """Rows of A du + s >= lower (the slacks' columns are slack_qp's): the barrier condition at
        each stage (h and its gradient along the plan given), then every track's."""
        s, n = self.s, self.s.horizon
        gp = g_mat[:, :2, :]  # (Np + 1, 2, 2 Np): the points' sensitivities
        rows = np.zeros((n * (int(s.barrier_condition) + len(tracks)), NU * n))
        lower = np.empty(len(rows))
        times = np.arange(n + 1) * s.dt
        blocks = [(grad_h, h, s.gamma)] if s.barrier_condition else []
        for track in tracks:
            g = track_distances(states[:, :2], times, track[None])[0]
            offset = states[:, :2] - (track[:2] + np.outer(times, track[2:4]))
            blocks.append((offset / np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-9)[:, None], g, s.track_gamma))
        for b, (gradients, f, gamma) in enumerate(blocks):
            block = rows[b * n : (b + 1) * n]
            df = gp[:, 0, :] * gradients[:, 0:1] + gp[:, 1, :] * gradients[:, 1:2]  # (Np + 1, 2 Np)
            block[:] = barrier_condition_values(df, gamma)
            lower[b * n : (b + 1) * n] = -barrier_condition_values(f, gamma)
        return rows, lower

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
