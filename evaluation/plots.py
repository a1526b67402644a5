"""Plots of a sweep from its rows: success per family and method, distributions of makespan and of
least clearance, and thumbnails of failed episodes' trajectories over their scene.

Thumbnails need the failed rows' trajectories (kept in results.jsonl) and the episode's scenario
(failures/<family>/<index>/scenario.toml); the rest needs the rows alone.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evaluation.outcomes import SUCCESS  # noqa: E402
from evaluation.results import TOTAL  # noqa: E402

DPI = 110
OUTCOME_COLORS = {"collision": "tab:red", "timeout": "tab:orange", "error": "tab:gray"}


def plot_success(summary: dict, path: Path) -> Path:
    """Grouped bars: success rate per family (and total) for each method, with Wilson intervals."""
    families = summary["families"] + [TOTAL]
    methods = summary["methods"]
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(min(18.0, 2.0 + 0.9 * len(families)), 4.5))
    x = np.arange(len(families))
    for i, method in enumerate(methods):
        cells = [summary["results"][method].get(f) for f in families]
        rates = [c["success_rate"] if c else np.nan for c in cells]
        # clipped: with 0 or all successes the interval's end equals the rate up to rounding
        lo = [max(0.0, c["success_rate"] - c["success_ci95"][0]) if c else 0 for c in cells]
        hi = [max(0.0, c["success_ci95"][1] - c["success_rate"]) if c else 0 for c in cells]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, rates, width, yerr=[lo, hi], capsize=2, label=method)
    ax.set_xticks(x, families, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(f"suite {summary['suite']}: success per family (95 % Wilson intervals)")
    ax.legend(fontsize=8, ncol=min(5, len(methods)))
    return _save(fig, path)


def plot_distribution(
    rows: list[dict],
    methods: list[str],
    field: str,
    label: str,
    path: Path,
    successful_only: bool = False,
    zero_line: bool = False,
) -> Path:
    """Box plot with the points over it: one box per method of `field` over its rows."""
    fig, ax = plt.subplots(figsize=(1.4 * max(3, len(methods)) + 1, 3.8))
    data = []
    for method in methods:
        values = [
            r.get(field) for r in rows if r["method"] == method and (not successful_only or r["outcome"] == SUCCESS)
        ]
        data.append([v for v in values if v is not None])
    positions = np.arange(1, len(methods) + 1)
    ax.boxplot([d if d else [np.nan] for d in data], positions=positions, widths=0.5, showfliers=False)
    rng = np.random.default_rng(0)
    for pos, values in zip(positions, data):
        ax.scatter(pos + rng.uniform(-0.15, 0.15, len(values)), values, s=8, alpha=0.6)
    if zero_line:
        ax.axhline(0.0, color="tab:red", lw=0.8, ls="--")
    ax.set_xticks(positions, methods, rotation=20)
    ax.set_ylabel(label)
    return _save(fig, path)


def draw_scenario(ax, scenario) -> None:
    """Obstacles (at t = 0), moving obstacles' paths and walls of a world_server Scenario."""
    from world_server.geometry import Scene

    shapes = Scene(scenario).shapes(0.0)
    for cx, cy, r in shapes.circles:
        ax.add_patch(plt.Circle((cx, cy), r, color="0.55"))
    for x1, y1, x2, y2 in shapes.edges:
        ax.plot([x1, x2], [y1, y2], color="0.3", lw=1.2)
    for obstacle in scenario.obstacles:
        if obstacle.waypoints:
            path = np.array([obstacle.center, *obstacle.waypoints])
            ax.plot(path[:, 0], path[:, 1], color="0.55", ls=":", lw=0.8)


def plot_thumbnails(failed: list[tuple[dict, object]], path: Path, columns: int = 4) -> Path | None:
    """A grid of failed episodes: each robot's trajectory from start (dot) to end (x) over its scene."""
    if not failed:
        return None
    rows_n = (len(failed) + columns - 1) // columns
    fig, axes = plt.subplots(rows_n, columns, figsize=(3.0 * columns, 3.0 * rows_n), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (row, scenario) in zip(axes.ravel(), failed):
        ax.axis("on")
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        if scenario is not None:
            draw_scenario(ax, scenario)
            xmin, ymin, xmax, ymax = scenario.world.bounds
            ax.set_xlim(xmin, xmax)
            ax.set_ylim(ymin, ymax)
            for spec in scenario.robots:
                ax.plot(spec.goal[0], spec.goal[1], marker="*", color="tab:green", ms=5)
        for points in (row.get("trajectories") or {}).values():
            p = np.asarray(points)
            if len(p):
                (line,) = ax.plot(p[:, 0], p[:, 1], lw=0.9)
                ax.plot(p[0, 0], p[0, 1], "o", color=line.get_color(), ms=2.5)
                ax.plot(p[-1, 0], p[-1, 1], "x", color=line.get_color(), ms=4)
        color = OUTCOME_COLORS.get(row["outcome"], "black")
        ax.set_title(
            f"{row['episode']} {row['method']}\n{row['outcome']} ({row.get('reached', 0)}/"
            f"{row.get('robots', '?')} reached)",
            fontsize=7,
            color=color,
        )
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_plots(
    rows: list[dict], summary: dict, out: Path, failed: list[tuple[dict, object]], thumbnails_max: int = 24
) -> list[Path]:
    """Every plot of a sweep into out/plots/."""
    plots = out / "plots"
    methods = summary["methods"]
    written = [
        plot_success(summary, plots / "success_rate.png"),
        plot_distribution(
            rows,
            methods,
            "makespan_s",
            "makespan of successful episodes, s",
            plots / "makespan.png",
            successful_only=True,
        ),
        plot_distribution(
            rows,
            methods,
            "min_clearance_obstacle_m",
            "least clearance to obstacles, m",
            plots / "clearance_obstacle.png",
            zero_line=True,
        ),
        plot_distribution(
            rows,
            methods,
            "min_clearance_robot_m",
            "least clearance between robots, m",
            plots / "clearance_robot.png",
            zero_line=True,
        ),
    ]
    thumbs = plot_thumbnails(failed[:thumbnails_max], plots / "failures.png")
    return written + ([thumbs] if thumbs else [])
