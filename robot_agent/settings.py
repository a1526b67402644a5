"""Controller settings as frozen dataclasses, with the paper's defaults written once.

`NmpcSettings` holds the optimal-control problem; `ControllerSettings` composes it with the
learning engineer's `SamplingSettings` and `BarrierSettings`. The command line and the scenario's
[agent] table are both derived from these dataclasses:

- `add_settings_arguments(parser)` adds one `--name` option per leaf field (defaults shown);
- `settings_from_args(args)` builds `ControllerSettings` back from the parsed namespace;
- `settings_from_overrides({"horizon": 20, ...})` applies a flat table of overrides and raises
  `SettingsError` naming any unknown key or bad value.

Leaf field names are unique across the three dataclasses, so a flat key names one field.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import textwrap
import typing
from dataclasses import dataclass, field
from typing import Any, Mapping

from robot_agent.barrier import BarrierSettings
from robot_agent.sampling import SamplingSettings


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
    side_bias: float = 0.3
    """Deadlock breaking without communication: a cost side_bias * w * sigma((h_on - h)/h_width)
    that, where the barrier is close to active, prefers turning right (w < 0: the look-ahead point
    moves to the right), so robots meeting head-on pass each other consistently right-hand side.
    0 gives the paper's cost."""
    side_bias_h_on: float = 0.35
    """Barrier value below which the side bias is (smoothly) switched on."""
    side_bias_h_width: float = 0.05
    """Width of the smooth switch of the side bias, in barrier units."""
    solver: str = "ipopt"
    """"ipopt" (default: warm-started primal and dual, 2 iterations a step) or "fatrop" (stage-wise
    structure, but it does not warm start its duals: 8-9 iterations). Measured on the bench
    sequence, same load: ipopt solve p50/p95 8.4/10.1 ms, fatrop 14.8/20.6 ms."""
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
            (self.side_bias >= 0 and self.side_bias_h_width > 0, "side_bias >= 0, side_bias_h_width > 0"),
            (self.solver in ("fatrop", "ipopt"), "solver must be 'fatrop' or 'ipopt'"),
            (self.max_iterations >= 1 and self.tolerance > 0, "max_iterations >= 1, tolerance > 0"),
            (self.state_bounds is None or len(self.state_bounds) == 4, "state_bounds: 4 values or None"),
        ]
        for ok, message in checks:
            if not ok:
                raise SettingsError(message)


@dataclass(frozen=True)
class ControllerSettings:
    """Everything one agent's controller needs: the NMPC, the sampling and the barrier learning."""

    nmpc: NmpcSettings = field(default_factory=NmpcSettings)
    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    barrier: BarrierSettings = field(default_factory=BarrierSettings)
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
    train_before_solve: bool = False
    """The paper's order: sample and train on the new scan, then solve (barrier age 0, latency =
    update + solve). Default false: solve with the barrier of the previous scan (age Ts) and train
    after the command is out (Controller.learn), so the latency is the solve alone."""


_GROUPS = ("nmpc", "sampling", "barrier")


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
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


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
            return int(value)
        if kind is float:
            if isinstance(value, bool):
                raise ValueError("expected a number")
            return float(value)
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
            raise SettingsError(f"unknown controller setting {key!r}; known: {', '.join(sorted(leaves))}")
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
    for name, (owner, f, kind) in _leaf_fields().items():
        default = _default(f)
        doc = field_docs(top[owner] if owner else ControllerSettings).get(name, "").replace("%", "%%")
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest="setting_" + name,
            default=None,
            metavar="VALUE",
            help=f"{doc} (default: {default!r})".strip(),
        )


def settings_from_args(args: argparse.Namespace, base: ControllerSettings | None = None) -> ControllerSettings:
    """ControllerSettings from a namespace parsed with `add_settings_arguments` (over `base`)."""
    overrides = {
        key[len("setting_"):]: value
        for key, value in vars(args).items()
        if key.startswith("setting_") and value is not None
    }
    return settings_from_overrides(overrides, base)
