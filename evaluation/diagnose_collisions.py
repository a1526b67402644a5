"""Why robots collide: run one episode in-process, record every robot's controller at every step, and
explain each collision from that record.

    python -m evaluation.diagnose_collisions SCENARIO.toml [--method nmpc_lbf] [--window 1.0]
    python -m evaluation.diagnose_collisions SUITE.toml --episode swap16/000 [--until 30]
    python -m evaluation.diagnose_collisions --load TRACE.pkl      # re-analyse a saved record

The episode runs as evaluation.episode runs it (the world's step function, the wire's bytes, the
controller's step then learn), but the loop also keeps, per step and robot: the true pose, the
command, the diagnostics (phase, fallback, max_slack, min_predicted_h, barrier_age_s), the right-hand
detour share, the plan, and the barrier the controller used evaluated at its own look-ahead point
now and at the plan's next point. Everything is measured against ground truth:

- h_true(p): distance from the look-ahead point p to the nearest true surface (other robots'
  bodies, obstacles, walls) minus delta: the h an exact, current barrier would read.
- h_snap(p): the same distance to the world as it was at the stamp of the scan the barrier was
  built from (barrier_age_s earlier): what a perfect barrier of that scan would read. So
  h_believed - h_snap is the barrier's fit error and h_snap - h_true is the world's motion since
  that scan (the barrier is a picture of a static world).

Per collision pair it prints the last `window` seconds: clearance, each robot's speed, the part of
the closing speed each one drove, phase, fallback, slack, min_predicted_h, and the verdict on the
candidate causes of issue 13 (a) static neighbour while both close, (b) the barrier's age, (c) a
brake fallback, (d) right-hand detours converging, (e) slack, (f) occlusion, each with its number.
`run_traced(..., controller_factory=...)` lets a script try a modified controller on the same scene;
three prototypes of issue 13's fixes come with it (`prototype_factory`: --robust-margin, --brake-on-slack,
--hold-depth). What they measured is in docs/decisions.md, "Dense swaps: why they collide".
"""

from __future__ import annotations

import argparse
import math
import pickle
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from evaluation.episode import controller_overrides, parse_method, wire_observation
from robot_agent.node import safe_command
from world_server.scenario import ROBOT_RADIUS, Scenario, load_scenario, parse_scenario
from world_server.sim import COLLISION, GOAL_REACHED, World

#: verdict labels, the candidates of issue 13
CAUSES = {
    "a": "static neighbour: own plan safe w.r.t. its snapshot, the neighbour drove into it",
    "b": "barrier age: the neighbour moved during the barrier's age (the scan it was built from)",
    "c": "brake fallback in the window",
    "d": "right-hand detours converging (both detouring, crowded contact point)",
    "e": "slack let the condition go",
    "f": "occlusion: the neighbour was not the nearest return in its direction",
    "fit": "the barrier read safer than its own scan (fit error > 2 cm)",
}
SLACK_ON = 1e-3  # max_slack above this counts as the condition let go
FIT_ON = 0.02  # m: believed h above the scan's own geometry by more than this is a fit error


@dataclass
class Trace:
    """Per step k (rows) and robot i (columns) what the world and every controller did."""

    names: list[str]
    dt: float
    delta: float
    lookahead: float
    method: str
    scenario: str
    gamma: float = 0.1
    t: list = field(default_factory=list)  # (K,)
    poses: list = field(default_factory=list)  # (K, N, 3) true axle poses at step k
    commands: list = field(default_factory=list)  # (K, N, 2) applied over [k, k+1]
    phase: list = field(default_factory=list)  # (K, N) str
    fallback: list = field(default_factory=list)  # (K, N) str
    max_slack: list = field(default_factory=list)  # (K, N)
    min_pred_h: list = field(default_factory=list)  # (K, N)
    age: list = field(default_factory=list)  # (K, N) barrier age, s
    detour: list = field(default_factory=list)  # (K, N) right-hand detour share 0..1
    iterations: list = field(default_factory=list)  # (K, N)
    h_now: list = field(default_factory=list)  # (K, N) barrier used, at p(k)
    h_next: list = field(default_factory=list)  # (K, N) barrier used, at the plan's p(k+1)
    p_next: list = field(default_factory=list)  # (K, N, 2) the plan's p(k+1)
    obstacle_now: list = field(default_factory=list)  # (K, N) distance p(k) -> nearest obstacle/wall surface
    obstacle_next: list = field(default_factory=list)  # (K, N) distance plan p(k+1) -> nearest obstacle/wall
    visible_gap: list = field(default_factory=list)  # (K, N) scan's sector min - true distance to nearest robot
    plans: list = field(default_factory=list)  # (K, N, Np+1, 3) float32 predicted axle poses
    events: list = field(default_factory=list)  # (t, robot, other)
    reached: dict = field(default_factory=dict)  # robot -> time it reached its goal (the world's judgement)
    wall_s: float = 0.0

    def arrays(self) -> None:
        """Turn the lists into arrays (once, after the run)."""
        for name in (
            "t",
            "poses",
            "commands",
            "max_slack",
            "min_pred_h",
            "age",
            "detour",
            "iterations",
            "h_now",
            "h_next",
            "p_next",
            "obstacle_now",
            "obstacle_next",
            "visible_gap",
        ):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float))
        self.phase = np.asarray(self.phase, dtype=object)
        self.fallback = np.asarray(self.fallback, dtype=object)
        self.plans = np.asarray(self.plans, dtype=np.float32) if len(self.plans) else np.zeros((0,))

    def save(self, path: Path) -> None:
        with open(path, "wb") as f:
            pickle.dump(self, f, protocol=pickle.HIGHEST_PROTOCOL)

    @staticmethod
    def load(path: Path) -> "Trace":
        with open(path, "rb") as f:
            return pickle.load(f)


def _barrier_used(controller, scan, pose):
    """The barrier model and parameter vector the last step solved with (None, None if none)."""
    model = getattr(controller, "barrier_model", None)
    source = getattr(controller, "source", None)
    if model is None or source is None:
        return None, None
    if source == "scan":
        return model, model.parameters(scan, pose)
    if source == "learned":
        return model, getattr(controller, "_params", None)
    return None, None


def _lookahead(poses: np.ndarray, a: float) -> np.ndarray:
    return poses[..., :2] + a * np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], axis=-1)


def _visible_gap(world: World, observation, i: int) -> float:
    """Scan's minimum within +-5 degrees of the nearest other robot's bearing minus the true distance
    from the axle to that robot's surface: about 0 when it is seen, > 0 when something hides it
    (never < 0 by more than the ray spacing: a nearer return would be a nearer surface)."""
    p = world.poses
    if len(p) < 2:
        return 0.0
    d = np.hypot(*(p[:, :2] - p[i, :2]).T)
    d[i] = np.inf
    j = int(np.argmin(d))
    expected = d[j] - ROBOT_RADIUS
    if expected > world.scenario.lidar.range_max:
        return 0.0
    bearing = math.atan2(p[j, 1] - p[i, 1], p[j, 0] - p[i, 0]) - p[i, 2]
    rays = len(observation.ranges)
    k = int(round((bearing % (2 * math.pi)) / (2 * math.pi) * rays)) % rays
    sector = np.asarray(observation.ranges)[[(k + o) % rays for o in range(-5, 6)]].astype(float)
    sector = np.where(np.isneginf(sector), world.scenario.lidar.range_min, sector)
    return float(np.min(sector) - expected)


def _interrupted(trace: Trace) -> bool:
    """True once Ctrl-C (SIGINT) was pressed: the run stops after the current step and the
    record so far is analysed (and saved), rather than lost."""
    return bool(getattr(trace, "_stop", False))


def run_traced(
    scenario: Scenario,
    method: str = "nmpc_lbf",
    until: float | None = None,
    controller_factory: Callable | None = None,
    stop_after: int | None = None,
    progress: bool = False,
) -> Trace:
    """Run `scenario` in-process with every robot on `method` (a spec "NAME[:key=value...]") and
    record everything (see Trace). controller_factory(name, overrides, goal) replaces
    robot_agent.methods.build_controller (for prototypes). Stops at the world's end, at `until`
    s, or once `stop_after` collision pairs have happened (plus the window is already recorded)."""
    from robot_agent.methods import build_controller

    world = World(scenario)
    name, variant = parse_method(method)
    overrides = {**controller_overrides(scenario), **variant}
    factory = controller_factory or build_controller
    controllers = {spec.name: factory(name, overrides, spec.goal) for spec in scenario.robots}
    first = next(iter(controllers.values()))
    settings = first.settings
    trace = Trace(
        names=list(world.names),
        dt=world.dt,
        delta=float(settings.sampling.delta),
        lookahead=float(settings.nmpc.lookahead),
        method=method,
        scenario=scenario.world.name,
        gamma=float(settings.nmpc.gamma),
    )
    a = trace.lookahead
    horizon = settings.nmpc.horizon
    n = len(world.names)
    pairs: set[frozenset] = set()
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, lambda *_: setattr(trace, "_stop", True))
    wall0 = time.perf_counter()
    try:
        while not world.finished and (until is None or world.t < until - 1e-9) and not _interrupted(trace):
            observations = world.observe()
            commands: dict[str, tuple[float, float]] = {}
            row = {
                key: np.zeros(n)
                for key in ("max_slack", "min_pred_h", "age", "detour", "iterations", "h_now", "h_next", "gap")
            }
            phase, fallback = [""] * n, [""] * n
            p_next = _lookahead(world.poses, a).copy()
            plans = np.repeat(world.poses[:, None, :], horizon + 1, axis=1)
            for i, robot in enumerate(world.names):
                row["gap"][i] = _visible_gap(world, observations[robot], i)
                if world.has_collided(robot):
                    phase[i] = "collided"
                    row["h_now"][i] = row["h_next"][i] = np.nan
                    continue
                controller = controllers[robot]
                scan, pose = wire_observation(robot, observations[robot], scenario)
                result = controller.step(scan, pose)
                commands[robot] = safe_command(result.command)
                model, params = _barrier_used(controller, scan, pose)
                d = result.diagnostics
                phase[i], fallback[i] = d.phase, d.fallback
                row["max_slack"][i], row["min_pred_h"][i], row["age"][i] = (
                    d.max_slack,
                    d.min_predicted_h,
                    d.barrier_age_s,
                )
                row["iterations"][i] = d.solver_iterations
                row["detour"][i] = float(getattr(controller, "detour", 0.0))
                plan = np.asarray(result.plan, dtype=float)
                if plan.shape == (horizon + 1, 3):
                    plans[i] = plan
                    p_next[i] = _lookahead(plan[1], a)
                p_now = _lookahead(world.poses[i], a)
                if model is not None and params is not None:
                    h = model.evaluate(params, np.vstack([p_now, p_next[i]]))
                    row["h_now"][i], row["h_next"][i] = float(h[0]), float(h[1])
                else:
                    row["h_now"][i] = row["h_next"][i] = np.nan
                controller.learn()
            p_now_all = _lookahead(world.poses, a)
            trace.t.append(world.t)
            trace.poses.append(world.poses.copy())
            trace.commands.append([commands.get(r, (0.0, 0.0)) for r in world.names])
            trace.phase.append(phase)
            trace.fallback.append(fallback)
            for key in ("max_slack", "min_pred_h", "age", "detour", "iterations", "h_now", "h_next"):
                getattr(trace, key).append(row[key])
            trace.visible_gap.append(row["gap"])
            trace.p_next.append(p_next)
            trace.obstacle_now.append(world.scene.signed_distances(p_now_all, world.t).min(axis=1, initial=np.inf))
            trace.obstacle_next.append(
                world.scene.signed_distances(p_next, world.t + world.dt).min(axis=1, initial=np.inf)
            )
            trace.plans.append(plans.astype(np.float32))
            for event in world.step(commands):
                if event.kind == GOAL_REACHED:
                    trace.reached[event.robot] = round(event.t, 6)
                if event.kind == COLLISION:
                    trace.events.append((round(event.t, 6), event.robot, event.other))
                    pairs.add(frozenset((event.robot, event.other)))
            if progress and world.step_index % 100 == 0:
                print(
                    f"  t={world.t:6.1f} s  collisions={len(trace.events)}  wall={time.perf_counter() - wall0:6.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            if stop_after is not None and len(pairs) >= stop_after:
                break
        # the final poses, so the contact step's clearance is in the record
        trace.t.append(world.t)
        trace.poses.append(world.poses.copy())
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, previous)
        for controller in controllers.values():
            controller.close()
    trace.wall_s = time.perf_counter() - wall0
    trace.arrays()
    return trace


# ---- analysis ------------------------------------------------------------------------------------------------


def _surface_distance(points: np.ndarray, centres: np.ndarray, exclude: int) -> np.ndarray:
    """(M,) distance from points (M, 2) to the nearest robot body among centres (N, 2) except `exclude`."""
    d = np.hypot(points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1]) - ROBOT_RADIUS
    d[:, exclude] = np.inf
    return d.min(axis=1)


@dataclass
class PairReport:
    pair: tuple[str, str]
    t: float  # contact time (the world's collision event)
    step: int  # contact step index: the collision happened over [step - 1, step]
    clearance_before: float
    clearance_at: float
    closing_speed: float  # m/s, over the last step
    drive: dict  # robot -> m/s of its own velocity toward the other over the last step
    speed: dict  # robot -> |v| commanded over the last step
    phase: dict
    fallbacks: dict  # robot -> {kind: count} in the window
    slack: dict  # robot -> max slack in the window
    slack_last: dict  # robot -> max slack over the last 0.5 s
    min_pred_h: dict  # robot -> min_predicted_h at the last step
    h_believed: dict  # robot -> barrier used at its own p, last step
    h_snap: dict  # robot -> exact h at its p against the world of its barrier's scan
    h_true: dict  # robot -> exact h at its p against the world now (last step)
    h_next_believed: dict  # robot -> barrier used at plan's p(k+1)
    h_next_snap: dict  # robot -> exact h at plan's p(k+1) against the barrier's world
    h_next_true: dict  # robot -> exact h at p(k+1) actually reached against the world at k+1
    other_moved_lag: dict  # robot -> m the other closed toward it during the barrier's age
    other_moved_step: dict  # robot -> m the other closed toward it during the last step
    age: dict
    detour: dict
    visible_gap: dict  # robot -> max over the last 0.5 s (m)
    crowd: int  # other robots within 1 m of the contact point
    centre_distance: float  # m, contact point from the arena's centre
    series: dict  # the last window, step by step, for printing
    causes: list


def _window_indices(trace: Trace, step: int, window: float) -> range:
    w = int(round(window / trace.dt))
    return range(max(0, step - w), step)


def analyse(trace: Trace, window: float = 1.0) -> list[PairReport]:
    """One report per colliding pair (first contact), in time order."""
    index = {name: i for i, name in enumerate(trace.names)}
    seen: set[frozenset] = set()
    reports = []
    poses = trace.poses
    a, delta, dt = trace.lookahead, trace.delta, trace.dt
    for t, robot, other in sorted(trace.events):
        if other not in index:  # obstacle or wall
            pair_key = frozenset((robot, other))
        else:
            pair_key = frozenset((robot, other))
        if pair_key in seen:
            continue
        seen.add(pair_key)
        if other not in index:
            reports.append(_obstacle_report(trace, robot, other, t, window))
            continue
        reports.append(_pair_report(trace, index, robot, other, t, window, a, delta, dt, poses))
    return reports


def _obstacle_report(trace: Trace, robot: str, other: str, t: float, window: float) -> PairReport:
    i = trace.names.index(robot)
    step = int(round(t / trace.dt))
    k = step - 1
    empty = {robot: math.nan}
    return PairReport(
        pair=(robot, other),
        t=t,
        step=step,
        clearance_before=math.nan,
        clearance_at=math.nan,
        closing_speed=math.nan,
        drive=empty,
        speed={robot: float(trace.commands[k, i, 0])},
        phase={robot: trace.phase[k, i]},
        fallbacks={robot: {}},
        slack={robot: float(trace.max_slack[k, i])},
        slack_last=empty,
        min_pred_h={robot: float(trace.min_pred_h[k, i])},
        h_believed={robot: float(trace.h_now[k, i])},
        h_snap=empty,
        h_true={robot: float(trace.obstacle_now[k, i] - trace.delta)},
        h_next_believed=empty,
        h_next_snap=empty,
        h_next_true=empty,
        other_moved_lag=empty,
        other_moved_step=empty,
        age={robot: float(trace.age[k, i])},
        detour={robot: float(trace.detour[k, i])},
        visible_gap=empty,
        crowd=0,
        centre_distance=math.nan,
        series={},
        causes=["obstacle"],
    )


def _pair_report(trace, index, robot, other, t, window, a, delta, dt, poses) -> PairReport:
    i, j = index[robot], index[other]
    step = int(round(t / dt))
    k = step - 1  # the last control step before contact
    centres = poses[:, :, :2]
    gap = np.hypot(*(centres[:, i] - centres[:, j]).T) - 2 * ROBOT_RADIUS
    steps = _window_indices(trace, step, window)
    late = _window_indices(trace, step, min(window, 0.5))

    def heading(r, s):
        th = poses[s, r, 2]
        return np.array([math.cos(th), math.sin(th)])

    def toward(r, q, s):  # unit vector r -> q at step s
        d = centres[s, q] - centres[s, r]
        return d / max(float(np.hypot(*d)), 1e-9)

    out = {
        key: {}
        for key in (
            "drive",
            "speed",
            "phase",
            "fallbacks",
            "slack",
            "slack_last",
            "min_pred_h",
            "h_believed",
            "h_snap",
            "h_true",
            "h_next_believed",
            "h_next_snap",
            "h_next_true",
            "other_moved_lag",
            "other_moved_step",
            "age",
            "detour",
            "visible_gap",
        )
    }
    for r, q in ((i, j), (j, i)):
        name = trace.names[r]
        v = float(trace.commands[k, r, 0])
        # displacement of r over the last step, toward q
        out["drive"][name] = float(np.dot(centres[step, r] - centres[k, r], toward(r, q, k)) / dt)
        out["speed"][name] = abs(v)
        out["phase"][name] = str(trace.phase[k, r])
        kinds: dict[str, int] = {}
        for s in steps:
            if trace.fallback[s, r]:
                kinds[trace.fallback[s, r]] = kinds.get(trace.fallback[s, r], 0) + 1
        out["fallbacks"][name] = kinds
        out["slack"][name] = float(np.max(trace.max_slack[list(steps), r], initial=0.0))
        out["slack_last"][name] = float(np.max(trace.max_slack[list(late), r], initial=0.0))
        out["min_pred_h"][name] = float(trace.min_pred_h[k, r])
        out["age"][name] = float(trace.age[k, r])
        out["detour"][name] = float(trace.detour[k, r])
        out["visible_gap"][name] = float(np.max(trace.visible_gap[list(late), r], initial=0.0))
        lag = int(round(trace.age[k, r] / dt))
        ks = max(0, k - lag)  # the step of the scan the barrier was built from
        p_now = _lookahead(poses[k, r], a)
        p_next_plan = trace.p_next[k, r]
        p_next_real = _lookahead(poses[step, r], a)
        out["h_believed"][name] = float(trace.h_now[k, r])
        out["h_next_believed"][name] = float(trace.h_next[k, r])
        # exact h against robots at the scan's step (obstacles are static here: the recorded distance)
        robots_snap = _surface_distance(np.vstack([p_now, p_next_plan]), centres[ks], r)
        out["h_snap"][name] = float(min(robots_snap[0], trace.obstacle_now[k, r]) - delta)
        out["h_next_snap"][name] = float(min(robots_snap[1], trace.obstacle_next[k, r]) - delta)
        out["h_true"][name] = float(
            min(_surface_distance(p_now[None], centres[k], r)[0], trace.obstacle_now[k, r]) - delta
        )
        obstacle_real = trace.obstacle_next[k, r] if np.allclose(p_next_real, p_next_plan, atol=1e-6) else np.nan
        h_real = _surface_distance(p_next_real[None], centres[step], r)[0]
        out["h_next_true"][name] = float(
            min(h_real, obstacle_real) - delta if np.isfinite(obstacle_real) else h_real - delta
        )
        # how far q came toward r during the barrier's age, and during the last step
        u = toward(q, r, ks)
        out["other_moved_lag"][trace.names[r]] = float(np.dot(centres[k, q] - centres[ks, q], u))
        out["other_moved_step"][trace.names[r]] = float(np.dot(centres[step, q] - centres[k, q], toward(q, r, k)))
    contact = 0.5 * (centres[step, i] + centres[step, j])
    others = np.hypot(*(centres[step] - contact).T)
    others[[i, j]] = np.inf
    report = PairReport(
        pair=(robot, other),
        t=t,
        step=step,
        clearance_before=float(gap[k]),
        clearance_at=float(gap[step]),
        closing_speed=float((gap[k] - gap[step]) / dt),
        crowd=int(np.sum(others < 1.0)),
        centre_distance=float(np.hypot(*contact)),
        series={
            "t": trace.t[list(steps)],
            "gap": gap[list(steps)],
            "v": trace.commands[list(steps)][:, [i, j], 0],
            "fallback": trace.fallback[list(steps)][:, [i, j]],
            "slack": trace.max_slack[list(steps)][:, [i, j]],
            "min_pred_h": trace.min_pred_h[list(steps)][:, [i, j]],
            "h_now": trace.h_now[list(steps)][:, [i, j]],
            "phase": trace.phase[list(steps)][:, [i, j]],
        },
        causes=[],
        **out,
    )
    report.causes = verdict(report)
    return report


def verdict(r: PairReport) -> list[str]:
    """The candidate causes the numbers support (keys of CAUSES), strongest evidence first."""
    names = list(r.pair)
    causes = []
    if any(r.slack_last[n] > SLACK_ON for n in names):
        causes.append("e")
    if any("brake" in r.fallbacks[n] for n in names):
        causes.append("c")
    plan_safe = [n for n in names if r.h_next_snap[n] >= -1e-3 and r.slack_last[n] <= SLACK_ON]
    if plan_safe and any(r.h_next_true[n] < r.h_next_snap[n] - 1e-3 for n in plan_safe):
        causes.append("a")
    if any(r.other_moved_lag[n] > 0.005 for n in names):
        causes.append("b")
    if all(r.detour[n] > 0.05 for n in names) and r.crowd >= 2:
        causes.append("d")
    if any(r.visible_gap[n] > 0.05 for n in names):
        causes.append("f")
    if any(r.h_believed[n] - r.h_snap[n] > FIT_ON for n in names):
        causes.append("fit")
    return causes


def _fmt(value: float, digits: int = 3) -> str:
    return "nan" if value is None or not math.isfinite(value) else f"{value:+.{digits}f}"


def format_report(r: PairReport, details: bool = True) -> str:
    a, b = r.pair
    lines = [f"== {a} x {b} at t = {r.t:.2f} s (step {r.step})"]
    if r.causes == ["obstacle"]:
        lines.append(
            f"   obstacle/wall collision; phase {r.phase[a]}, v {r.speed[a]:.3f}, h_believed {_fmt(r.h_believed[a])}"
        )
        return "\n".join(lines)
    lines.append(
        f"   clearance {r.clearance_before:+.4f} -> {r.clearance_at:+.4f} m, closing {r.closing_speed:.3f} m/s; "
        f"contact {r.centre_distance:.2f} m from the centre, {r.crowd} other robots within 1 m"
    )
    header = f"   {'robot':8s} {'phase':10s} {'|v|':>6s} {'drive':>6s} {'fallbacks(1s)':>16s} "
    header += f"{'slack1s':>8s} {'slack.5s':>8s} "
    header += (
        f"{'minPh':>7s} {'h_bel':>7s} {'h_snap':>7s} {'h_true':>7s} {'h1_bel':>7s} {'h1_snap':>7s} {'h1_true':>7s} "
    )
    header += f"{'lag_mv':>7s} {'step_mv':>7s} {'age':>5s} {'detour':>6s} {'hidden':>6s}"
    lines.append(header)
    for n in r.pair:
        fb = ",".join(f"{k}:{v}" for k, v in r.fallbacks[n].items()) or "-"
        lines.append(
            f"   {n:8s} {r.phase[n]:10s} {r.speed[n]:6.3f} {r.drive[n]:+6.3f} {fb:>16s} {r.slack[n]:8.4f} "
            f"{r.slack_last[n]:8.4f} {_fmt(r.min_pred_h[n]):>7s} {_fmt(r.h_believed[n]):>7s} {_fmt(r.h_snap[n]):>7s} "
            f"{_fmt(r.h_true[n]):>7s} {_fmt(r.h_next_believed[n]):>7s} {_fmt(r.h_next_snap[n]):>7s} "
            f"{_fmt(r.h_next_true[n]):>7s} {_fmt(r.other_moved_lag[n]):>7s} {_fmt(r.other_moved_step[n]):>7s} "
            f"{r.age[n]:5.2f} {r.detour[n]:6.2f} {r.visible_gap[n]:6.3f}"
        )
    lines.append("   causes: " + ("; ".join(f"({c}) {CAUSES[c]}" for c in r.causes) or "none of the candidates"))
    if details and len(r.series.get("t", [])):
        s = r.series
        lines.append(
            f"   {'t':>6s} {'gap':>7s}   {a}: v fb slack minPh h_bel phase   |   {b}: v fb slack minPh h_bel phase"
        )
        for k in range(0, len(s["t"])):
            cells = []
            for col in (0, 1):
                cells.append(
                    f"{s['v'][k, col]:+.3f} {s['fallback'][k, col] or '-':>5s} {s['slack'][k, col]:.4f} "
                    f"{_fmt(s['min_pred_h'][k, col]):>7s} {_fmt(s['h_now'][k, col]):>7s} {s['phase'][k, col]}"
                )
            lines.append(f"   {s['t'][k]:6.2f} {s['gap'][k]:+.4f}   {cells[0]}   |   {cells[1]}")
    return "\n".join(lines)


def _least_clearance(trace: Trace) -> float:
    centres = trace.poses[:, :, :2]
    d = np.hypot(centres[:, :, None, 0] - centres[:, None, :, 0], centres[:, :, None, 1] - centres[:, None, :, 1])
    n = len(trace.names)
    d[:, np.arange(n), np.arange(n)] = np.inf
    return float(d.min()) - 2 * ROBOT_RADIUS if n > 1 else math.inf


def summarize(trace: Trace, reports: list[PairReport]) -> str:
    """Totals over the run and over the collisions: counts per cause, the numbers that decide."""
    pairs = [r for r in reports if r.causes != ["obstacle"]]
    n = len(trace.names)
    total_steps = trace.commands.shape[0]
    fb = trace.fallback
    lines = [
        f"scenario {trace.scenario}, method {trace.method}: {n} robots, {total_steps} steps "
        f"({total_steps * trace.dt:.1f} s simulated, {trace.wall_s:.0f} s wall), "
        f"{len({e[1] for e in trace.events})} robots collided, {len(reports)} first contacts "
        f"({len(pairs)} robot-robot), {len(getattr(trace, 'reached', {}))} reached their goal, "
        f"least robot clearance {_least_clearance(trace):+.4f} m",
        "run: fallbacks "
        + (", ".join(f"{kind} {int(np.sum(fb == kind))}" for kind in sorted(set(fb.ravel()) - {""})) or "none")
        + ", "
        f"steps with slack > {SLACK_ON:g}: {int(np.sum(trace.max_slack > SLACK_ON))}",
    ]
    if pairs:
        counts = {c: sum(c in r.causes for r in pairs) for c in CAUSES}
        lines.append(
            "causes over robot-robot contacts: " + ", ".join(f"({c}) {v}/{len(pairs)}" for c, v in counts.items())
        )
        closing = np.array([r.closing_speed for r in pairs])
        drives = np.array([sorted(r.drive.values()) for r in pairs])
        lines.append(
            f"closing speed at contact: median {np.median(closing):.3f}, max {np.max(closing):.3f} m/s; "
            f"the slower robot drove {np.median(drives[:, 0]):+.3f}, "
            f"the faster {np.median(drives[:, 1]):+.3f} m/s (medians)"
        )
        for key, label in (
            ("h_next_snap", "predicted h at p(k+1) against its scan"),
            ("h_next_true", "true h reached at p(k+1)"),
            ("other_moved_lag", "other's approach during the barrier's age, m"),
            ("other_moved_step", "other's approach during the last step, m"),
            ("slack", "max slack in the last 1 s"),
        ):
            values = np.array([v for r in pairs for v in getattr(r, key).values()], dtype=float)
            values = values[np.isfinite(values)]
            if len(values):
                lines.append(
                    f"{label}: median {np.median(values):+.4f}, min {np.min(values):+.4f}, max {np.max(values):+.4f}"
                )
    return "\n".join(lines)


def exact_h(trace: Trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact h at every robot's look-ahead point against the true world, and its change per step
    split into the robot's own motion and everyone else's: (h (K, N), own (K, N), others (K, N)),
    own[k] = h(p(k+1); world(k)) - h(p(k); world(k)), others[k] = h(p(k+1); world(k+1)) - h(p(k+1); world(k)).
    The discrete barrier condition bounds `own` (>= -gamma h without slack) and nothing bounds `others`:
    the barrier is a picture of a static world. Static obstacles are taken at the recorded distance."""
    k_steps = trace.commands.shape[0]
    centres = trace.poses[:, :, :2]
    points = _lookahead(trace.poses, trace.lookahead)
    n = len(trace.names)

    def robots_h(p: np.ndarray, c: np.ndarray) -> np.ndarray:  # p (K, N, 2), c (K, N, 2) -> (K, N)
        d = np.hypot(p[:, :, None, 0] - c[:, None, :, 0], p[:, :, None, 1] - c[:, None, :, 1]) - ROBOT_RADIUS
        d[:, np.arange(n), np.arange(n)] = np.inf
        return d.min(axis=2)

    obstacle = trace.obstacle_now - trace.delta
    h_now = np.minimum(robots_h(points[:k_steps], centres[:k_steps]) - trace.delta, obstacle)
    h_own_next = np.minimum(robots_h(points[1 : k_steps + 1], centres[:k_steps]) - trace.delta, obstacle)
    h_next = np.minimum(robots_h(points[1 : k_steps + 1], centres[1 : k_steps + 1]) - trace.delta, obstacle)
    return h_now, h_own_next - h_now, h_next - h_own_next


def disturbance_summary(trace: Trace, window: float = 1.0) -> str:
    """How the exact h fell before each robot first entered the band (h < 0) and before each
    contact: the robot's own motion against everyone else's, and what the condition's fixed point
    under that push is (h* = -e / gamma, e the others' push per step)."""
    h, own, others = exact_h(trace)
    active = np.array([[p not in ("", "collided") for p in row] for row in trace.phase])
    w = int(round(window / trace.dt))
    lines = []
    entries = []
    for i, name in enumerate(trace.names):
        below = np.flatnonzero((h[:, i] < 0) & active[:, i])
        if not len(below):
            continue
        k = int(below[0])
        span = slice(max(0, k - w), k)
        entries.append(
            (
                k * trace.dt,
                name,
                float(own[span, i].sum()),
                float(others[span, i].sum()),
                float(np.max(trace.max_slack[span, i], initial=0.0)),
                float(h[k, i]),
            )
        )
    if entries:
        own_sum = np.array([e[2] for e in entries])
        other_sum = np.array([e[3] for e in entries])
        lines.append(
            f"band entries (exact h < 0 at p, {len(entries)} robots): over the {window:g} s before, own motion "
            f"changed h by {np.median(own_sum):+.4f} m (median), the others' by {np.median(other_sum):+.4f} m; "
            f"max slack before entry {max(e[4] for e in entries):.4f}"
        )
    navigating = np.array([[p == "navigating" for p in row] for row in trace.phase])
    banded = navigating & (h < 0)
    if banded.any():
        e = -others[banded]
        slack = trace.max_slack[banded]
        lines.append(
            f"steps navigating inside the band: {int(banded.sum())}; there the others pushed h down by "
            f"{np.median(e):+.4f} m/step (median; 0.011 = one neighbour closing at 0.22 m/s), own motion "
            f"{np.median(own[banded]):+.4f}; slack > {SLACK_ON:g} on {100 * np.mean(slack > SLACK_ON):.0f} % of them; "
            f"exact h median {np.median(h[banded]):+.4f}, min {np.min(h[banded]):+.4f} m"
        )
        gamma = float(getattr(trace, "gamma", 0.1))
        lines.append(
            f"the condition's fixed point under a push e per step is h* = -e / gamma: {-np.median(e) / gamma:+.4f} m "
            f"at the median push, {-np.percentile(e, 95) / gamma:+.4f} m at its 95th percentile (gamma {gamma:g}); "
            f"a body touches at h = -{trace.delta - trace.lookahead - ROBOT_RADIUS:.3f} m in the worst geometry"
        )
    return "\n".join(lines)


def prototype_factory(
    robust_margin: float = 0.0, brake_on_slack: float | None = None, hold_depth: bool = False
) -> Callable:
    """A controller factory (for run_traced) with two prototypes of issue 13's fixes, neither of them
    a controller setting (they edit the built controller):

    - robust_margin E: the NMPC asks h(k+1) - (1 - gamma) h(k) >= E instead of >= 0, the discrete
      condition made robust to an unmodelled fall of h by E per step (a neighbour closing at v_n
      adds v_n Ts); it edits the built solver's constraint bounds.
    - brake_on_slack S: a solve that needed more than S of slack (the condition was infeasible) is
      not applied: the robot brakes (fallback "slack_brake"), so a robot inside the band never
      drives on through it, and the others see a static obstacle, which their condition handles.
    - hold_depth: inside the band (h(p0) < 0 at the robot) the barrier is shifted by -h(p0) for this
      solve, so the condition reads "never deeper than now" (h(k) >= h(p0) along the plan) instead of
      "climb out by gamma |h| per step", which no robot can do faster than v_max (infeasible, so the
      slack takes over and the condition protects nothing). Standing still satisfies it in a static
      world: always feasible. Outside the band (h(p0) >= 0) it is the paper's condition unchanged.
    With the defaults it is the controller as built."""
    from robot_agent.methods import build_controller

    def factory(method: str, overrides: dict, goal):
        controller = build_controller(method, overrides, goal)
        nmpc = getattr(controller, "nmpc", None)
        if nmpc is None or not getattr(nmpc, "ns", 0):
            return controller
        if hold_depth:
            controller.nmpc = _HoldDepthNmpc(nmpc.settings, controller.barrier_model)
        solver = getattr(controller.nmpc, "inner", controller.nmpc)
        if robust_margin:
            for lbg, ubg in constraint_bounds(solver):
                lbg[np.isinf(ubg) & (lbg == 0.0)] = float(robust_margin)  # the conditions' rows: [0, inf)
        if brake_on_slack is not None:
            _brake_on_slack(controller.nmpc, float(brake_on_slack))
        return controller

    return factory


def constraint_bounds(nmpc) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (lbg, ubg) arrays of every problem a built Nmpc solves (edited in place by the prototype):
    one problem (_lbg, _ubg), or one per tracked-obstacle slot count (_problems)."""
    if hasattr(nmpc, "_lbg"):
        return [(nmpc._lbg, nmpc._ubg)]
    problems = getattr(nmpc, "_problems", {})
    if not problems:
        raise RuntimeError("robust_margin: this Nmpc's constraint bounds are not where the prototype looks")
    return [(problem.lbg, problem.ubg) for problem in problems.values()]


class _ShiftedBarrier:
    """A BarrierModel h(p) - c with the shift c as one more parameter (the last)."""

    def __init__(self, model):
        self.model = model

    @property
    def n_params(self) -> int:
        return int(self.model.n_params) + 1

    def casadi_batch(self, points, params):
        return self.model.casadi_batch(points, params[:-1]) - params[-1]

    def evaluate(self, params, points):
        params = np.asarray(params, dtype=float).ravel()
        return self.model.evaluate(params[:-1], points) - params[-1]


class _HoldDepthNmpc:
    """The controller's Nmpc, solved with the barrier shifted by min(h(p0), 0) (see prototype_factory)."""

    def __init__(self, settings, model):
        from robot_agent.nmpc import Nmpc

        self.model = model
        self.inner = Nmpc(settings, _ShiftedBarrier(model))

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, state, reference, barrier_params, *args, **kwargs):
        if barrier_params is None:
            return self.inner.solve(state, reference, None, *args, **kwargs)
        params = np.asarray(barrier_params, dtype=float).ravel()
        h0 = float(self.model.evaluate(params, np.asarray(state, dtype=float)[None, :2])[0])
        return self.inner.solve(state, reference, np.append(params, min(h0, 0.0)), *args, **kwargs)


def robust_condition_factory(margin: float) -> Callable:
    """prototype_factory with the robust margin alone."""
    return prototype_factory(robust_margin=margin)


def _brake_on_slack(nmpc, threshold: float) -> None:
    import dataclasses

    from robot_agent.nmpc import rollout

    solve = nmpc.solve

    def braking_solve(state, reference, barrier_params, *args, **kwargs):
        result = solve(state, reference, barrier_params, *args, **kwargs)
        if result.fallback or result.max_slack <= threshold:
            return result
        inputs = np.zeros_like(result.inputs)
        states = rollout(np.asarray(state, float), inputs, nmpc.settings.dt, nmpc.settings.lookahead)
        return dataclasses.replace(result, command=(0.0, 0.0), states=states, inputs=inputs, fallback="slack_brake")

    nmpc.solve = braking_solve


# ---- command line ----------------------------------------------------------------------------------------------


def load_target(path: Path, episode: str | None) -> Scenario:
    """A scenario file, or a suite file's episode "family/index"."""
    if episode is None:
        return load_scenario(path)
    from evaluation.suite import load_suite

    suite = load_suite(path)
    family, _, index = episode.partition("/")
    for spec in suite.families:
        if spec.name == family:
            ep = suite.episode(spec, int(index or 0))
            return parse_scenario(ep.scenario, source=ep.id)
    raise SystemExit(f"{path}: no family {family!r}; families: {', '.join(f.name for f in suite.families)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m evaluation.diagnose_collisions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("target", type=Path, nargs="?", help="scenario TOML, or a suite TOML with --episode")
    parser.add_argument("--episode", help="with a suite file: FAMILY/INDEX, e.g. swap16/000")
    parser.add_argument("--method", default="nmpc_lbf", help="method spec NAME[:key=value...] (default nmpc_lbf)")
    parser.add_argument("--window", type=float, default=1.0, help="s before each contact to report (default 1)")
    parser.add_argument("--until", type=float, help="stop at this simulation time, s")
    parser.add_argument("--stop-after", type=int, help="stop after this many colliding pairs")
    parser.add_argument("--save", type=Path, help="write the record (pickle) for --load")
    parser.add_argument("--load", type=Path, help="analyse a saved record instead of running")
    parser.add_argument("--brief", action="store_true", help="no step-by-step table per contact")
    parser.add_argument(
        "--robust-margin",
        type=float,
        default=0.0,
        metavar="E",
        help="prototype: the barrier condition's lower bound E instead of 0 (m of h per step; 0.011 = a "
        "neighbour closing at 0.22 m/s)",
    )
    parser.add_argument(
        "--brake-on-slack",
        type=float,
        metavar="S",
        help="prototype: brake instead of applying a solve that needed more than S of slack",
    )
    parser.add_argument(
        "--hold-depth",
        action="store_true",
        help="prototype: inside the band the condition reads 'never deeper than now' (always feasible)",
    )
    args = parser.parse_args(argv)
    if args.load:
        trace = Trace.load(args.load)
    else:
        if args.target is None:
            parser.error("a scenario or suite file is required (or --load)")
        import torch

        torch.set_num_threads(1)
        scenario = load_target(args.target, args.episode)
        prototype = bool(args.robust_margin) or args.brake_on_slack is not None or args.hold_depth
        factory = prototype_factory(args.robust_margin, args.brake_on_slack, args.hold_depth) if prototype else None
        trace = run_traced(
            scenario, args.method, args.until, controller_factory=factory, stop_after=args.stop_after, progress=True
        )
        if args.robust_margin:
            trace.method += f" +robust_margin={args.robust_margin:g}"
        if args.brake_on_slack is not None:
            trace.method += f" +brake_on_slack={args.brake_on_slack:g}"
        if args.hold_depth:
            trace.method += " +hold_depth"
        if args.save:
            trace.save(args.save)
    reports = analyse(trace, args.window)
    for report in reports:
        print(format_report(report, details=not args.brief))
    print(summarize(trace, reports))
    print(disturbance_summary(trace, args.window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
