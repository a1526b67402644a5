"""The run's figures as PNG (matplotlib, Agg, no pyplot state): the paper's figures and timing histograms.

- trajectories.png: every robot's true path over the map, obstacles, walls, goals, collisions, and the
  local planner's subgoals (dots) and last path (dashed) where the agent published them;
- goal_distance.png: distance of each robot to its goal over simulation time, with e_ref;
- controls.png: commanded v and w over time per robot (the paper's figs. 4 and 6), with limits;
  both shade the recording's gaps (nmpc_log.metrics.recording_gaps: nothing recorded, e.g. a router down);
- timings.png: histograms of NMPC solve and barrier update (train) times with p50/p95;
- barrier_<robot>.png: the learned barrier h_hat around a robot at a few instants, h = 0 contour.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import TwoSlopeNorm  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle as CirclePatch  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from nmpc_log.metrics import goal_distance, recording_gaps  # noqa: E402
from nmpc_log.rundata import RunData  # noqa: E402
from nmpc_log.scene import ROBOT_RADIUS, WALL_NS, Circle, Polygon, Scene, Segments  # noqa: E402
from robot_agent.barrier_export import BarrierSnapshot, evaluate_snapshot  # noqa: E402

log = logging.getLogger("report")

V_MAX, W_MAX = 0.22, 2.84  # TurtleBot3 Burger limits, for reference lines
MAX_LEGEND = 12


@dataclass(frozen=True)
class PlotSettings:
    dpi: int = 120
    barrier_robots: int = 2  # heat maps for the first N robots with barrier messages
    barrier_instants: int = 4  # panels per robot, evenly spaced over its barrier messages
    barrier_half_width: float = 1.5  # m around the robot (the agent's sampling range d_max)
    barrier_grid: int = 161  # points per side


def barrier_values(barrier, points: np.ndarray) -> np.ndarray:
    """h_hat of a recorded barrier (rundata.Barrier or a BarrierWeights message) at points (N, 2).

    Evaluated by the agent's own export code, so the heat map is the network the agent used.
    """
    snapshot = BarrierSnapshot(
        tuple(int(n) for n in barrier.layer_sizes),
        barrier.weights,
        barrier.input_offset,
        float(barrier.input_scale),
        float(getattr(barrier, "t", 0.0)),
    )
    return evaluate_snapshot(snapshot, points)


def robot_colors(robots: list[str]) -> dict[str, tuple]:
    cmap = matplotlib.colormaps["tab10" if len(robots) <= 10 else "tab20"]
    return {r: cmap(i % cmap.N) for i, r in enumerate(robots)}


def _legend(ax, **kwargs) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles and len(handles) <= MAX_LEGEND + 6:
        ax.legend(**kwargs)


def draw_scene(ax, scene: Scene, filled: bool = True) -> None:
    """Obstacles (grey), walls (black); labels once for the legend."""
    labelled = set()

    def label(kind):
        if kind in labelled:
            return None
        labelled.add(kind)
        return kind

    for obstacle in scene.obstacles.values():
        shape = obstacle.shape
        style = dict(facecolor="0.6" if filled else "none", edgecolor="0.25", linewidth=1.0, zorder=2)
        if isinstance(shape, Circle):
            ax.add_patch(CirclePatch(shape.center, shape.radius, label=label("obstacle"), **style))
        elif isinstance(shape, Polygon):
            ax.add_patch(PolygonPatch(shape.vertices, closed=True, label=label("obstacle"), **style))
        elif isinstance(shape, Segments):
            wall = obstacle.ns == WALL_NS
            ax.add_collection(
                LineCollection(
                    shape.segments,
                    colors="black" if wall else "0.25",
                    linewidths=2.0 if wall else 1.5,
                    label=label("wall" if wall else "segment obstacle"),
                    zorder=2,
                )
            )


def _finish(fig: Figure, path: Path, dpi: int) -> Path:
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def _scene_limits(run: RunData, margin: float = 0.3):
    xs, ys = [], []
    for obstacle in run.scene.obstacles.values():
        shape = obstacle.shape
        if isinstance(shape, Circle):
            xs += [shape.center[0] - shape.radius, shape.center[0] + shape.radius]
            ys += [shape.center[1] - shape.radius, shape.center[1] + shape.radius]
        elif isinstance(shape, Polygon):
            xs += list(shape.vertices[:, 0])
            ys += list(shape.vertices[:, 1])
        else:
            xs += list(shape.segments[..., 0].ravel())
            ys += list(shape.segments[..., 1].ravel())
    for traj in run.ground_truth.values():
        xs += [traj.x.min(), traj.x.max()]
        ys += [traj.y.min(), traj.y.max()]
    for g in run.scene.goals.values():
        xs.append(g[0])
        ys.append(g[1])
    if not xs:
        return None
    return (min(xs) - margin, max(xs) + margin), (min(ys) - margin, max(ys) + margin)


def plot_trajectories(run: RunData, summary: dict, path: Path, settings: PlotSettings) -> Path:
    robots = run.robots
    colors = robot_colors(robots)
    fig = Figure(figsize=(7.5, 7))
    ax = fig.add_subplot()
    draw_scene(ax, run.scene)
    for robot in robots:
        color = colors[robot]
        traj = run.ground_truth.get(robot)
        if traj is not None and traj.t.size:
            ax.plot(traj.x, traj.y, color=color, linewidth=1.6, label=robot, zorder=3)
            ax.plot(traj.x[0], traj.y[0], "o", color=color, markerfacecolor="white", markersize=6, zorder=4)
            ax.add_patch(
                CirclePatch(
                    (traj.x[-1], traj.y[-1]), ROBOT_RADIUS, facecolor=color, alpha=0.5, edgecolor=color, zorder=4
                )
            )
        goal = run.goal(robot)
        if goal is not None:
            ax.plot(*goal, marker="*", color=color, markersize=14, markeredgecolor="black", zorder=5, linestyle="none")
        _draw_local_planner(ax, run, robot, goal, color)
        _draw_tracks(ax, run, robot, color)
        _draw_monitor(ax, run, robot)
    collisions = [e for e in run.events if e.kind == "collision"]
    if collisions:
        ax.plot(
            [e.x for e in collisions],
            [e.y for e in collisions],
            "x",
            color="red",
            markersize=12,
            markeredgewidth=2.5,
            label="collision",
            zorder=6,
            linestyle="none",
        )
    extra = [
        Line2D([], [], marker="o", color="0.3", markerfacecolor="white", linestyle="none", label="start"),
        Line2D([], [], marker="*", color="0.3", markeredgecolor="black", markersize=12, linestyle="none", label="goal"),
    ]
    handles, labels = ax.get_legend_handles_labels()
    if len(robots) <= MAX_LEGEND:
        ax.legend(
            handles + extra,
            labels + ["start", "goal"],
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            fontsize=9,
            borderaxespad=0,
        )
    limits = _scene_limits(run)
    if limits:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    result = "success" if summary.get("success") else "FAILED"
    ax.set_title(f"Trajectories: {summary.get('scenario', '')} ({result}, {summary.get('collisions', 0)} collisions)")
    fig.tight_layout()
    return _finish(fig, path, settings.dpi)


def _draw_local_planner(ax, run: RunData, robot: str, goal, color) -> None:
    """The local planner's subgoals where they were not the goal (small dots, the odometry frame
    is the map's) and its last path (dashed), for robots whose agent published them."""
    subgoals = run.subgoals.get(robot)
    if subgoals is not None and len(subgoals):
        away = subgoals[:, 1:]
        if goal is not None:
            away = away[np.hypot(*(away - np.asarray(goal)).T) > 1e-3]
        if len(away):
            ax.plot(away[:, 0], away[:, 1], ".", color=color, markersize=2.5, alpha=0.6, zorder=2)
    paths = run.local_paths.get(robot)
    if paths:
        path = paths[-1][1]
        if len(path) > 1:
            ax.plot(path[:, 0], path[:, 1], "--", color=color, linewidth=0.8, alpha=0.7, zorder=2)


def _draw_tracks(ax, run: RunData, robot: str, color, every_s: float = 0.5) -> None:
    """The moving obstacles the robot tracked (nmpc/tracks): each track's estimated centre every
    every_s seconds as a small cross, so a tracked disc leaves a dotted trace along its path."""
    tracks = run.tracks.get(robot)
    if tracks is None or not len(tracks):
        return
    buckets = np.floor(tracks[:, 0] / every_s).astype(np.int64)
    _, first = np.unique(np.column_stack([tracks[:, 1].astype(np.int64), buckets]), axis=0, return_index=True)
    shown = tracks[first]
    ax.plot(shown[:, 2], shown[:, 3], "x", color=color, markersize=3, alpha=0.5, zorder=2)


def _draw_monitor(ax, run: RunData, robot: str) -> None:
    """Where the robot's safety monitor slowed (orange triangles) or stopped (black squares) its
    command: the robot's position at each such step."""
    actions = run.monitor_actions.get(robot)
    traj = run.ground_truth.get(robot)
    if actions is None or not len(actions) or traj is None or not traj.t.size:
        return
    x, y = np.interp(actions[:, 0], traj.t, traj.x), np.interp(actions[:, 0], traj.t, traj.y)
    for code, marker, color, label in ((1, "v", "orange", "monitor slowed"), (2, "s", "black", "monitor stopped")):
        chosen = actions[:, 1] == code
        if np.any(chosen):
            labels = {line.get_label() for line in ax.get_lines()}
            ax.plot(
                x[chosen], y[chosen], marker, color=color, markersize=4, linestyle="none", zorder=5,
                label=None if label in labels else label,
            )  # fmt: skip


def mark_gaps(ax, run: RunData) -> None:
    """Shade every gap in the recording (simulation time with nothing recorded, e.g. a router down)."""
    for i, (start, end, _) in enumerate(recording_gaps(run)):
        label = None if i else "recording gap"
        ax.axvspan(start, end, facecolor="0.88", edgecolor="0.55", hatch="//", zorder=0, label=label)


def plot_goal_distance(run: RunData, e_ref: float, path: Path, settings: PlotSettings) -> Path:
    colors = robot_colors(run.robots)
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    for robot in run.robots:
        series = goal_distance(run, robot)
        if series is not None:
            ax.plot(series[0], series[1], color=colors[robot], label=robot, linewidth=1.5)
    ax.axhline(e_ref, color="black", linestyle="--", linewidth=1, label=f"e_ref = {e_ref:g} m")
    mark_gaps(ax, run)
    ax.set_xlabel("simulation time [s]")
    ax.set_ylabel("distance to goal [m]")
    ax.set_ylim(bottom=0)
    ax.set_title("Distance of each robot to its goal")
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize=9, loc="upper right")
    fig.tight_layout()
    return _finish(fig, path, settings.dpi)


def plot_controls(run: RunData, path: Path, settings: PlotSettings) -> Path:
    colors = robot_colors(run.robots)
    fig = Figure(figsize=(8, 6))
    ax_v, ax_w = fig.subplots(2, 1, sharex=True)
    for robot in run.robots:
        cmd = run.commands.get(robot)
        if cmd is None or not len(cmd):
            continue
        ax_v.step(cmd[:, 0], cmd[:, 1], where="post", color=colors[robot], label=robot, linewidth=1.3)
        ax_w.step(cmd[:, 0], cmd[:, 2], where="post", color=colors[robot], label=robot, linewidth=1.3)
    for ax, limit, name in ((ax_v, V_MAX, "v [m/s]"), (ax_w, W_MAX, "\u03c9 [rad/s]")):
        mark_gaps(ax, run)
        ax.axhline(limit, color="0.4", linestyle=":", linewidth=1)
        ax.axhline(-limit, color="0.4", linestyle=":", linewidth=1)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    ax_v.set_ylim(-V_MAX * 1.15, V_MAX * 1.15)
    ax_w.set_ylim(-W_MAX * 1.1, W_MAX * 1.1)
    ax_v.set_title("Control inputs (cmd_vel): linear v and angular \u03c9; dotted: TurtleBot3 limits")
    ax_w.set_xlabel("simulation time [s] (stamp of the observation answered)")
    _legend(ax_v, fontsize=9, loc="lower right", ncol=min(4, max(1, len(run.robots))))
    fig.tight_layout()
    return _finish(fig, path, settings.dpi)


def plot_timings(run: RunData, path: Path, settings: PlotSettings) -> Path:
    fig = Figure(figsize=(9, 4))
    axes = fig.subplots(1, 2)
    for ax, field, title in (
        (axes[0], "solve_ms", "NMPC solve time"),
        (axes[1], "train_ms", "barrier update (train) time"),
    ):
        values = np.concatenate([d[field][d[field] > 0] for d in run.diagnostics.values()] or [np.zeros(0)])
        if values.size:
            ax.hist(
                values,
                bins=min(60, max(10, values.size // 20)),
                color="tab:blue",
                alpha=0.8,
                label=f"{values.size} steps",
            )
            p50, p95 = np.percentile(values, [50, 95])
            ax.axvline(p50, color="black", linestyle="-", linewidth=1.2, label=f"p50 {p50:.2f} ms")
            ax.axvline(p95, color="tab:red", linestyle="--", linewidth=1.2, label=f"p95 {p95:.2f} ms")
            ax.legend(fontsize=9)
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel(f"{title} [ms]")
        ax.set_ylabel("steps")
        ax.set_title(f"{title}, all robots")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path, settings.dpi)


def chosen_instants(n: int, count: int) -> list[int]:
    """Indices of `count` barrier messages evenly spread over n (first and last included)."""
    if n <= count:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, count)})


def plot_barrier(run: RunData, robot: str, path: Path, settings: PlotSettings) -> Path | None:
    barriers = run.barriers.get(robot, [])
    traj = run.ground_truth.get(robot)
    if not barriers:
        return None
    picks = chosen_instants(len(barriers), settings.barrier_instants)
    fig = Figure(figsize=(4.2 * len(picks) + 1.2, 4.6))
    axes = np.atleast_1d(fig.subplots(1, len(picks)))
    half, n = settings.barrier_half_width, settings.barrier_grid
    panels = []
    for index in picks:
        barrier = barriers[index]
        if traj is not None and traj.t.size:
            k = int(np.argmin(np.abs(traj.t - barrier.t)))
            cx, cy, yaw = traj.x[k], traj.y[k], traj.yaw[k]
        else:
            k, (cx, cy), yaw = None, barrier.input_offset[:2], 0.0
        gx, gy = np.meshgrid(np.linspace(cx - half, cx + half, n), np.linspace(cy - half, cy + half, n))
        try:
            h = barrier_values(barrier, np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(gx.shape)
        except ValueError as exc:
            log.warning("barrier of %s at %.2f s not drawn: %s", robot, barrier.t, exc)
            h = None
        panels.append((barrier, k, cx, cy, yaw, gx, gy, h))
    finite = [np.nanmax(np.abs(p[-1])) for p in panels if p[-1] is not None]
    limit = max(1e-6, float(max(finite))) if finite else 1.0
    norm = TwoSlopeNorm(vmin=-limit, vcenter=0.0, vmax=limit)  # one colour scale for every panel
    mesh = None
    for ax, (barrier, k, cx, cy, yaw, gx, gy, h) in zip(axes, panels):
        ax.set_title(f"t = {barrier.t:.2f} s" + ("" if h is not None else ": bad weights"))
        if h is None:
            continue
        mesh = ax.pcolormesh(gx, gy, h, cmap="RdBu", norm=norm, shading="auto")
        if h.min() < 0 < h.max():
            ax.contour(gx, gy, h, levels=[0.0], colors="black", linewidths=1.5)
        draw_scene(ax, run.scene_at(barrier.t), filled=False)
        for other, other_traj in run.ground_truth.items():  # the other robots are obstacles to this one
            if other != robot and other_traj.t.size:
                j = int(np.argmin(np.abs(other_traj.t - barrier.t)))
                ax.add_patch(
                    CirclePatch(
                        (other_traj.x[j], other_traj.y[j]),
                        ROBOT_RADIUS,
                        facecolor="none",
                        edgecolor="0.2",
                        linestyle="--",
                        linewidth=1.2,
                        zorder=5,
                    )
                )
        if k is not None:
            ax.plot(traj.x[: k + 1], traj.y[: k + 1], color="0.15", linewidth=1, linestyle="--")
        ax.add_patch(CirclePatch((cx, cy), ROBOT_RADIUS, facecolor="gold", edgecolor="black", zorder=5))
        ax.annotate(
            "",
            xy=(cx + 0.25 * np.cos(yaw), cy + 0.25 * np.sin(yaw)),
            xytext=(cx, cy),
            arrowprops=dict(arrowstyle="->", color="black", linewidth=1.5),
            zorder=6,
        )
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    handles = [
        Line2D([], [], color="black", linewidth=1.5, label="h\u0302 = 0"),
        Line2D([], [], color="0.25", linewidth=1.0, label="true obstacles"),
        Line2D([], [], marker="o", color="black", markerfacecolor="gold", linestyle="none", label=robot),
        Line2D([], [], marker="o", color="0.2", markerfacecolor="none", linestyle="none", label="other robots"),
        Line2D([], [], color="0.15", linestyle="--", label="path so far"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=9, frameon=False)
    fig.suptitle(f"Learned barrier h\u0302(x, y) around {robot} (blue safe h > 0, red unsafe h < 0)")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    if mesh is not None:
        bar = fig.colorbar(mesh, ax=list(axes), shrink=0.85, pad=0.015)
        bar.set_label("h\u0302")
    return _finish(fig, path, settings.dpi)


def write_plots(
    run: RunData, summary: dict, e_ref: float, out_dir: Path, settings: PlotSettings = PlotSettings()
) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_trajectories(run, summary, out_dir / "trajectories.png", settings),
        plot_goal_distance(run, e_ref, out_dir / "goal_distance.png", settings),
        plot_controls(run, out_dir / "controls.png", settings),
        plot_timings(run, out_dir / "timings.png", settings),
    ]
    for robot in [r for r in run.robots if run.barriers.get(r)][: settings.barrier_robots]:
        path = plot_barrier(run, robot, out_dir / f"barrier_{robot}.png", settings)
        if path is not None:
            paths.append(path)
    return paths
