"""The NMPC-LBF nonlinear program in CasADi, built once per barrier model and slot count.

Decision variables stage by stage [x0, u0, s0, x1, u1, s1, ..., xNp] (multiple shooting: states
and inputs both), parameters [x_c, x_ref, q_theta, q_scale, barrier, tracks]. Constraints per stage
k: the dynamics gap x(k+1) - f(x(k), u(k)), x(0) = x_c, the discrete barrier condition
h(k+1) - (1 - gamma) h(k) + s(k) >= 0 and, per tracked obstacle, the same condition on its
predicted disc. The stage dynamics, cost and track conditions are SX functions called once each
in the MX graph, and the network is evaluated once, batched over the Np + 1 states (a few dense
matrix nodes instead of 2 Np calls: an order of magnitude cheaper Hessian).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi
import numpy as np

from robot_agent.nmpc_model import NU, NX, TRACK_FIELDS, BarrierModel, NmpcSettings


@dataclass(frozen=True)
class Problem:
    """One built NLP: its solver, the bounds of its variables and constraints, and its layout."""

    solver: casadi.Function
    lbg: np.ndarray
    ubg: np.ndarray
    n_tracks: int
    lbx: np.ndarray
    ubx: np.ndarray
    ns: int  # slack variables per stage (1 with the barrier condition, else 0)

    @property
    def ng(self) -> int:
        return len(self.lbg)

    @property
    def stage(self) -> int:
        """Variables per stage: x, u and the slack."""
        return NX + NU + self.ns

    @property
    def nw(self) -> int:
        return len(self.lbx)


@dataclass(frozen=True)
class _Symbols:
    """The NLP's MX symbols: parameters and decision variables."""

    x_c: casadi.MX
    x_ref: casadi.MX
    q_theta: casadi.MX
    q_scale: casadi.MX
    barrier: casadi.MX
    tracks: casadi.MX
    xs: list
    us: list
    ss: list

    @property
    def params(self) -> casadi.MX:
        return casadi.vertcat(self.x_c, self.x_ref, self.q_theta, self.q_scale, self.barrier, self.tracks)


def solver_options(s: NmpcSettings) -> dict:
    """CasADi nlpsol options of IPOPT for the NMPC's NLP."""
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


def build_problem(s: NmpcSettings, barrier: BarrierModel, n_tracks: int) -> Problem:
    """The NLP with n_tracks tracked-obstacle slots, and its IPOPT solver."""
    n, with_cbc = s.horizon, s.barrier_condition
    ns = 1 if with_cbc else 0
    sym = _symbols(s, int(barrier.n_params), n_tracks, ns)
    dynamics, stage_cost = _stage_functions(s, with_cbc)
    x_mat = casadi.horzcat(*sym.xs[:n])
    u_mat = casadi.horzcat(*sym.us)
    x_next_mat = dynamics.map(n)(x_mat, u_mat)
    x_nexts = [x_next_mat[:, k] for k in range(n)]
    if with_cbc:
        h_all = barrier.casadi_batch(casadi.horzcat(x_mat, sym.xs[n])[:2, :], sym.barrier)
        h_now, h_next = h_all[:n], h_all[1:]
        s_mat = casadi.horzcat(*sym.ss)
    else:
        h_now = h_next = s_mat = casadi.DM.zeros(1, n)
    track_rows = _track_conditions(s, x_mat, sym.xs[n], sym.tracks, s_mat, n_tracks)
    cost = casadi.sum2(
        stage_cost.map(n)(
            casadi.horzcat(*sym.xs[1:]), u_mat, s_mat, casadi.reshape(h_now, 1, n), sym.x_ref, sym.q_theta, sym.q_scale
        )
    )
    variables, lbx, ubx = _variables(s, sym, ns)
    constraints, lbg, ubg = _constraints(s, sym, x_nexts, h_now, h_next, track_rows, n_tracks)
    nlp = {"x": casadi.vertcat(*variables), "p": sym.params, "f": cost, "g": casadi.vertcat(*constraints)}
    name = f"nmpc_lbf_{n_tracks}_tracks" if n_tracks else "nmpc_lbf"
    solver = casadi.nlpsol(name, "ipopt", nlp, solver_options(s))
    return Problem(solver, np.array(lbg), np.array(ubg), n_tracks, np.array(lbx), np.array(ubx), ns)


def _symbols(s: NmpcSettings, n_barrier_params: int, n_tracks: int, ns: int) -> _Symbols:
    n = s.horizon
    return _Symbols(
        x_c=casadi.MX.sym("x_c", NX),
        x_ref=casadi.MX.sym("x_ref", NX),
        q_theta=casadi.MX.sym("q_theta"),
        q_scale=casadi.MX.sym("q_scale"),
        barrier=casadi.MX.sym("barrier", n_barrier_params),
        tracks=casadi.MX.sym("tracks", TRACK_FIELDS * n_tracks),
        xs=[casadi.MX.sym(f"x{k}", NX) for k in range(n + 1)],
        us=[casadi.MX.sym(f"u{k}", NU) for k in range(n)],
        ss=[casadi.MX.sym(f"s{k}", ns) for k in range(n)],
    )


def _stage_functions(s: NmpcSettings, with_cbc: bool) -> tuple[casadi.Function, casadi.Function]:
    """The stage's dynamics (the modified unicycle) and cost as SX functions, mapped over the horizon
    by the caller: one MX call node each instead of thousands of scalar nodes."""
    dt, a = s.dt, s.lookahead
    qx, qy, _ = s.q_weights
    rv, rw = s.r_weights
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
    return dynamics, stage_cost


def _track_conditions(s: NmpcSettings, x_mat, x_last, tracks_mx, s_mat, n_tracks: int) -> casadi.MX:
    """(n_tracks, Np): column k holds g_j(k+1) - (1 - track_gamma) g_j(k) + s(k) for every slot j,
    g_j the distance of the stage's point at time k Ts to track j's predicted disc. Every slot and
    stage is one SX function, a single call node in the NLP."""
    n = s.horizon
    if not n_tracks:
        return casadi.MX(0, n)
    keep = 1.0 - s.track_gamma
    times = casadi.DM(np.arange(n + 1, dtype=float)[None, :] * s.dt)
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
    return function(casadi.horzcat(x_mat, x_last)[:2, :], tracks_mx, s_mat)


def _variables(s: NmpcSettings, sym: _Symbols, ns: int) -> tuple[list, list, list]:
    """The decision variables stage by stage and their bounds (x0 is free: x(0) = x_c is a constraint)."""
    inf = float("inf")
    bx_lo = [-inf, -inf, -inf] if s.state_bounds is None else [s.state_bounds[0], s.state_bounds[1], -inf]
    bx_hi = [inf, inf, inf] if s.state_bounds is None else [s.state_bounds[2], s.state_bounds[3], inf]
    v_lo = -s.v_max if s.allow_reverse else 0.0
    variables, lbx, ubx = [], [], []
    for k in range(s.horizon):
        variables += [sym.xs[k], sym.us[k]] + ([sym.ss[k]] if ns else [])
        lbx += (bx_lo if k > 0 else [-inf] * NX) + [v_lo, -s.w_max] + [0.0] * ns
        ubx += (bx_hi if k > 0 else [inf] * NX) + [s.v_max, s.w_max] + [inf] * ns
    variables.append(sym.xs[s.horizon])
    return variables, lbx + bx_lo, ubx + bx_hi


def _constraints(s: NmpcSettings, sym: _Symbols, x_nexts, h_now, h_next, track_rows, n_tracks: int):
    """(constraints, lbg, ubg) stage by stage: the gap of stage k first, then stage k's own."""
    constraints, lbg, ubg = [], [], []
    inf = float("inf")

    def add(expr, lo, hi):
        constraints.append(expr)
        lbg.extend([lo] * expr.shape[0])
        ubg.extend([hi] * expr.shape[0])

    for k in range(s.horizon):
        add(sym.xs[k + 1] - x_nexts[k], 0.0, 0.0)
        if k == 0:
            add(sym.xs[0] - sym.x_c, 0.0, 0.0)
        if s.barrier_condition:
            add(h_next[k] - (1.0 - s.gamma) * h_now[k] + sym.ss[k], 0.0, inf)
        if n_tracks:
            add(track_rows[:, k], 0.0, inf)
    return constraints, lbg, ubg
