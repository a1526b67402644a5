"""The paper's NMPC-LBF problem in CasADi, built once per process and solved every control step.

State x = (px, py, theta) of the look-ahead point p = axle + a (cos theta, sin theta); the
modified unicycle x(k+1) = x(k) + f(x(k), u(k)) Ts with u = (v, w) is the exact kinematics of that
point. Multiple shooting: states and inputs are decision variables, laid out stage by stage
[x0, u0, s0, x1, u1, s1, ..., xNp] so fatrop can exploit the structure.

The discrete barrier condition holds at every step k = 0..Np-1:
    h_hat(p(k+1)) - h_hat(p(k)) + gamma h_hat(p(k)) + s(k) >= 0,  s(k) >= 0,
with p(k+1) written as the function of (x(k), u(k)) it is, so the condition is local to stage k
(fatrop needs that; the terminal stage carries no slack). The slack has a heavy L1 weight; a hard
condition is locally infeasible on a few percent of steps when h_hat is slightly negative at the
robot.

Moving obstacles (track_slots > 0): per tracked obstacle j, with centre c_j + v_j t predicted at
constant velocity and radius R_j (its own plus delta), g_j(k) = |p(k) - c_j - v_j k Ts| - R_j and
    g_j(k+1) - g_j(k) + track_gamma g_j(k) + s(k) >= 0
at every stage, with the same slack. The learned barrier is a snapshot of the world as the last
scan saw it; this condition is what lets the plan step out of an obstacle's way instead of
fleeing along its path. Unused slots are discs of radius 0 a kilometre away.

Cost: sum_k ||x(k) - x_ref||_Q^2 + ||u(k)||_R^2 + slack_weight * s(k), plus, where enabled, a small
deadlock-breaking side bias (see NmpcSettings.side_bias) that prefers turning right where the
barrier is close to active. The state cost runs over x(1)..x(Np) (x(0) is fixed, so the paper's
k = 0 term is a constant; the terminal state is added so the last input is not free).

Speed (measured): the network is evaluated once, batched over all 2 Np points (a few dense MX
matrix nodes; 2 Np separate calls made the Hessian ~5x slower, 50 ms a solve), and the stage
dynamics and cost are SX functions mapped over the horizon. SX for the whole problem (expand)
was 3-5x slower, jit compilation took 15 s for no gain. IPOPT warm-started with the previous
primal-dual solution beat fatrop (which restarts its duals, ~9 iterations) on the bench sequence:
solve p50/p95 8.4/10.1 ms vs 14.8/20.6 ms. Each IPOPT iteration costs ~1 ms, so the tail is the
iteration count: with the monotone barrier parameter 4 iterations median, 10 at p95 (15 max);
the adaptive one (mu_strategy) and stopping at the first acceptable iterate that is feasible to
1e-6 take 2 median, 5 at p95 (9 max): bench solve p50/p95 7.1-7.3/13.5-14.9 -> 5.0/7.9-8.1 ms,
no fallback; the four closed-loop scenarios unchanged (all reached, no collision, no fallback).
Tried and dropped (more iterations in the tail): duals shifted one stage like the primal guess,
nlp_scaling_method none, mu_oracle loqo or probing; mu_init 1e-2 and acceptable_tol 1e-2 gained
nothing.

The barrier is pluggable (`BarrierModel`): anything that writes h for a 2 x N batch of points as a
CasADi expression of an NLP parameter vector, and evaluates the same h in numpy. The learned
network (`NetworkBarrier`, the default) is one; robot_agent.scan_barrier's smooth distance to the
scan's returns is another. The solver is built once per model; each step only the parameter
vector changes.

Parameters: current state, reference, heading weight and the barrier's parameters (the network's
weights, or the scan's returns), so the solver is never rebuilt. Failures never reach the robot:
a failed or unusable solve resets the warm start and falls back to the shifted previous plan if
it still satisfies the condition under the current barrier, else brakes; a solve that kept its
condition only with more than slack_tolerance of slack brakes (fallback "slack_brake"), unless a
tracked obstacle, as predicted, would reach the robot standing still within the horizon (then the
solve's evading plan is applied: braking in a disc's path was hit, standard moving/000).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import casadi
import numpy as np

from robot_agent import barrier_export
from robot_agent.settings import NmpcSettings

NX, NU = 3, 2
FALLBACK_NONE, FALLBACK_SHIFTED, FALLBACK_BRAKE = "", "shifted_plan", "brake"
FALLBACK_SLACK = "slack_brake"  # converged, but only by giving up the barrier condition (slack_tolerance)
_UNUSABLE = 1e3  # any state or input larger than this (m, rad, m/s) is a diverged iterate
_CBC_TOLERANCE = 1e-4  # a plan "satisfies the condition" up to this, in barrier units


@dataclass(frozen=True)
class NmpcResult:
    """One solve: the command to apply (always finite, within bounds) and the plan behind it."""

    command: tuple[float, float]
    states: np.ndarray  # (Np+1, 3) predicted look-ahead point states
    inputs: np.ndarray  # (Np, 2)
    success: bool  # the solver converged and its iterate was usable
    status: str
    iterations: int
    solve_ms: float
    max_slack: float
    min_predicted_h: float  # min of h_hat over the plan's states (nan without a barrier)
    fallback: str  # "", "shifted_plan" or "brake"


def lookahead_state(axle_x: float, axle_y: float, theta: float, a: float) -> np.ndarray:
    """The modified unicycle's state (px, py, theta) for an axle-centre pose."""
    return np.array([axle_x + a * math.cos(theta), axle_y + a * math.sin(theta), theta])


def model_step(state: np.ndarray, u: np.ndarray, dt: float, a: float) -> np.ndarray:
    """x(k+1) = x(k) + f(x(k), u(k)) dt, the paper's Eq. (1), in numpy (rows or one state)."""
    th = state[..., 2]
    v, w = u[..., 0], u[..., 1]
    step = np.stack([v * np.cos(th) - a * w * np.sin(th), v * np.sin(th) + a * w * np.cos(th), w], axis=-1)
    return state + dt * step


def rollout(state: np.ndarray, inputs: np.ndarray, dt: float, a: float) -> np.ndarray:
    """States (N+1, 3) from a start state and inputs (N, 2): model_step in plain floats (a numpy
    call per step cost ~8 us each, a tenth of a millisecond per solve)."""
    x, y, th = (float(v) for v in np.asarray(state, dtype=float).reshape(NX))
    states = [(x, y, th)]
    for v, w in np.asarray(inputs, dtype=float).reshape(-1, NU).tolist():
        c, s = math.cos(th), math.sin(th)
        x, y, th = x + dt * (v * c - a * w * s), y + dt * (v * s + a * w * c), th + dt * w
        states.append((x, y, th))
    return np.array(states)


def barrier_condition_values(h: np.ndarray, gamma: float) -> np.ndarray:
    """h(k+1) - h(k) + gamma h(k) for k = 0..N-1 from h over N+1 states."""
    return h[1:] - (1.0 - gamma) * h[:-1]


#: A tracked obstacle's row in the NMPC's parameters: centre x, y (now), velocity vx, vy, radius R
#: (the obstacle's plus delta). An unused slot is a disc of radius 0 far away (INACTIVE_TRACK_OFFSET).
TRACK_FIELDS = 5
INACTIVE_TRACK_OFFSET = 1e3


def track_distances(points: np.ndarray, times: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """g = |p - (c + v t)| - R for every track (K, 5) at points (N, 2) at times (N,): (K, N)."""
    tracks = np.asarray(tracks, dtype=float).reshape(-1, TRACK_FIELDS)
    cx = tracks[:, 0:1] + tracks[:, 2:3] * times[None, :]
    cy = tracks[:, 1:2] + tracks[:, 3:4] * times[None, :]
    return np.hypot(points[None, :, 0] - cx, points[None, :, 1] - cy) - tracks[:, 4:5]


def inactive_tracks(state: np.ndarray, count: int) -> np.ndarray:
    """`count` unused track rows: radius 0, INACTIVE_TRACK_OFFSET m beside the state, at rest."""
    rows = np.zeros((count, TRACK_FIELDS))
    rows[:, 0] = state[0] + INACTIVE_TRACK_OFFSET
    rows[:, 1] = state[1]
    return rows


def batched_barrier(layer_sizes: Sequence[int], points: casadi.MX, params: casadi.MX) -> casadi.MX:
    """h_hat at the columns of points (2 x N) as a 1 x N row, in barrier_export's parameter layout
    (each layer's weight out x in row-major then bias; then offset_x, offset_y, scale)."""
    sizes = tuple(layer_sizes)
    n_points = points.shape[1]
    ones = casadi.DM.ones(1, n_points)
    a = (points - casadi.mtimes(params[-3:-1], ones)) * params[-1]
    k = 0
    for layer, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = casadi.reshape(params[k : k + n_out * n_in], n_in, n_out).T
        k += n_out * n_in
        b = params[k : k + n_out]
        k += n_out
        a = casadi.mtimes(w, a) + casadi.mtimes(b, ones)
        if layer != len(sizes) - 2:
            a = casadi.tanh(a)
    return a


@runtime_checkable
class BarrierModel(Protocol):
    """A barrier h(p) (h >= 0 safe) that the NMPC can constrain: h as a CasADi expression whose
    parameters are NLP parameters (so the solver is built once), and the same h in numpy (for the
    fallback's check, diagnostics and tests)."""

    @property
    def n_params(self) -> int:
        """Length of the parameter vector."""

    def casadi_batch(self, points: casadi.MX, params: casadi.MX) -> casadi.MX:
        """h at the columns of points (2 x N) as a 1 x N row; params an n_params x 1 symbol."""

    def evaluate(self, params: np.ndarray, points: np.ndarray) -> np.ndarray:
        """h at points (N, 2) in numpy float64 for a parameter vector: (N,)."""


@dataclass(frozen=True)
class NetworkBarrier:
    """The learned barrier network h_hat (the paper's), parameters in barrier_export's layout."""

    layer_sizes: tuple[int, ...] = barrier_export.PAPER_LAYER_SIZES

    @property
    def n_params(self) -> int:
        return barrier_export.n_parameters(self.layer_sizes)

    def casadi_batch(self, points: casadi.MX, params: casadi.MX) -> casadi.MX:
        return batched_barrier(self.layer_sizes, points, params)

    def evaluate(self, params: np.ndarray, points: np.ndarray) -> np.ndarray:
        return barrier_export.evaluate_parameters(self.layer_sizes, params, points)


#: Solver "sqp": its iteration cap, and the QP's (qrqp) within an iteration. Warm-started it needs 2-3
#: iterations of a few active-set changes each; a solve that needs more is left to IPOPT.
SQP_MAX_ITERATIONS = 10
QRQP_MAX_ITERATIONS = 200


def _solver_options(s: NmpcSettings, solver: str, equality: list[bool]) -> dict:
    """CasADi nlpsol options of `solver` ("ipopt", "sqp" or "fatrop") for the NMPC's NLP."""
    if solver == "fatrop":
        return {
            "structure_detection": "auto",
            "equality": equality,
            "print_time": False,
            "fatrop": {"print_level": 0, "max_iter": s.max_iterations, "tol": s.tolerance, "mu_init": 1e-1},
        }
    if solver == "sqp":
        return {
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "max_iter": min(s.max_iterations, SQP_MAX_ITERATIONS),
            "tol_pr": 1e-6,  # feasible to 1e-6, as IPOPT's acceptable iterate
            "tol_du": s.tolerance,
            "error_on_fail": False,
            "calc_lam_p": False,
            "qpsol": "qrqp",
            "qpsol_options": {
                "print_iter": False,
                "print_header": False,
                "error_on_fail": False,
                "max_iter": QRQP_MAX_ITERATIONS,
            },
        }
    return {
        "print_time": False,
        "calc_lam_p": False,  # the parameters' multipliers are never used
        "ipopt": {
            "print_level": 0,
            "sb": "yes",
            "max_iter": s.max_iterations,
            "tol": s.tolerance,
            "acceptable_tol": 10 * s.tolerance,
            "warm_start_init_point": "yes",
            "warm_start_bound_push": 1e-6,
            "warm_start_mult_bound_push": 1e-6,
            "mu_init": 1e-3,
            # Warm-started, the adaptive barrier parameter needs 2 iterations where the
            # monotone one needed 4 (p95 5 vs 10), and one acceptable iterate ends the
            # solve, but only one that is feasible to 1e-6 (dynamics and barrier condition).
            "mu_strategy": "adaptive",
            "acceptable_iter": 1,
            "acceptable_constr_viol_tol": 1e-6,
            # MUMPS without its scaling and permuting scaling of the KKT matrix: the same iterates
            # (commands within 2e-14 over 668 replayed crossing/000 solves), 0.91x the solve time
            "mumps_scaling": 0,
            "mumps_permuting_scaling": 0,
        },
    }


@dataclass(frozen=True)
class _Problem:
    """One built NLP: its solver, constraint bounds and how many tracked-obstacle slots it has."""

    solver: casadi.Function
    lbg: np.ndarray
    ubg: np.ndarray
    n_tracks: int
    rescue: casadi.Function | None = None  # with solver "sqp": IPOPT on the same NLP, for its failures

    @property
    def ng(self) -> int:
        return len(self.lbg)


class Nmpc:
    """The NMPC-LBF solver for one robot. Build once; call `solve` every step.

    barrier: a BarrierModel, or the layer sizes of a learned network (NetworkBarrier).
    """

    def __init__(
        self,
        settings: NmpcSettings,
        barrier: BarrierModel | Sequence[int] = barrier_export.PAPER_LAYER_SIZES,
    ):
        self.settings = settings
        if not isinstance(barrier, BarrierModel):
            barrier = NetworkBarrier(tuple(int(n) for n in barrier))
        self.barrier = barrier
        #: the network's layer sizes for the learned barrier, None for another model
        self.layer_sizes: tuple[int, ...] | None = getattr(barrier, "layer_sizes", None)
        self.n_barrier_params = int(barrier.n_params)
        self.fallbacks = 0
        self.solver_failures = 0
        self.rescues = 0  # solver "sqp": solves IPOPT took over
        #: tracked moving obstacles the problem can take (track_slots; 0 without the barrier condition)
        self.n_tracks = settings.track_slots if settings.barrier_condition else 0
        # One problem without tracks and one with every slot: in open scenes (no track) the solve
        # does not pay for unused slots (measured: control CPU p50 8.7 vs 6.7 ms with 4 idle slots).
        self._problems = {k: self._build(k) for k in sorted({0, self.n_tracks})}
        self._problem = self._problems[0]
        self.reset_warm_start()

    # ---- construction -------------------------------------------------------------------------

    def _build(self, n_tracks: int) -> _Problem:
        """The NLP with n_tracks tracked-obstacle slots, and its solver."""
        s = self.settings
        n, dt, a = s.horizon, s.dt, s.lookahead
        with_cbc = s.barrier_condition
        self.ns = 1 if with_cbc else 0

        x_c = casadi.MX.sym("x_c", NX)
        x_ref = casadi.MX.sym("x_ref", NX)
        q_theta = casadi.MX.sym("q_theta")
        q_scale = casadi.MX.sym("q_scale")
        wb = casadi.MX.sym("barrier", self.n_barrier_params)
        tp = casadi.MX.sym("tracks", TRACK_FIELDS * n_tracks)
        params = casadi.vertcat(x_c, x_ref, q_theta, q_scale, wb, tp)

        xs = [casadi.MX.sym(f"x{k}", NX) for k in range(n + 1)]
        us = [casadi.MX.sym(f"u{k}", NU) for k in range(n)]
        ss = [casadi.MX.sym(f"s{k}", self.ns) for k in range(n)]

        qx, qy, _ = s.q_weights
        rv, rw = s.r_weights
        # The stage's dynamics and cost as SX functions mapped over the horizon: one MX call node
        # each instead of thousands of scalar MX nodes (measured 2-3x faster derivatives).
        xk, uk, x1 = casadi.SX.sym("x", NX), casadi.SX.sym("u", NU), casadi.SX.sym("x1", NX)
        sk, hk, ref = casadi.SX.sym("s"), casadi.SX.sym("h"), casadi.SX.sym("ref", NX)
        qt, qs = casadi.SX.sym("qt"), casadi.SX.sym("qs")
        th = xk[2]
        x_next_expr = xk + dt * casadi.vertcat(
            uk[0] * casadi.cos(th) - a * uk[1] * casadi.sin(th),
            uk[0] * casadi.sin(th) + a * uk[1] * casadi.cos(th),
            uk[1],
        )
        dynamics = casadi.Function("dynamics", [xk, uk], [x_next_expr])
        e = x1 - ref
        stage_cost_expr = rv * uk[0] ** 2 + rw * uk[1] ** 2 + qs * (qx * e[0] ** 2 + qy * e[1] ** 2) + qt * e[2] ** 2
        if with_cbc:
            stage_cost_expr += s.slack_weight * sk
            if s.side_bias > 0:
                # deadlock breaking: prefer w < 0 (turn right) where the barrier is nearly active
                active = 1.0 / (1.0 + casadi.exp((hk - s.side_bias_h_on) / s.side_bias_h_width))
                stage_cost_expr += s.side_bias * uk[1] * active
        stage_cost = casadi.Function("stage_cost", [x1, uk, sk, hk, ref, qt, qs], [stage_cost_expr])

        x_mat = casadi.horzcat(*xs[:n])
        u_mat = casadi.horzcat(*us)
        x_next_mat = dynamics.map(n)(x_mat, u_mat)
        x_nexts = [x_next_mat[:, k] for k in range(n)]
        if with_cbc:
            # One batched network over all 2 Np points: a few dense matrix nodes instead of 2 Np
            # calls, which makes the MX Hessian about an order of magnitude cheaper.
            if s.solver == "fatrop":
                # p(k+1) as the function of stage k it is: column k depends on stage k only, so
                # fatrop sees a stage-wise structure (2 Np network points).
                h_all = self.barrier.casadi_batch(casadi.horzcat(x_mat[:2, :], x_next_mat[:2, :]), wb)
                h_now, h_next = h_all[:n], h_all[n:]
            else:
                # IPOPT needs no stage locality: the network at the Np + 1 states alone (half the work).
                h_all = self.barrier.casadi_batch(casadi.horzcat(x_mat, xs[n])[:2, :], wb)
                h_now, h_next = h_all[:n], h_all[1:]
            s_mat = casadi.horzcat(*ss)
        else:
            h_now = s_mat = casadi.DM.zeros(1, n)
        track_conditions = self._track_conditions(xs, x_mat, x_next_mat, tp, s_mat, n_tracks)
        cost = casadi.sum2(
            stage_cost.map(n)(
                casadi.horzcat(*xs[1:]), u_mat, s_mat, casadi.reshape(h_now, 1, n), x_ref, q_theta, q_scale
            )
        )

        variables, lbx, ubx = [], [], []
        constraints, lbg, ubg, equality = [], [], [], []
        inf = float("inf")
        bx_lo = [-inf, -inf, -inf] if s.state_bounds is None else [s.state_bounds[0], s.state_bounds[1], -inf]
        bx_hi = [inf, inf, inf] if s.state_bounds is None else [s.state_bounds[2], s.state_bounds[3], inf]
        v_lo = -s.v_max if s.allow_reverse else 0.0

        def add_constraint(expr, lo, hi, eq):
            constraints.append(expr)
            size = expr.shape[0]
            lbg.extend([lo] * size)
            ubg.extend([hi] * size)
            equality.extend([eq] * size)

        for k in range(n):
            x, u = xs[k], us[k]
            variables += [x, u] + ([ss[k]] if with_cbc else [])
            lbx += (bx_lo if k > 0 else [-inf] * NX) + [v_lo, -s.w_max] + [0.0] * self.ns
            ubx += (bx_hi if k > 0 else [inf] * NX) + [s.v_max, s.w_max] + [inf] * self.ns
            # fatrop's stage layout: the gap constraint of stage k first, then stage k's own.
            add_constraint(xs[k + 1] - x_nexts[k], 0.0, 0.0, True)
            if k == 0:
                add_constraint(x - x_c, 0.0, 0.0, True)
            if with_cbc:
                add_constraint(h_next[k] - (1.0 - s.gamma) * h_now[k] + ss[k], 0.0, inf, False)
            if n_tracks:
                add_constraint(track_conditions[:, k], 0.0, inf, False)
        variables.append(xs[n])
        lbx += bx_lo
        ubx += bx_hi

        nlp = {"x": casadi.vertcat(*variables), "p": params, "f": cost, "g": casadi.vertcat(*constraints)}
        self._lbx, self._ubx = np.array(lbx), np.array(ubx)
        self._stage = NX + NU + self.ns
        self._nw = nlp["x"].shape[0]
        name = f"nmpc_lbf_{n_tracks}_tracks" if n_tracks else "nmpc_lbf"
        if s.solver == "sqp" and not n_tracks:  # IPOPT, built beside it, takes over where SQP gives up
            sqp = casadi.nlpsol(name, "sqpmethod", nlp, _solver_options(s, "sqp", equality))
            rescue = casadi.nlpsol(f"{name}_rescue", "ipopt", nlp, _solver_options(s, "ipopt", equality))
            return _Problem(sqp, np.array(lbg), np.array(ubg), n_tracks, rescue)
        plugin = "ipopt" if s.solver == "sqp" else s.solver  # tracks: see NmpcSettings.solver
        solver = casadi.nlpsol(name, plugin, nlp, _solver_options(s, plugin, equality))
        return _Problem(solver, np.array(lbg), np.array(ubg), n_tracks)

    def _track_conditions(self, xs, x_mat, x_next_mat, tp, s_mat, n_tracks: int) -> casadi.MX:
        """(n_tracks, Np): column k holds g_j(k+1) - (1 - track_gamma) g_j(k) + s(k) for every slot j,
        g_j the distance of the stage's point at time k Ts to track j's predicted disc."""
        s, n = self.settings, self.settings.horizon
        if not n_tracks:
            return casadi.MX(0, n)
        keep = 1.0 - s.track_gamma
        times = casadi.DM(np.arange(n + 1, dtype=float)[None, :] * s.dt)
        if s.solver == "fatrop":  # stage-local: the next point from stage k's own dynamics
            p, t, trk = casadi.SX.sym("p", 2), casadi.SX.sym("t"), casadi.SX.sym("trk", TRACK_FIELDS)
            g = casadi.sqrt(casadi.sumsqr(p - trk[0:2] - t * trk[2:4]) + 1e-12) - trk[4]
            distance = casadi.Function("track_distance", [p, t, trk], [g])
            rows = []
            for j in range(n_tracks):
                row = casadi.repmat(tp[TRACK_FIELDS * j : TRACK_FIELDS * (j + 1)], 1, n)
                now = distance.map(n)(x_mat[:2, :], times[:, :n], row)
                rows.append(distance.map(n)(x_next_mat[:2, :], times[:, 1:], row) - keep * now + s_mat)
            return casadi.vertcat(*rows)
        # IPOPT and SQP: every slot and stage in one SX function, a single call node in the NLP (a
        # mapped call per slot and scalar MX arithmetic per stage cost 3.5 ms of a 7.5 ms solve)
        points = casadi.SX.sym("points", 2, n + 1)
        rows_sx = casadi.SX.sym("tracks", TRACK_FIELDS * n_tracks)
        slack = casadi.SX.sym("slack", 1, n)
        conditions = []
        for j in range(n_tracks):
            trk = rows_sx[TRACK_FIELDS * j : TRACK_FIELDS * (j + 1)]
            dx = points[0, :] - (trk[0] + times * trk[2])
            dy = points[1, :] - (trk[1] + times * trk[3])
            g = casadi.sqrt(dx * dx + dy * dy + 1e-12) - trk[4]
            conditions.append(g[:, 1:] - keep * g[:, :n] + slack)
        function = casadi.Function("track_conditions", [points, rows_sx, slack], [casadi.vertcat(*conditions)])
        return function(casadi.horzcat(x_mat, xs[n])[:2, :], tp, s_mat)

    # ---- packing -----------------------------------------------------------------------------

    def _pack(self, states: np.ndarray, inputs: np.ndarray, slack: np.ndarray) -> np.ndarray:
        n = self.settings.horizon
        w = np.empty(self._nw)
        for k in range(n):
            i = k * self._stage
            w[i : i + NX] = states[k]
            w[i + NX : i + NX + NU] = inputs[k]
            if self.ns:
                w[i + NX + NU] = slack[k]
        w[n * self._stage :] = states[n]
        return w

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.settings.horizon
        stages = w[: n * self._stage].reshape(n, self._stage)
        states = np.vstack([stages[:, :NX], w[n * self._stage :][None, :]])
        inputs = stages[:, NX : NX + NU]
        slack = stages[:, NX + NU] if self.ns else np.zeros(n)
        return states, inputs, slack

    # ---- solving -----------------------------------------------------------------------------

    def reset_warm_start(self) -> None:
        """Forget the previous solution: the next solve starts from rest at the current state."""
        self._prev_states: np.ndarray | None = None
        self._prev_inputs: np.ndarray | None = None
        self._lam_x = np.zeros(self._nw)
        self._lam_g = np.zeros(self._problem.ng)

    def _initial_guess(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.settings.horizon
        if self._prev_inputs is None:
            inputs = np.zeros((n, NU))
        else:
            inputs = np.vstack([self._prev_inputs[1:], self._prev_inputs[-1:]])
        return rollout(state, inputs, self.settings.dt, self.settings.lookahead), inputs

    def barrier_along(self, states: np.ndarray, barrier_params: np.ndarray) -> np.ndarray:
        """h at every state's (px, py) with the given barrier parameters."""
        return self.barrier.evaluate(barrier_params, states[:, :2])

    def _plan_satisfies_condition(
        self, states: np.ndarray, barrier_params: np.ndarray | None, tracks: np.ndarray | None = None
    ) -> bool:
        """The learned barrier's condition and every tracked obstacle's hold along the plan."""
        s = self.settings
        if not s.barrier_condition or barrier_params is None:
            return True
        h = self.barrier_along(states, barrier_params)
        ok = np.all(np.isfinite(h)) and np.all(barrier_condition_values(h, s.gamma) >= -_CBC_TOLERANCE)
        if ok and tracks is not None and len(tracks):
            g = track_distances(states[:, :2], np.arange(len(states)) * s.dt, tracks)
            ok = np.all(barrier_condition_values(g.T, s.track_gamma) >= -_CBC_TOLERANCE)
        return bool(ok)

    def _usable(self, states: np.ndarray, inputs: np.ndarray, slack: np.ndarray) -> bool:
        s = self.settings
        arrays = (states, inputs, slack)
        if not all(np.all(np.isfinite(x)) and np.all(np.abs(x) < _UNUSABLE) for x in arrays):
            return False
        v_lo = -s.v_max if s.allow_reverse else 0.0
        return bool(
            np.all(inputs[:, 0] >= v_lo - 1e-3)
            and np.all(inputs[:, 0] <= s.v_max + 1e-3)
            and np.all(np.abs(inputs[:, 1]) <= s.w_max + 1e-3)
        )

    def solve(
        self,
        state: np.ndarray,
        reference: np.ndarray,
        barrier_params: np.ndarray | None,
        heading_weight: float = 0.0,
        position_weight_scale: float = 1.0,
        tracks: np.ndarray | None = None,
    ) -> NmpcResult:
        """Solve from `state` (px, py, theta) towards `reference` (px, py, theta).

        barrier_params: the network's parameter vector (barrier_export.barrier_parameters); may be
        None only when the barrier condition is switched off. heading_weight: Q's theta weight,
        0 when the goal has no heading. position_weight_scale: multiplies Q's position weights
        (the controller raises it near the goal, see ControllerSettings.goal_gain_radius).
        tracks: up to track_slots rows (cx, cy, vx, vy, R) of moving obstacles now (track_distances);
        the rest of the slots are unused.
        """
        s = self.settings
        state = np.asarray(state, dtype=float).reshape(NX)
        reference = np.asarray(reference, dtype=float).reshape(NX)
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(reference))):
            raise ValueError(f"NMPC state and reference must be finite, got {state} and {reference}")
        if barrier_params is None:
            if s.barrier_condition:
                raise ValueError("the barrier condition is on: barrier_params are required")
            barrier_params = np.zeros(self.n_barrier_params)
        barrier_params = np.asarray(barrier_params, dtype=float).ravel()
        if barrier_params.size != self.n_barrier_params or not np.all(np.isfinite(barrier_params)):
            raise ValueError(f"barrier_params must be {self.n_barrier_params} finite values")

        tracks = self._track_rows(state, tracks)
        self._select_problem(len(tracks))
        guess_states, guess_inputs = self._initial_guess(state)
        w0 = self._pack(guess_states, guess_inputs, np.zeros(s.horizon))
        p = np.concatenate([state, reference, [heading_weight, position_weight_scale], barrier_params, tracks.ravel()])
        problem = self._problem
        args = dict(x0=w0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=problem.lbg, ubg=problem.ubg)
        if s.solver in ("ipopt", "sqp") and self._prev_inputs is not None:
            args.update(lam_x0=self._lam_x, lam_g0=self._lam_g)

        t0 = time.perf_counter()
        out, converged, status, iterations, w = self._run(problem.solver, args)
        if not converged and problem.rescue is not None:
            self.rescues += 1
            out, converged, rescue_status, more, w = self._run(problem.rescue, args)
            status, iterations = f"{status}; ipopt: {rescue_status}", max(iterations, 0) + more
        solve_ms = 1000.0 * (time.perf_counter() - t0)

        states, inputs, slack = self._unpack(w)
        if converged and self._usable(states, inputs, slack):
            self._prev_states, self._prev_inputs = states, inputs
            if out is not None:
                self._lam_x = np.asarray(out["lam_x"]).ravel()
                self._lam_g = np.asarray(out["lam_g"]).ravel()
            max_slack = float(np.max(slack, initial=0.0))
            if max_slack > s.slack_tolerance and not self._standing_is_hit(state, tracks):
                return self._slack_brake(state, barrier_params, status, iterations, solve_ms, max_slack)
            h = self.barrier_along(states, barrier_params) if s.barrier_condition else np.full(len(states), np.nan)
            return NmpcResult(
                command=self._clip(inputs[0]),
                states=states,
                inputs=inputs,
                success=True,
                status=status,
                iterations=iterations,
                solve_ms=solve_ms,
                max_slack=max_slack,
                min_predicted_h=float(np.min(h)),
                fallback=FALLBACK_NONE,
            )
        return self._fall_back(state, barrier_params, status, iterations, solve_ms, tracks)

    def _run(self, solver: casadi.Function, args: dict) -> tuple[dict | None, bool, str, int, np.ndarray]:
        """One call of solver: its output, whether it converged, status, iterations and iterate."""
        try:
            out = solver(**args)
            stats = solver.stats()
            converged = bool(stats.get("success", False))
            status = str(stats.get("return_status", stats.get("unified_return_status", "")))
            return out, converged, status, int(stats.get("iter_count", -1)), np.asarray(out["x"]).ravel()
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN in a function, ...)
            return None, False, f"error: {exc}"[:120], -1, np.full(self._nw, np.nan)

    def _select_problem(self, n_given: int) -> None:
        """The problem with tracks if any is given, else the one without; switching keeps the primal
        warm start (same variables) and restarts the constraint multipliers (other constraints)."""
        problem = self._problems[self.n_tracks if n_given else 0]
        if problem is not self._problem:
            self._problem = problem
            self._lam_g = np.zeros(problem.ng)

    def _track_rows(self, state: np.ndarray, tracks: np.ndarray | None) -> np.ndarray:
        """The given tracks (at most n_tracks, finite) padded with inactive rows to n_tracks rows;
        no rows at all (the problem without tracks) when none is given."""
        rows = (
            np.zeros((0, TRACK_FIELDS)) if tracks is None else np.asarray(tracks, dtype=float).reshape(-1, TRACK_FIELDS)
        )
        if not np.all(np.isfinite(rows)):
            raise ValueError("tracks must be finite")
        rows = rows[: self.n_tracks]
        if not len(rows):
            return rows
        return np.vstack([rows, inactive_tracks(state, self.n_tracks - len(rows))])

    def _standing_is_hit(self, state: np.ndarray, tracks: np.ndarray) -> bool:
        """Whether a tracked obstacle, as predicted, reaches the robot within the horizon if it stands
        still: then braking is no refuge and the solve's plan (evading, with slack) is applied."""
        if not len(tracks):
            return False
        s = self.settings
        times = np.arange(s.horizon + 1) * s.dt
        g = track_distances(np.tile(state[:2], (s.horizon + 1, 1)), times, tracks)
        return bool(np.any(g.min(axis=1) < 0.0) and np.any(g[:, -1] < g[:, 0]))

    def _slack_brake(self, state, barrier_params, status, iterations, solve_ms, max_slack) -> NmpcResult:
        """The solve kept its condition only with slack: brake instead of driving on through the band
        (a braking robot is a static obstacle its neighbours' conditions handle exactly). The warm
        start is kept: the next solve starts from this one."""
        self.fallbacks += 1
        inputs = np.zeros((self.settings.horizon, NU))
        states = rollout(state, inputs, self.settings.dt, self.settings.lookahead)
        result = self._fallback_result(states, inputs, barrier_params, FALLBACK_SLACK, status, iterations, solve_ms)
        return dataclasses.replace(result, success=True, max_slack=max_slack)

    def _fall_back(self, state, barrier_params, status, iterations, solve_ms, tracks=None) -> NmpcResult:
        """Solver failed: reset the warm start; shifted previous plan if still safe, else brake."""
        s = self.settings
        self.solver_failures += 1
        self.fallbacks += 1
        previous = self._prev_inputs
        self.reset_warm_start()
        if previous is not None:
            inputs = np.vstack([previous[1:], np.zeros((1, NU))])
            states = rollout(state, inputs, s.dt, s.lookahead)
            if self._plan_satisfies_condition(states, barrier_params, tracks):
                self._prev_inputs = inputs  # keep shifting it if the next solve fails too
                return self._fallback_result(
                    states, inputs, barrier_params, FALLBACK_SHIFTED, status, iterations, solve_ms
                )
        inputs = np.zeros((s.horizon, NU))
        states = rollout(state, inputs, s.dt, s.lookahead)
        return self._fallback_result(states, inputs, barrier_params, FALLBACK_BRAKE, status, iterations, solve_ms)

    def _fallback_result(self, states, inputs, barrier_params, kind, status, iterations, solve_ms) -> NmpcResult:
        h = (
            self.barrier_along(states, barrier_params)
            if self.settings.barrier_condition
            else np.full(len(states), np.nan)
        )
        return NmpcResult(
            command=self._clip(inputs[0]),
            states=states,
            inputs=inputs,
            success=False,
            status=status,
            iterations=iterations,
            solve_ms=solve_ms,
            max_slack=0.0,
            min_predicted_h=float(np.min(h)) if np.all(np.isfinite(h)) else float("nan"),
            fallback=kind,
        )

    def _clip(self, u: np.ndarray) -> tuple[float, float]:
        s = self.settings
        v_lo = -s.v_max if s.allow_reverse else 0.0
        v = float(np.clip(u[0], v_lo, s.v_max)) if np.isfinite(u[0]) else 0.0
        w = float(np.clip(u[1], -s.w_max, s.w_max)) if np.isfinite(u[1]) else 0.0
        return v, w
