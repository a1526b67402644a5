"""The paper's NMPC-LBF problem in CasADi, built once per process and solved every control step.

State x = (px, py, theta) of the look-ahead point p = axle + a (cos theta, sin theta); the
modified unicycle x(k+1) = x(k) + f(x(k), u(k)) Ts with u = (v, w) is the exact kinematics of that
point. Multiple shooting: states and inputs are decision variables, laid out stage by stage
[x0, u0, s0, x1, u1, s1, ..., xNp].

The discrete barrier condition holds at every step k = 0..Np-1:
    h_hat(p(k+1)) - h_hat(p(k)) + gamma h_hat(p(k)) + s(k) >= 0,  s(k) >= 0,
the terminal stage carrying no slack. The slack has a heavy L1 weight; a hard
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

Speed: the network is evaluated once, batched over the Np + 1 states (a few dense MX matrix
nodes), the stage dynamics, cost and track conditions are SX functions, and IPOPT is warm-started
with the previous primal-dual solution (the measurements and what else was tried, fatrop and SQP
among them: docs/decisions.md, "Cost per control step").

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
solve's evading plan is applied: braking in a disc's path was hit, standard moving/000). A failed
solve whose brake a tracked obstacle would hit evades instead (fallback "evade"): of a few
constant commands, the one whose rollout keeps farthest from every track, preferring those that
keep the learned barrier's condition (a third robot boxed in at a crossing stood 1.5 s in a 0.15 m/s
disc's path and was hit, robust diagonal_movers p4).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Sequence

import casadi
import numpy as np

from robot_agent import barrier_export
from robot_agent.nmpc_model import (
    NU,
    NX,
    TRACK_FIELDS,
    BarrierModel,
    NetworkBarrier,
    NmpcSettings,
    barrier_condition_values,
    inactive_tracks,
    rollout,
    track_distances,
)
from robot_agent.nmpc_problem import build_problem
from robot_agent.rti import RtiSolver

FALLBACK_NONE, FALLBACK_SHIFTED, FALLBACK_BRAKE = "", "shifted_plan", "brake"
FALLBACK_SLACK = "slack_brake"  # converged, but only by giving up the barrier condition (slack_tolerance)
FALLBACK_EVADE = "evade"  # failed, and braking would be hit by a tracked obstacle: a constant evading command
_UNUSABLE = 1e3  # any state or input larger than this (m, rad, m/s) is a diverged iterate
#: solver rti: a plan that brings the look-ahead point less than this much nearer the reference
#: (farther than this), or that would fall back, is solved again by IPOPT from the same warm start,
#: m. One SQP step from the previous plan stays in a local minimum where IPOPT's full solve finds
#: the way (a robot facing away from a doorway reverses through it; docs/decisions.md, "rti hands a
#: stalled step to IPOPT"). 0: never.
RTI_STALL_PROGRESS = 0.02
#: solver rti: after a handover whose IPOPT plan stalls or would fall back as well, this many steps
#: keep rti's own plans (a robot yielding in a crowd stalls with either solver, and each handover
#: there cost 100-240 ms: 4-10 missed ticks at real-time factor 2; docs/decisions.md, "At F = 2
#: the handovers cost the deadlines").
RTI_HANDOVER_PAUSE_STEPS = 20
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
    fallback: str  # "", "shifted_plan", "brake", "slack_brake" or "evade"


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
        #: steps of solver rti that IPOPT solved instead (RTI_STALL_PROGRESS)
        self.rti_handovers = 0
        self._handover_pause = 0  # steps left without a handover (RTI_HANDOVER_PAUSE_STEPS)
        #: tracked moving obstacles the problem can take (track_slots; 0 without the barrier condition)
        self.n_tracks = settings.track_slots if settings.barrier_condition else 0
        # One problem without tracks and one with every slot: in open scenes (no track) the solve
        # does not pay for unused slots (measured: control CPU p50 8.7 vs 6.7 ms with 4 idle slots).
        self._problems = {k: build_problem(settings, barrier, k) for k in sorted({0, self.n_tracks})}
        self._problem = self._problems[0]
        self._rti = RtiSolver(settings, barrier) if settings.solver == "rti" else None
        plain = self._problem  # every problem has the same variables
        self.ns, self._stage, self._nw = plain.ns, plain.stage, plain.nw
        self._lbx, self._ubx = plain.lbx, plain.ubx
        self.reset_warm_start()

    # ---- packing -----------------------------------------------------------------------------

    def _pack(self, states: np.ndarray, inputs: np.ndarray, slack: np.ndarray) -> np.ndarray:
        """The NLP's variable vector: per stage (state, input[, slack]), then the last state."""
        n = self.settings.horizon
        w = np.empty(self._nw)
        stages = w[: n * self._stage].reshape(n, self._stage)
        stages[:, :NX] = states[:n]
        stages[:, NX : NX + NU] = inputs
        if self.ns:
            stages[:, NX + NU] = slack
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
        state, reference, barrier_params = self._checked(state, reference, barrier_params)
        tracks = self._track_rows(state, tracks)
        self._select_problem(len(tracks))
        guess_states, guess_inputs = self._initial_guess(state)
        w0 = self._pack(guess_states, guess_inputs, np.zeros(s.horizon))
        p = np.concatenate([state, reference, [heading_weight, position_weight_scale], barrier_params, tracks.ravel()])
        problem = self._problem
        args = dict(x0=w0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=problem.lbg, ubg=problem.ubg)
        if self._prev_inputs is not None:
            args.update(lam_x0=self._lam_x, lam_g0=self._lam_g)

        t0 = time.perf_counter()
        handed_over = False
        if self._rti is None:
            out, converged, status, iterations, w = self._run(problem.solver, args)
        else:
            rti = self._rti.solve(
                state, reference, barrier_params, heading_weight, position_weight_scale, tracks, guess_inputs
            )
            out, converged, status, iterations = None, rti.success, rti.status, rti.iterations
            w = self._pack(rti.states, rti.inputs, rti.slack)
            if self._rti_needs_ipopt(rti, reference):
                handed_over = True
                self.rti_handovers += 1
                out, converged, status, iterations, w = self._run(problem.solver, args)
                status = f"ipopt after rti: {status}"
        solve_ms = 1000.0 * (time.perf_counter() - t0)

        states, inputs, slack = self._unpack(w)
        if handed_over and self._stalls_or_fails(converged, states, inputs, slack, reference):
            self._handover_pause = RTI_HANDOVER_PAUSE_STEPS  # IPOPT did no better: a futile handover
        if converged and self._usable(states, inputs, slack):
            self._prev_inputs = inputs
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

    def _rti_needs_ipopt(self, rti, reference: np.ndarray) -> bool:
        """Whether IPOPT should solve this step instead of rti's plan (RTI_STALL_PROGRESS): the plan
        would fall back, or it leaves the look-ahead point about as far from the reference; never
        while a futile handover's pause lasts (RTI_HANDOVER_PAUSE_STEPS)."""
        if RTI_STALL_PROGRESS <= 0:
            return False
        if self._handover_pause > 0:
            self._handover_pause -= 1
            return False
        return self._stalls_or_fails(rti.success, rti.states, rti.inputs, rti.slack, reference)

    def _stalls_or_fails(
        self, success: bool, states: np.ndarray, inputs: np.ndarray, slack: np.ndarray, reference: np.ndarray
    ) -> bool:
        """A plan that would fall back (failed, unusable, slack over slack_tolerance), or whose
        look-ahead point ends less than RTI_STALL_PROGRESS nearer a reference farther than that."""
        least = RTI_STALL_PROGRESS
        if not (success and self._usable(states, inputs, slack)) or np.max(slack) > self.settings.slack_tolerance:
            return True
        start, end = (float(np.hypot(*(states[i, :2] - reference[:2]))) for i in (0, -1))
        return start > least and start - end < least

    def _checked(self, state, reference, barrier_params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The solve's inputs as float arrays; ValueError unless finite and of the right sizes."""
        state = np.asarray(state, dtype=float).reshape(NX)
        reference = np.asarray(reference, dtype=float).reshape(NX)
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(reference))):
            raise ValueError(f"NMPC state and reference must be finite, got {state} and {reference}")
        if barrier_params is None:
            if self.settings.barrier_condition:
                raise ValueError("the barrier condition is on: barrier_params are required")
            barrier_params = np.zeros(self.n_barrier_params)
        barrier_params = np.asarray(barrier_params, dtype=float).ravel()
        if barrier_params.size != self.n_barrier_params or not np.all(np.isfinite(barrier_params)):
            raise ValueError(f"barrier_params must be {self.n_barrier_params} finite values")
        return state, reference, barrier_params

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
        if tracks is not None and self._standing_is_hit(state, tracks):
            inputs, states = self._evasion(state, barrier_params, tracks)
            return self._fallback_result(states, inputs, barrier_params, FALLBACK_EVADE, status, iterations, solve_ms)
        inputs = np.zeros((s.horizon, NU))
        states = rollout(state, inputs, s.dt, s.lookahead)
        return self._fallback_result(states, inputs, barrier_params, FALLBACK_BRAKE, status, iterations, solve_ms)

    def _evasion(self, state: np.ndarray, barrier_params, tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inputs, states) of the constant command, from full speed either way by five turn rates,
        whose rollout over the horizon keeps the largest least distance to the tracks. Ranked: first
        those that never enter the learned barrier's unsafe set (h >= 0), then those that escape
        every track, then those that keep its condition (a reversal that keeps the condition can
        still drive into the disc), then the distance."""
        s = self.settings
        times = np.arange(s.horizon + 1) * s.dt
        speeds = (s.v_max, 0.5 * s.v_max) + ((-s.v_max, -0.5 * s.v_max) if s.allow_reverse else ())
        best, best_key = None, None
        for v in speeds:
            for w in np.linspace(-s.w_max, s.w_max, 5):
                inputs = np.tile([v, w], (s.horizon, 1))
                states = rollout(state, inputs, s.dt, s.lookahead)
                clearance = float(track_distances(states[:, :2], times, tracks).min())
                outside = not (s.barrier_condition and barrier_params is not None) or bool(
                    np.min(self.barrier_along(states, barrier_params)) >= 0.0
                )
                condition = self._plan_satisfies_condition(states, barrier_params)
                key = (outside, clearance >= 0.0, condition, clearance)
                if best_key is None or key > best_key:
                    best, best_key = (inputs, states), key
        return best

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
