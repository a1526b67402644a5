"""Controller settings as frozen dataclasses, with the paper's defaults written once.

`NmpcSettings` holds the optimal-control problem; `ControllerSettings` composes it with the
learning engineer's `SamplingSettings` and `BarrierSettings`, and with the settings of the
evaluation's other methods (robot_agent.methods): `ScanBarrierSettings` (scan_cbf) and
`DwaSettings` (dwa). The command line and the scenario's [agent] table are both derived from
these dataclasses:

- `add_settings_arguments(parser)` adds one `--name` option per leaf field (defaults shown);
- `settings_from_args(args)` builds `ControllerSettings` back from the parsed namespace;
- `settings_from_overrides({"horizon": 20, ...})` applies a flat table of overrides and raises
  `SettingsError` naming any unknown key or bad value.

Leaf field names are unique across the groups, so a flat key names one field (the method groups'
names carry their prefix, scan_ and dwa_, for that reason).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import math
import textwrap
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from robot_agent.barrier import BarrierSettings
from robot_agent.local_planner import LocalPlannerSettings
from robot_agent.sampling import SamplingSettings
from robot_agent.tracker import TrackerSettings


class SettingsError(ValueError):
    """An unknown setting or a value of the wrong kind; the message names the key."""


@dataclass(frozen=True)
class NmpcSettings:
    """The NMPC-LBF optimal-control problem (paper, Eq. NMPC-LBF) and how it is solved."""

    horizon: int = 20
    """Prediction horizon Np, steps (paper: 10-20; Np = 10 stalled just outside e_ref here)."""
    dt: float = 0.05
    """Sampling time Ts, s (paper: 0.01-0.05); must equal the world's control period."""
    q_weights: tuple[float, float, float] = (5.0, 5.0, 0.05)
    """Q = diag(qx, qy, qtheta) on the look-ahead point; qtheta is used only if the goal has a heading."""
    r_weights: tuple[float, float] = (2.0, 0.5)
    """R = diag(rv, rw) on the inputs (v, w)."""
    gamma: float = 0.1
    """Decay rate of the discrete barrier condition h(k+1) - h(k) + gamma h(k) >= 0, 0 < gamma <= 1."""
    e_ref: float = 0.1
    """Goal tolerance, m, judged (as the world does) on the axle centre."""
    lookahead: float = 0.05
    """a > 0: distance of the controlled point ahead of the axle, m. delta (0.2) must exceed the
    robot radius (0.105) + a for the barrier at that point to protect the whole body."""
    v_max: float = 0.22
    """|v| bound, m/s (TurtleBot3 Burger)."""
    w_max: float = 2.84
    """|w| bound, rad/s (TurtleBot3 Burger)."""
    allow_reverse: bool = True
    """If true (the paper's symmetric bounds), -v_max <= v <= v_max; else v >= 0. Forward-only
    robots that overshoot the goal must turn around, which a 1 s horizon does not see (measured:
    stalls 0.15 m past the goal turning slowly in place)."""
    state_bounds: tuple[float, float, float, float] | None = None
    """Optional box (xmin, ymin, xmax, ymax) on the look-ahead point, m; None = unbounded."""
    barrier_condition: bool = True
    """The learned barrier condition in the constraints; false only to prove it is what keeps
    the robot safe (the paper's plain NMPC)."""
    slack_weight: float = 1e4
    """L1 weight on the barrier condition's slack (>= 0). A hard condition is locally infeasible on
    about 2% of steps when h_hat is slightly negative at the robot; 1e4 keeps the slack ~1e-3."""
    slack_tolerance: float = 1e-3
    """A solve that needed more slack than this (its barrier condition was infeasible: the robot is
    inside the band and cannot climb out, typically boxed in by others) is not applied: the robot
    brakes (fallback "slack_brake"), the warm start is kept. Driving on with the slack pushed the
    neighbours deeper in dense swaps (docs/decisions.md, "Dense swaps"). A large value (1e9, the
    paper method's) keeps the paper's soft condition."""
    side_bias: float = 0.3
    """Deadlock breaking without communication: a cost side_bias * w * sigma((h_on - h)/h_width)
    that, where the barrier is close to active, prefers turning right (w < 0: the look-ahead point
    moves to the right), so robots meeting head-on pass each other consistently right-hand side.
    0 gives the paper's cost."""
    side_bias_h_on: float = 0.35
    """Barrier value below which the side bias is (smoothly) switched on."""
    side_bias_h_width: float = 0.05
    """Width of the smooth switch of the side bias, in barrier units."""
    track_slots: int = 4
    """Moving obstacles (robot_agent.tracker, other robots included) the NMPC keeps clear of, each by
    a discrete barrier condition on its predicted (constant-velocity) position along the horizon,
    beside the learned static barrier. Needs the barrier condition and the local planner's grid
    (the tracker tells moving from static by it). 0 gives the paper's problem."""
    track_gamma: float = 0.2
    """Decay rate of the tracked obstacles' condition g(k+1) - g(k) + track_gamma g(k) >= 0, with g
    the look-ahead point's distance to the obstacle's predicted disc inflated by delta."""
    solver: str = "ipopt"
    """"ipopt" (default: warm-started primal and dual, 2 iterations a step) or "fatrop" (stage-wise
    structure, but it does not warm start its duals: 8-9 iterations). Measured on the bench
    sequence, same load: ipopt solve p50/p95 8.4/10.1 ms, fatrop 14.8/20.6 ms. "sqp": CasADi's
    sqpmethod (exact Hessian, warm-started primal and dual) with the active-set QP qrqp for the
    problem without tracked obstacles (solve 2.9 against 5.8 ms on u_trap/000), IPOPT where it
    fails and for the problem with tracks (there qrqp fails on 3-17 % of the solves, up to 0.8 s
    each; not because of the slack the stage's conditions share: without it, more failed). Not
    the default: on the standard suite 60/62 against IPOPT's 62/62 (doorway/002 and /003 time
    out, no collision), controller compute p50 0.86x; docs/decisions.md, fifth session."""
    max_iterations: int = 50
    """Iteration cap per solve; an unfinished solve is a failure and falls back."""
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
            (self.solver in ("fatrop", "ipopt", "sqp"), "solver must be 'fatrop', 'ipopt' or 'sqp'"),
            (self.max_iterations >= 1 and self.tolerance > 0, "max_iterations >= 1, tolerance > 0"),
            (self.state_bounds is None or len(self.state_bounds) == 4, "state_bounds: 4 values or None"),
        ]
        for ok, message in checks:
            if not ok:
                raise SettingsError(message)


@dataclass(frozen=True)
class ScanBarrierSettings:
    """The scan_cbf method's barrier, computed from the scan's returns (robot_agent.scan_barrier):
    h(p) = -1/k log(exp(-k scan_cap) + sum_i exp(-k |p - r_i|)) - delta, delta the sampling's."""

    scan_sharpness: float = 50.0
    """k, 1/m. The smooth minimum is never above the nearest distance and at most log(n) / k below
    it for n returns about equally near (2.2 cm for 3 at k = 50), so h errs on the safe side. On
    deploy/scenarios/scenario1_static.toml k = 25 and 40 stalled at the narrow gap between two
    boxes (the right-hand-rule detour into a barrier read 2-4 cm too low); 50 and 60 passed."""
    scan_max_returns: int = 64
    """Returns kept (the nearest, after thinning), a fixed count so the NLP is built once; unused
    slots are padded with far points that contribute exactly 0."""
    scan_spacing: float = 0.05
    """Thinning, m: at most one return (the nearest) per square cell of this size, so a wall seen by
    many rays does not weigh as many points (that would make the smooth minimum more conservative)."""
    scan_range: float = 1.5
    """Only returns within this distance of the robot are used, m (the learned method's d_max)."""
    scan_cap: float = 0.95
    """Distance cap c, m: h <= c - delta (0.75 with delta 0.2, the learned labels' clip), so free
    space reads as "safe" with the same value as the learned barrier."""

    def __post_init__(self) -> None:
        if not (self.scan_sharpness > 0 and self.scan_spacing >= 0 and self.scan_range > 0 and self.scan_cap > 0):
            raise SettingsError("scan_sharpness, scan_range and scan_cap must be > 0, scan_spacing >= 0")
        if self.scan_max_returns < 1:
            raise SettingsError("scan_max_returns must be >= 1")


@dataclass(frozen=True)
class DwaSettings:
    """The dwa method (robot_agent.dwa): Nav2 DWB's dynamic window with the TurtleBot3 Burger's
    published defaults (turtlebot3_navigation2 param/burger.yaml) where they apply."""

    dwa_sim_time: float = 1.7
    """Time each sampled (v, w) is rolled out, s (DWB sim_time)."""
    dwa_vx_samples: int = 20
    """Samples of v in the dynamic window (DWB vx_samples)."""
    dwa_vtheta_samples: int = 40
    """Samples of w in the dynamic window (DWB vtheta_samples)."""
    dwa_acc_lim_x: float = 2.5
    """Linear acceleration and deceleration limit, m/s^2 (DWB acc_lim_x, -decel_lim_x)."""
    dwa_acc_lim_theta: float = 3.2
    """Angular acceleration and deceleration limit, rad/s^2 (DWB acc_lim_theta, -decel_lim_theta)."""
    dwa_min_vel_x: float = 0.0
    """Lowest v, m/s (DWB min_vel_x: forward only)."""
    dwa_max_vel_x: float = 0.22
    """Highest v, m/s (DWB max_vel_x, the Burger's top speed)."""
    dwa_max_vel_theta: float = 1.0
    """Highest |w|, rad/s (DWB max_vel_theta; the Burger itself can turn at 2.84)."""
    dwa_linear_granularity: float = 0.05
    """Largest distance between two checked poses of a rollout at top speed, m (DWB linear_granularity)."""
    dwa_robot_radius: float = 0.105
    """Robot radius, m (the costmap's robot_radius)."""
    dwa_safety_margin: float = 0.02
    """A rollout is admissible only if every pose keeps this much more than the radius from every
    return, m (plus the distance a disc between two checked poses can lose, computed)."""
    dwa_obstacle_scale: float = 0.02
    """BaseObstacle.scale: weight of the largest inflation cost (0..252) along the rollout."""
    dwa_inflation_radius: float = 0.55
    """Inflation: the cost is 0 farther than this from every return, m (costmap default)."""
    dwa_cost_scaling_factor: float = 3.0
    """Inflation: cost 252 exp(-factor (d - radius)), 1/m (burger.yaml's local costmap)."""
    dwa_goal_dist_scale: float = 24.0
    """GoalDist.scale: weight of the rollout end's distance to the goal, in dwa_resolution cells."""
    dwa_goal_align_scale: float = 24.0
    """GoalAlign.scale: weight of the goal distance of a point forward_point_distance ahead of the end."""
    dwa_forward_point_distance: float = 0.1
    """GoalAlign.forward_point_distance, m."""
    dwa_speed_scale: float = 30.0
    """Weight of the speed term (max_vel_x - v) / max_vel_x (Fox et al. 1997's velocity objective;
    not a DWB critic). With 10 the robot stalled facing the box of scenario1_static (turning away
    costs GoalAlign more than standing still costs); 30, 60 and 100 reached it in 16.7, 16.3 and 15.9 s."""
    dwa_resolution: float = 0.05
    """Cell size, m, that turns distances into DWB's units (its critics count costmap cells)."""

    def __post_init__(self) -> None:
        checks = [
            (self.dwa_sim_time > 0, "dwa_sim_time must be > 0"),
            (self.dwa_vx_samples >= 1 and self.dwa_vtheta_samples >= 1, "dwa_vx_samples, dwa_vtheta_samples >= 1"),
            (self.dwa_acc_lim_x > 0 and self.dwa_acc_lim_theta > 0, "dwa_acc_lim_x, dwa_acc_lim_theta must be > 0"),
            (
                0 <= self.dwa_min_vel_x <= self.dwa_max_vel_x and self.dwa_max_vel_x > 0,
                "0 <= dwa_min_vel_x <= dwa_max_vel_x, dwa_max_vel_x > 0",
            ),
            (self.dwa_max_vel_theta > 0, "dwa_max_vel_theta must be > 0"),
            (self.dwa_linear_granularity > 0 and self.dwa_resolution > 0, "dwa_linear_granularity, dwa_resolution > 0"),
            (self.dwa_robot_radius > 0 and self.dwa_safety_margin >= 0, "dwa_robot_radius > 0, dwa_safety_margin >= 0"),
            (self.dwa_inflation_radius >= self.dwa_robot_radius, "dwa_inflation_radius must be >= dwa_robot_radius"),
            (
                min(
                    self.dwa_obstacle_scale,
                    self.dwa_goal_dist_scale,
                    self.dwa_goal_align_scale,
                    self.dwa_speed_scale,
                    self.dwa_cost_scaling_factor,
                    self.dwa_forward_point_distance,
                )
                >= 0,
                "dwa scales must be >= 0",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise SettingsError(message)


BarrierSource = Literal["learned", "scan", "none"]


@dataclass(frozen=True)
class ControllerSettings:
    """Everything one agent's controller needs: the NMPC, the sampling and the barrier learning."""

    nmpc: NmpcSettings = field(default_factory=NmpcSettings)
    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    barrier: BarrierSettings = field(default_factory=BarrierSettings)
    scan_barrier: ScanBarrierSettings = field(default_factory=ScanBarrierSettings)
    dwa: DwaSettings = field(default_factory=DwaSettings)
    local_planner: LocalPlannerSettings = field(default_factory=LocalPlannerSettings)
    """Subgoals for the NMPC from the robot's own scans (robot_agent.local_planner); planner "none"
    heads straight for the goal as the paper does."""
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    """Moving obstacles from the robot's own scans (robot_agent.tracker), for the NMPC's track_slots."""
    barrier_source: BarrierSource = "learned"
    """Where the NMPC's barrier comes from: "learned" (NMPC-LBF: the network trained online on the
    scans), "scan" (the scan_cbf method: h computed from this scan's returns, no learning, see
    scan_barrier's settings) or "none" (no barrier at all: needs barrier_condition false, and the
    robot starts at once)."""
    reached_radius: float = 0.05
    """Axle distance to the goal, m, below which the robot stops and holds ("reached"); below
    e_ref so the world's e_ref test passes with margin."""
    goal_gain_radius: float = 0.4
    """Within this axle distance to the goal, m, Q's position weights are scaled by
    (goal_gain_radius / distance)^2 (at most goal_gain_max). The paper's quadratic cost pulls with
    a force proportional to the error, which near the goal is weaker than the cost of turning: a
    robot arriving sideways stalled 0.1-0.2 m from its goal (measured). 0 disables."""
    goal_gain_max: float = 16.0
    """Upper bound of that scale."""
    goal_align_weight: float = 1.0
    """Within goal_align_radius of the goal (and beyond e_ref), the NMPC's heading is pulled with
    this weight toward the bearing of the goal (or its opposite, nearer, when reversing is
    allowed), as Nav2 DWB's GoalAlign critic does. The look-ahead point's quadratic cost alone
    barely rewards turning when the goal is beside or behind the robot: a robot 0.25 m past its
    goal, the goal at 90 deg to its side, crept at 0.01 m/s for 20 s (corridor4/000, measured).
    0 disables (the paper)."""
    goal_align_radius: float = 0.6
    """Axle distance to the goal, m, within which goal_align_weight applies."""
    detour_angle: float = 0.9
    """Deadlock breaking without communication, the right-hand rule (as in Zhou et al., buffered
    Voronoi cells, RA-L 2017): when the straight line to the goal is blocked in the learned
    barrier (h_hat below detour_h_on within detour_probe m ahead), the goal direction is rotated
    clockwise by up to this angle, rad, so every robot passes every obstacle and every other
    robot on its right; robots meeting head-on or at a crossing then circulate instead of
    stopping nose to nose. 0 gives the paper's behaviour."""
    detour_h_on: float = 0.15
    """Barrier value on the straight path below which the detour starts (full at h <= 0)."""
    detour_probe: float = 0.8
    """How far ahead along the straight path to the goal the barrier is probed, m."""
    detour_release: float = 0.02
    """Per step decay of the detour once the path clears, so it does not chatter (0.02: 2.5 s)."""
    detour_ignores_static: bool = False
    """With the local planner: the straight path does not count as blocked by a settled wall:
    returns of clusters the tracker calls walls (reaching farther than track_max_radius), in
    cells the planner's grid holds as settled (mean evidence at least track_static_evidence) and
    mostly never saw free. The planner routes round walls; pillars, robots and robots standing in
    a row (their cells were free before) keep the right-hand rule. Off: its suite run was made on
    a tree with another track-slot layout (docs/decisions.md, "Goal approach"); on this code,
    without the back-up recovery, it frees doorway_narrow/001 (22.3 s) and leaves doorway/002 as
    it was (39.15 s), the rest not re-run. The back-up recovery fixed doorway_narrow/001 instead."""
    stall_backup_s: float = 3.0
    """Recovery from a static local minimum (Nav2's BackUp behaviour): a navigating robot whose
    axle moved less than 3 cm in this long, s, with the barrier at it below 0.05 and no moving
    track, backs up stall_backup_distance along its axis, then plans afresh (detour released,
    the planner's path dropped). Measured on the standard suite (docs/decisions.md, "Goal
    approach"): 62/62 against 61/62, no collision, 58 of 62 episodes unchanged to the millimetre;
    doorway_narrow/001, whose robot stood in the door with the detour rotating it into the post,
    reaches in 31.15 s. 0 disables (the paper)."""
    stall_backup_distance: float = 0.3
    """How far the stall recovery backs up, m (it ends after 2 s in any case)."""
    learn_period: int = 1
    """Learn on a scan only when the barrier in use would otherwise be older than learn_period Ts
    at the next step: 1 learns on every scan (age Ts, the default), 2 on every other one (age Ts
    or 2 Ts, the bar; half the sampling and training). While the barrier is not yet trusted
    (start-up) every scan is learned. A scan the agent skips (it fell behind) ages the barrier as
    before, and a barrier older than 2 Ts is never used (the robot brakes)."""
    train_before_solve: bool = False
    """The paper's order: sample and train on the new scan, then solve (barrier age 0, latency =
    update + solve). Default false: solve with the barrier of the previous scan (age Ts) and train
    after the command is out (Controller.learn), so the latency is the solve alone."""
    plan_after_command: bool = False
    """True: the local planner integrates a scan and plans (every planner_period steps, 3-4 ms)
    after the command is out, in Controller.learn, like the barrier update; a step steers by the
    subgoal planned from the previous scan and its latency holds no planning (bench controller
    control latency p95 7.4 against 9.6 ms). Off: on the standard suite doorway/002 timed out
    with it (one robot of four), where planning from this scan before the solve reaches."""

    def __post_init__(self) -> None:
        if not (self.goal_align_weight >= 0 and self.goal_align_radius >= 0):
            raise SettingsError("goal_align_weight and goal_align_radius must be >= 0")
        if self.learn_period not in (1, 2):
            raise SettingsError(
                f"learn_period must be 1 or 2 (the barrier is never used older than 2 Ts), got {self.learn_period}"
            )
        if self.barrier_source not in ("learned", "scan", "none"):
            raise SettingsError(f"barrier_source must be 'learned', 'scan' or 'none', got {self.barrier_source!r}")
        if self.barrier_source == "none" and self.nmpc.barrier_condition:
            raise SettingsError("barrier_source 'none' needs barrier_condition false (there is no barrier to keep)")


#: The dataclass groups of ControllerSettings; their leaf fields are flat settings too.
GROUPS = ("nmpc", "sampling", "barrier", "scan_barrier", "dwa", "local_planner", "tracker")
_GROUPS = GROUPS


def _leaf_fields() -> dict[str, tuple[str | None, dataclasses.Field, Any]]:
    """Flat name -> (group or None, field, resolved type) for every leaf setting."""
    leaves: dict[str, tuple[str | None, dataclasses.Field, Any]] = {}
    top_hints = typing.get_type_hints(ControllerSettings)
    for f in dataclasses.fields(ControllerSettings):
        if f.name in _GROUPS:
            cls = top_hints[f.name]
            hints = typing.get_type_hints(cls)
            for sub in dataclasses.fields(cls):
                if sub.name in leaves:
                    raise RuntimeError(f"setting name {sub.name!r} is not unique")
                leaves[sub.name] = (f.name, sub, hints[sub.name])
        else:
            leaves[f.name] = (None, f, top_hints[f.name])
    return leaves


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (for --help), first sentence."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


#: Upper bounds of the settings whose size sets an agent's memory or time: a scenario's [agent]
#: table or a command line must not make it allocate without end (horizon = 1e9 builds no NMPC).
MAXIMA = {
    "horizon": 1000,
    "samples_per_ray": 10_000,
    "epochs": 100_000,
    "startup_epochs_per_call": 100_000,
    "batch_size": 1 << 20,
    "replay_scans": 10_000,
    "eval_samples": 1 << 20,
    "fit_check_samples": 1 << 20,
    "max_iterations": 1_000_000,
    "track_slots": 256,
    "scan_max_returns": 16_384,
    "dwa_vx_samples": 1000,
    "dwa_vtheta_samples": 1000,
    "label_bound_stride": 100_000,
    "layer_sizes": 4096,  # neurons a layer
}
MAX_INTEGER = 10**9  # any other integer setting


def _checked_number(name: str, value: float | int) -> float | int:
    """value if finite and within MAXIMA (or MAX_INTEGER), else ValueError."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("expected a finite number")
    limit = MAXIMA.get(name, MAX_INTEGER if isinstance(value, int) else None)
    if limit is not None and value > limit:
        raise ValueError(f"expected at most {limit}")
    return value


def _coerce(name: str, kind: Any, value: Any) -> Any:
    """value converted to the field's type, or SettingsError naming the key."""
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            return None
        kind = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(kind), typing.get_args(kind)
    try:
        if origin is tuple:
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            items = list(value)
            item_types = args if (args and args[-1] is not Ellipsis) else (args[0],) * len(items)
            if len(items) != len(item_types):
                raise ValueError(f"expected {len(item_types)} values")
            return tuple(_coerce(name, t, v) for t, v in zip(item_types, items))
        if kind is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
                return value.lower() in ("true", "1", "yes", "on")
            raise ValueError("expected true or false")
        if kind is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError("expected an integer")
            return _checked_number(name, int(value))
        if kind is float:
            if isinstance(value, bool):
                raise ValueError("expected a number")
            return _checked_number(name, float(value))
        if kind is str:
            if not isinstance(value, str):
                raise ValueError("expected a string")
            return value
        if typing.get_origin(kind) is typing.Literal:
            if value not in typing.get_args(kind):
                raise ValueError(f"expected one of {typing.get_args(kind)}")
            return value
    except (TypeError, ValueError) as exc:
        raise SettingsError(f"setting {name!r}: bad value {value!r} ({exc})") from None
    return value


def _known_hint(key: str, leaves: Mapping[str, Any]) -> str:
    """The closest known setting names (one line: there are over a hundred), and where all are."""
    close = difflib.get_close_matches(str(key), list(leaves), n=3, cutoff=0.6)
    where = f"`nmpc-lbf agent --help` lists all {len(leaves)}"
    return f"did you mean {', '.join(close)}? ({where})" if close else where


def settings_from_overrides(overrides: Mapping[str, Any], base: ControllerSettings | None = None) -> ControllerSettings:
    """`base` (default: the defaults) with flat overrides {field name: value} applied.

    Raises SettingsError naming an unknown key or a value that is not of the field's type or
    fails the dataclass's own checks.
    """
    base = base or ControllerSettings()
    leaves = _leaf_fields()
    changes: dict[str | None, dict[str, Any]] = {}
    for key, value in overrides.items():
        if key not in leaves:
            raise SettingsError(f"unknown controller setting {key!r}; {_known_hint(key, leaves)}")
        group, f, kind = leaves[key]
        changes.setdefault(group, {})[key] = _coerce(key, kind, value)
    try:
        groups = {g: dataclasses.replace(getattr(base, g), **changes[g]) for g in _GROUPS if g in changes}
        return dataclasses.replace(base, **groups, **changes.get(None, {}))
    except (TypeError, ValueError) as exc:
        names = ", ".join(sorted(k for c in changes.values() for k in c))
        raise SettingsError(f"controller settings {names}: {exc}") from None


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One `--field-name` option per leaf setting; unset options keep the dataclass default."""
    group = parser.add_argument_group("controller settings (defaults are the paper's)")
    top = typing.get_type_hints(ControllerSettings)
    for name, (owner, f, _kind) in _leaf_fields().items():
        default = _default(f)
        doc = field_docs(top[owner] if owner else ControllerSettings).get(name, "").replace("%", "%%")
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest="setting_" + name,
            default=None,
            metavar="VALUE",
            help=f"{doc} (default: {default!r})".strip(),
        )


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The flat overrides {name: text} given on a command line built with `add_settings_arguments`."""
    return {
        key[len("setting_") :]: value
        for key, value in vars(args).items()
        if key.startswith("setting_") and value is not None
    }


def settings_from_args(args: argparse.Namespace, base: ControllerSettings | None = None) -> ControllerSettings:
    """ControllerSettings from a namespace parsed with `add_settings_arguments` (over `base`)."""
    return settings_from_overrides(overrides_from_args(args), base)
