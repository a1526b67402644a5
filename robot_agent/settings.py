"""Controller settings as frozen dataclasses, with the paper's defaults written once.

`NmpcSettings` holds the optimal-control problem; `ControllerSettings` composes it with the
learning engineer's `SamplingSettings` and `BarrierSettings`, and with the settings of the
evaluation's other methods (robot_agent.methods): `ScanBarrierSettings` (scan_cbf) and
`DwaSettings` (dwa). The command line and the scenario's [agent] table are both derived from
these dataclasses:

- `add_settings_arguments(parser)` adds one `--name` option per leaf field (one line of help each:
  the first sentence of the field's docstring and its default; docs/settings.md has the reasons);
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
import re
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
    """Prediction horizon Np, steps."""
    dt: float = 0.05
    """Sampling time Ts, s (must equal the world's control period)."""
    q_weights: tuple[float, float, float] = (5.0, 5.0, 0.05)
    """State cost weights Q = diag(qx, qy, qtheta) on the look-ahead point, 3 values.
    qtheta counts only when the goal has a heading."""
    r_weights: tuple[float, float] = (2.0, 0.5)
    """Input cost weights R = diag(rv, rw) on (v, w), 2 values."""
    gamma: float = 0.1
    """Decay rate of the barrier condition h(k+1) - h(k) + gamma h(k) >= 0, in (0, 1]."""
    e_ref: float = 0.1
    """Goal tolerance on the axle centre, m (as the world judges success)."""
    lookahead: float = 0.05
    """Distance a of the controlled point ahead of the axle, m (> 0).
    delta must exceed the robot radius + a for the barrier at that point to protect the whole body."""
    v_max: float = 0.22
    """Bound on |v|, m/s (the TurtleBot3 Burger's)."""
    w_max: float = 2.84
    """Bound on |w|, rad/s (the TurtleBot3 Burger's)."""
    allow_reverse: bool = True
    """Allow reversing: true -v_max <= v <= v_max (the paper's bounds), false v >= 0.
    A forward-only robot that overshoots its goal must turn round, which the horizon does not see."""
    state_bounds: tuple[float, float, float, float] | None = None
    """Optional box xmin,ymin,xmax,ymax on the look-ahead point, m (none: unbounded)."""
    barrier_condition: bool = True
    """Keep the barrier condition in the constraints (false: the plain NMPC)."""
    slack_weight: float = 1e4
    """L1 weight on the barrier condition's slack (> 0).
    The slack keeps a solve feasible where a hard condition is not (h_hat slightly negative at the robot)."""
    slack_tolerance: float = 1e-3
    """Most slack a solve may need and still be applied; above it the robot brakes.
    Driving on with the slack pushed the neighbours deeper into the band in dense swaps; 1e9
    keeps the paper's soft condition."""
    side_bias: float = 0.3
    """Weight of a cost on w that prefers turning right where the barrier is nearly active (0: off).
    The cost side_bias * w * sigma((side_bias_h_on - h) / side_bias_h_width) makes robots meeting
    head-on pass each other on the right, without communication."""
    side_bias_h_on: float = 0.35
    """Barrier value below which the side bias is switched on (smoothly), barrier units."""
    side_bias_h_width: float = 0.05
    """Width of the side bias's smooth switch, barrier units."""
    track_slots: int = 4
    """Tracked moving obstacles the NMPC keeps clear of, each by its own condition (0: none).
    Each is a barrier condition on the obstacle's predicted position; it needs the barrier
    condition and the local planner's grid (by which the tracker tells moving from static)."""
    track_gamma: float = 0.2
    """Decay rate of the tracked obstacles' barrier condition, in (0, 1].
    The condition is g(k+1) - g(k) + track_gamma g(k) >= 0, g the look-ahead point's distance to the
    obstacle's predicted disc inflated by delta."""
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
    """Sharpness k of the smooth minimum over the returns, 1/m.
    The smooth minimum is never above the nearest distance and at most log(n) / k below it for n
    returns about equally near, so h errs on the safe side."""
    scan_max_returns: int = 64
    """Returns kept, the nearest after thinning (a fixed count, so the NLP is built once).
    Unused slots are padded with far points that contribute exactly 0."""
    scan_spacing: float = 0.05
    """Thinning cell size, m: at most one return (the nearest) per square cell.
    A wall seen by many rays then does not weigh as many points in the smooth minimum."""
    scan_range: float = 1.5
    """Only returns within this distance of the robot are used, m (the learned method's d_max)."""
    scan_cap: float = 0.95
    """Distance cap c, m: h <= c - delta, so free space reads as safe as in the learned barrier."""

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
    """Highest |w|, rad/s (DWB max_vel_theta; below the Burger's own w_max)."""
    dwa_linear_granularity: float = 0.05
    """Largest step between checked poses of a rollout at top speed, m (DWB linear_granularity)."""
    dwa_robot_radius: float = 0.105
    """Robot radius, m (the costmap's robot_radius)."""
    dwa_safety_margin: float = 0.02
    """Clearance beyond the robot radius each rollout pose must keep from every return, m.
    Each checked pose also keeps the distance a disc between two checked poses can lose, computed."""
    dwa_obstacle_scale: float = 0.02
    """Weight of the largest inflation cost (0..252) along the rollout (DWB BaseObstacle.scale)."""
    dwa_inflation_radius: float = 0.55
    """Distance beyond which the inflation cost is 0, m (costmap inflation_radius)."""
    dwa_cost_scaling_factor: float = 3.0
    """Decay of the inflation cost 252 exp(-factor (d - radius)), 1/m (cost_scaling_factor)."""
    dwa_goal_dist_scale: float = 24.0
    """Weight of the rollout end's distance to the goal, in cells (DWB GoalDist.scale)."""
    dwa_goal_align_scale: float = 24.0
    """Weight of the goal distance of a point ahead of the rollout's end (DWB GoalAlign.scale)."""
    dwa_forward_point_distance: float = 0.1
    """How far ahead of the rollout's end GoalAlign's point is, m (DWB forward_point_distance)."""
    dwa_speed_scale: float = 30.0
    """Weight of the speed term (max_vel_x - v) / max_vel_x (Fox et al. 1997; not a DWB critic).
    Without enough of it the robot stood still facing an obstacle in front of its goal."""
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
    """The NMPC's barrier: "learned" (NMPC-LBF), "scan" (this scan's returns) or "none".
    "scan" is the scan_cbf method's; "none" needs barrier_condition false; with either nothing is
    learned and the robot starts at once."""
    reached_radius: float = 0.05
    """Axle distance to the goal below which the robot stops and holds ("reached"), m.
    It is below e_ref, so the world's e_ref test passes with margin."""
    goal_gain_radius: float = 0.4
    """Goal distance within which Q's position weights grow as (radius / distance)^2, m (0: off).
    The distance is the axle's; near the goal the quadratic cost pulls more weakly than turning
    costs, and a robot arriving sideways stalled short of its goal."""
    goal_gain_max: float = 16.0
    """Upper bound of the goal gain's scale of Q's position weights."""
    goal_align_weight: float = 1.0
    """Weight pulling the heading onto the goal's bearing within goal_align_radius (0: off).
    As Nav2 DWB's GoalAlign (the bearing's opposite when that is nearer and reversing is allowed):
    the look-ahead point's cost alone barely pays for turning onto a goal beside or behind the robot."""
    goal_align_radius: float = 0.6
    """Axle distance to the goal within which goal_align_weight applies, m."""
    detour_angle: float = 0.9
    """Largest clockwise turn of the goal direction when the way is blocked, rad (0: off).
    The right-hand rule without communication (as in Zhou et al., RA-L 2017): every robot passes
    obstacles and other robots on its right, so head-on pairs and crossings circulate."""
    detour_h_on: float = 0.15
    """Barrier value on the straight path below which the detour starts (full at h <= 0)."""
    detour_probe: float = 0.8
    """How far ahead along the straight path to the goal the barrier is probed, m."""
    detour_release: float = 0.02
    """Per-step decay of the detour once the path clears, so that it does not chatter."""
    stall_backup_s: float = 3.0
    """Time a navigating robot may stand still against its barrier before it backs up, s (0: off).
    Nav2's BackUp recovery: with the axle moved less than 3 cm, h at it below 0.05 and no moving
    track, it backs up stall_backup_distance and plans afresh."""
    stall_backup_distance: float = 0.3
    """How far the stall recovery backs up, m (it ends after 2 s in any case)."""
    train_before_solve: bool = False
    """The paper's order: sample and train on the new scan, then solve (latency = update + solve).
    False solves with the previous scan's barrier (age Ts) and trains after the command is out
    (Controller.learn), so the latency is the solve alone."""

    def __post_init__(self) -> None:
        if not (self.goal_align_weight >= 0 and self.goal_align_radius >= 0):
            raise SettingsError("goal_align_weight and goal_align_radius must be >= 0")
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


#: Words that end in a full stop without ending the sentence ("e.g. 0.05", "Fox et al. 1997").
_ABBREVIATIONS = frozenset({"e.g", "i.e", "cf", "vs", "al", "approx", "eq", "eqs", "fig", "resp", "viz"})
#: A full stop (or ! or ?), closing quotes or brackets after it, then white space or the end.
_SENTENCE_END = re.compile(r"(?<!\.)[.!?](?!\.)[\"')\]]*(?=\s|$)")


def first_sentence(text: str) -> str:
    """The first sentence of `text`, white space collapsed: up to the first full stop that is
    followed by white space (so decimals such as 0.05 never end it) and does not close an
    abbreviation such as "e.g." or "i.e."; an ellipsis does not end it either."""
    text = " ".join(text.split())
    for match in _SENTENCE_END.finditer(text):
        word = text[: match.start()].rsplit(" ", 1)[-1].lstrip("(\"'[").lower()
        if word not in _ABBREVIATIONS:
            return text[: match.end()]
    return text


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The first sentence of the docstring written under each field of a dataclass (for --help)."""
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
            docs[node.target.id] = first_sentence(after.value.value)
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


def default_text(value: Any) -> str:
    """A setting's default as it would be written on the command line (true, 5.0,5.0,0.05, none)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return ",".join(default_text(v) for v in value)
    return value if isinstance(value, str) else repr(value)


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One `--field-name` option per leaf setting; unset options keep the dataclass default.

    Each option's help is one line: the first sentence of the field's docstring (what it is, its
    unit) and its default. The reasons for the defaults are in docs/settings.md.
    """
    group = parser.add_argument_group(
        "controller settings (the reasons for the defaults: docs/settings.md)",
        "each is also a key of a scenario's [agent] table",
    )
    top = typing.get_type_hints(ControllerSettings)
    for name, (owner, f, _kind) in _leaf_fields().items():
        doc = field_docs(top[owner] if owner else ControllerSettings).get(name, "").removesuffix(".")
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest="setting_" + name,
            default=None,
            metavar="VALUE",
            help=f"{doc} (default: {default_text(_default(f))})".strip().replace("%", "%%"),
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
