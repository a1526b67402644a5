"""The NMPC's prediction model and barriers, in numpy and CasADi alike.

The state x = (px, py, theta) is the look-ahead point p = axle + a (cos theta, sin theta) of the
paper's modified unicycle, whose exact kinematics x(k+1) = x(k) + f(x(k), u(k)) Ts with u = (v, w)
make w enter the barrier condition h(p(k+1)) - h(p(k)) + gamma h(p(k)) >= 0. A tracked moving
obstacle is a disc whose centre moves at constant velocity; a barrier is any `BarrierModel`.

`NmpcSettings`, the problem's settings, are here rather than in robot_agent.nmpc because
robot_agent.nmpc_problem builds the NLP from them and robot_agent.nmpc imports nmpc_problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, Sequence, runtime_checkable

import casadi
import numpy as np

from robot_agent import barrier_export
from robot_agent.settings_error import SettingsError

NX, NU = 3, 2


@dataclass(frozen=True)
class NmpcSettings:
    """The NMPC-LBF optimal-control problem (paper, Eq. NMPC-LBF) and how it is solved."""

    horizon: int = 20
    """Prediction horizon Np, steps."""
    dt: float = 0.05
    """Sampling time Ts, s.
    It must equal the world's control period."""
    q_weights: tuple[float, float, float] = (5.0, 5.0, 0.05)
    """State cost weights Q = diag(qx, qy, qtheta).
    On the look-ahead point, 3 values.
    qtheta counts only when the goal has a heading."""
    r_weights: tuple[float, float] = (2.0, 0.5)
    """Input cost weights R = diag(rv, rw) on (v, w), 2 values."""
    gamma: float = 0.1
    """Decay rate gamma of the barrier condition, in (0, 1].
    The condition is h(k+1) - h(k) + gamma h(k) >= 0."""
    e_ref: float = 0.1
    """Goal tolerance on the axle centre, m.
    The world judges success by the same test."""
    lookahead: float = 0.05
    """Distance a of the controlled point ahead of the axle, m.
    It must be > 0.
    delta must exceed the robot radius + a for the barrier at that point to protect the whole body."""
    v_max: float = 0.22
    """Bound on |v|, m/s (the TurtleBot3 Burger's)."""
    w_max: float = 2.84
    """Bound on |w|, rad/s (the TurtleBot3 Burger's)."""
    allow_reverse: bool = True
    """Allow reversing: -v_max <= v (false: v >= 0).
    True gives the paper's bounds -v_max <= v <= v_max.
    A forward-only robot that overshoots its goal must turn round, which the horizon does not see."""
    state_bounds: tuple[float, float, float, float] | None = None
    """Box to keep the robot in, m (opt-in).
    xmin,ymin,xmax,ymax on the look-ahead point: the paper's x_min, x_max, to keep a robot inside
    an area (a lab's floor). None: unbounded. IPOPT only (rti refuses it)."""
    barrier_condition: bool = True
    """Keep the barrier condition in the constraints.
    False gives the plain NMPC."""
    slack_weight: float = 1e4
    """L1 weight on the barrier condition's slack (> 0).
    The slack keeps a solve feasible where a hard condition is not (h_hat slightly negative at the robot)."""
    slack_tolerance: float = 1e-3
    """Most slack an applied solve may need (more: brake).
    A solve that needs more slack is not applied: the robot brakes.
    Driving on with the slack pushed the neighbours deeper into the band in dense swaps; 1e9
    keeps the paper's soft condition."""
    side_bias: float = 0.3
    """Weight of the right-turn preference near the barrier.
    A cost on w that prefers turning right where the barrier is nearly active (0: off).
    The cost side_bias * w * sigma((side_bias_h_on - h) / side_bias_h_width) makes robots meeting
    head-on pass each other on the right, without communication."""
    side_bias_h_on: float = 0.35
    """Barrier value below which the side bias turns on.
    The switch is smooth (side_bias_h_width); barrier units."""
    side_bias_h_width: float = 0.05
    """Width of the side bias's smooth switch, barrier units."""
    track_slots: int = 4
    """Tracked moving obstacles the NMPC avoids (0: none).
    Each has its own barrier condition.
    Each is a barrier condition on the obstacle's predicted position; it needs the barrier
    condition and the local planner's grid (by which the tracker tells moving from static)."""
    track_gamma: float = 0.2
    """Decay rate of the tracks' barrier condition, in (0, 1].
    The condition is g(k+1) - g(k) + track_gamma g(k) >= 0, g the look-ahead point's distance to the
    obstacle's predicted disc inflated by delta."""
    solver: Literal["ipopt", "rti"] = "rti"
    """rti (real-time iteration, the default), or ipopt.
    "ipopt" solves the NLP to convergence, in about three times rti's time (the paper method's
    solver); rti is the default since the suites judged it (docs/decisions.md, "rti by default").
    "rti" takes a few SQP steps on the condensed QP (robot_agent.rti), stopping once the plan keeps
    the true barrier condition (docs/decisions.md, "Real-time iteration"); a step whose plan would
    fall back or stalls is solved by IPOPT instead (robot_agent.nmpc.RTI_STALL_PROGRESS)."""
    rti_iterations: int = 3
    """Most SQP steps per control step with solver rti (>= 1)."""
    max_iterations: int = 50
    """Iteration cap per solve.
    An unfinished solve is a failure and falls back."""
    tolerance: float = 1e-4
    """Solver convergence tolerance."""

    def __post_init__(self) -> None:
        checks = [
            (self.horizon >= 2, "horizon must be >= 2"),
            (self.dt > 0, "dt must be > 0"),
            (len(self.q_weights) == 3 and min(self.q_weights) >= 0, "q_weights: 3 values >= 0"),
            (len(self.r_weights) == 2 and min(self.r_weights) > 0, "r_weights: 2 values > 0"),
            (0 < self.gamma <= 1, "gamma must be in (0, 1]"),
            (self.e_ref > 0, "e_ref must be > 0"),
            (self.lookahead > 0, "lookahead a must be > 0 (w must enter the barrier condition)"),
            (self.v_max > 0 and self.w_max > 0, "v_max and w_max must be > 0"),
            (self.slack_weight > 0, "slack_weight must be > 0"),
            (self.slack_tolerance >= 0, "slack_tolerance must be >= 0"),
            (self.side_bias >= 0 and self.side_bias_h_width > 0, "side_bias >= 0, side_bias_h_width > 0"),
            (self.track_slots >= 0 and 0 < self.track_gamma <= 1, "track_slots >= 0, 0 < track_gamma <= 1"),
            (self.max_iterations >= 1 and self.tolerance > 0, "max_iterations >= 1, tolerance > 0"),
            (self.solver in ("ipopt", "rti"), 'solver must be "ipopt" or "rti"'),
            (self.rti_iterations >= 1, "rti_iterations must be >= 1"),
            (
                self.solver == "ipopt" or self.state_bounds is None,
                'solver rti does not take state_bounds: set solver = "ipopt" with them',
            ),
            (self.state_bounds is None or len(self.state_bounds) == 4, "state_bounds: 4 values or None"),
        ]
        for ok, message in checks:
            if not ok:
                raise SettingsError(message)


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


def value_and_gradient(
    model: BarrierModel, params: np.ndarray, points: np.ndarray, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """h at points (N, 2) and its gradient (N, 2) by central differences of `step` m, in one
    batched evaluation of the model (any BarrierModel)."""
    offsets = np.array([[0.0, 0.0], [step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    batch = (np.asarray(points)[None, :, :] + offsets[:, None, :]).reshape(-1, 2)
    h = np.asarray(model.evaluate(params, batch)).reshape(len(offsets), -1)
    return h[0], np.stack([h[1] - h[2], h[3] - h[4]], axis=1) / (2 * step)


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
