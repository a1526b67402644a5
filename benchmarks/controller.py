"""`nmpc-lbf bench controller`: latency and memory of one agent's controller, one thread.

A fixed, seeded sequence of scans and poses is generated here (no world server: like the agent,
this benchmark never imports it): a robot driving along a gently weaving path through a field of
seeded circular obstacles between four walls, its 360-ray LiDAR ray-cast analytically. The same
sequence is fed to every configuration, so their ratios compare like with like. Per step the
benchmark calls `Controller.step` (observation in -> command out: the control latency) and then
`Controller.learn` (sampling + barrier update), as the agent node does.

Latency figures and cpu_ms_per_step (process CPU time of step + learn, every thread) are over
the steps where the robot navigates (after start-up learning). `--compare KEY=VALUE ...` runs
the same sequence again with those overrides and prints each configuration's ratio to the first.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from robot_agent.observation import Pose, Scan
from robot_agent.settings import GROUPS, ControllerSettings
from robot_agent.settings_cli import (
    SettingsHelpFormatter,
    add_settings_arguments,
    settings_from_args,
    settings_from_overrides,
)

BOUNDS = (-2.5, -1.5, 2.5, 1.5)
RAYS = 360
DT = 0.05
SPEED = 0.2
RANGE_MIN, RANGE_MAX = 0.12, 3.5
PAPER_OVERRIDES = {"batching": "full", "epochs": 20, "train_before_solve": True}


@dataclasses.dataclass(frozen=True)
class Sequence:
    scans: list[Scan]
    poses: list[Pose]
    goal: tuple[float, float]


def _path_pose(k: int, steps: int) -> tuple[float, float, float]:
    x0 = -2.0
    s = SPEED * DT * k
    x = x0 + s
    y = 0.25 * math.sin(1.5 * s)
    theta = math.atan2(0.25 * 1.5 * math.cos(1.5 * s), 1.0)
    return x, y, theta


def _ray_cast(x: float, y: float, theta: float, circles: np.ndarray) -> np.ndarray:
    angles = theta + 2 * math.pi * np.arange(RAYS) / RAYS
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    ranges = np.full(RAYS, np.inf)
    # walls of the box
    xmin, ymin, xmax, ymax = BOUNDS
    with np.errstate(divide="ignore", invalid="ignore"):
        for bound, axis, origin in ((xmin, 0, x), (xmax, 0, x), (ymin, 1, y), (ymax, 1, y)):
            t = (bound - origin) / d[:, axis]
            ranges = np.where((t > 0) & (t < ranges), t, ranges)
    # circles: |o + t d - c|^2 = r^2
    for cx, cy, r in circles:
        oc = np.array([x - cx, y - cy])
        b = d @ oc
        c = oc @ oc - r * r
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        hit = (disc >= 0) & (t > 0)
        ranges = np.where(hit & (t < ranges), t, ranges)
    ranges = np.where(ranges > RANGE_MAX, np.inf, ranges)
    ranges = np.where(ranges < RANGE_MIN, -np.inf, ranges)
    return ranges.astype(np.float32)


def generate_sequence(steps: int, seed: int = 0, scan_period: float = DT) -> Sequence:
    """Scans and poses of a robot weaving through seeded circles; obstacles 0.3-0.7 m off its path.
    A pose every DT; a new scan every `scan_period` (a multiple of DT: 0.2 is a 5 Hz LiDAR), the
    newest one repeated in between, as the agent sees them under the tb3_burger profile."""
    every = max(1, round(scan_period / DT))
    rng = np.random.default_rng(seed)
    path = np.array([_path_pose(k, steps) for k in range(steps)])
    circles = []
    while len(circles) < 10:
        cx, cy = rng.uniform(BOUNDS[0] + 0.3, BOUNDS[2] - 0.3), rng.uniform(BOUNDS[1] + 0.3, BOUNDS[3] - 0.3)
        r = rng.uniform(0.1, 0.25)
        clearance = np.min(np.hypot(path[:, 0] - cx, path[:, 1] - cy)) - r
        if 0.3 <= clearance <= 0.7:
            circles.append((cx, cy, r))
    circles = np.array(circles)
    scans, poses = [], []
    for k, (x, y, theta) in enumerate(path):
        stamp = round(k * DT, 6)
        if k % every == 0:
            ranges = _ray_cast(x, y, theta, circles)
            scan_time = 0.0 if every == 1 else every * DT
            scans.append(Scan(ranges, 0.0, 2 * math.pi / RAYS, RANGE_MIN, RANGE_MAX, stamp, scan_time))
        else:
            scans.append(scans[-1])
        poses.append(Pose(float(x), float(y), float(theta), stamp))
    x_end, y_end, _ = _path_pose(steps + 40, steps)
    return Sequence(scans, poses, (x_end, y_end))


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p95": 0.0, "max": 0.0, "mean": 0.0}
    a = np.asarray(values)
    return {
        "p50": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def run_config(settings: ControllerSettings, sequence: Sequence, learner_process: bool = False) -> dict:
    """Feed the sequence through a fresh Controller; timings in ms over the navigating steps.
    With `learner_process` the barrier learns in a process of its own (as the agent's does), and
    its CPU time counts in cpu_ms_per_step."""
    import psutil

    from nmpc_lbf.process_tuning import freeze_heap
    from robot_agent.controller import Controller

    controller = Controller(settings, sequence.goal, learner_process)
    freeze_heap()
    control, update, sample, solve, iterations, planner, tracker, monitor = [], [], [], [], [], [], [], []
    train = []  # the update's training share (training, checking and judging), wall ms
    cycle = []  # step + learn, wall ms: what a control tick waits for
    control_cpu, update_cpu, step_cpu, false_safe, skipped, untrusted = [], [], [], [], 0, 0
    fallbacks = failures = navigating = tracked = learned = 0
    try:
        for scan, pose in zip(sequence.scans, sequence.poses):
            updates = controller.updates
            p0, c0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
            result = controller.step(scan, pose, t=pose.stamp)
            c1, t1 = time.thread_time(), time.perf_counter()
            plan_ms = controller.plan_ms
            controller.learn()
            c2, t2, p2 = time.thread_time(), time.perf_counter(), time.process_time()
            # with planner_after_command the planner runs in learn(): its time is not the update's
            learn_plan_ms, learn_plan_cpu_ms = controller.plan_ms, controller.plan_cpu_ms
            learner_cpu_ms = controller.barrier_source.take_process_cpu_ms()  # this step's update, in a process
            d = result.diagnostics
            if not all(map(math.isfinite, result.command)):
                raise RuntimeError(f"non-finite command {result.command}")
            if settings.train_before_solve:
                update_ms, sample_ms, train_ms = d.sample_ms + d.train_ms, d.sample_ms, d.train_ms
            else:
                update_ms = 1000 * (t2 - t1) - learn_plan_ms
                _, sample_ms, train_ms = controller.barrier_source.last_update
            if d.phase == "navigating":
                navigating += 1
                control.append(1000 * (t1 - t0))
                control_cpu.append(1000 * (c1 - c0))
                solve.append(d.solve_ms)
                planner.append(plan_ms + learn_plan_ms)  # the grid and the search run every planner_period steps
                tracker.append(controller.track_ms)
                monitor.append(controller.monitor.last_ms)
                tracked += bool(result.tracks)  # the scene is static: every moving track is a false one
                iterations.append(d.solver_iterations)
                step_cpu.append(1000 * (p2 - p0) + learner_cpu_ms)
                cycle.append(1000 * (t2 - t0))
                stats = controller.barrier_source.last_update[0]  # in line or from the learner process
                ran = controller.updates > updates  # an update on this step's scan
                skipped += ran and bool(getattr(stats, "skipped", False))
                learned += ran
                untrusted += not d.barrier_trusted
                false_safe.append(d.false_safe_rate)
            update.append(update_ms)
            update_cpu.append(1000 * (c1 - c0) if settings.train_before_solve else 1000 * (c2 - c1) - learn_plan_cpu_ms)
            sample.append(sample_ms)
            train.append(train_ms)
            fallbacks, failures = d.fallbacks_total, d.solver_failures_total
        memory = psutil.Process().memory_full_info()
        process = getattr(controller.barrier_source, "process", None)
        learner_memory = psutil.Process(process.pid).memory_full_info() if process is not None else None
    finally:
        controller.close()
    return {
        "control_latency_ms": _stats(control),
        "update_ms": _stats(update),
        # CPU time of this thread: less inflated than wall time when other jobs share the cores
        # (for train_before_solve, update_cpu_ms is the whole step's CPU time)
        "control_latency_cpu_ms": _stats(control_cpu),
        "update_cpu_ms": _stats(update_cpu),
        # process CPU time (every thread) of step + learn, the agent's whole controller cost per step
        "cpu_ms_per_step": _stats(step_cpu),
        "cycle_ms": _stats(cycle),
        "skipped_updates": skipped,
        "updates": learned,  # barrier updates run on navigating steps (trained or skipped)
        # how well the barrier in use fits (over the navigating steps): a speed-up must not lose it
        "untrusted_steps": untrusted,
        "false_safe_rate": _stats(false_safe),
        "solve_ms": _stats(solve),
        "planner_ms": _stats(planner),
        "tracker_ms": _stats(tracker),
        "monitor_ms": _stats(monitor),
        "monitor_interventions": controller.monitor.interventions,
        "moving_track_steps": tracked,
        "sample_ms": _stats(sample),
        "train_ms": _stats(train),
        "iterations": _stats(iterations),
        "rss_mb": memory.rss / 2**20,
        "pss_mb": getattr(memory, "pss", memory.rss) / 2**20,
        # the learner process's own (0 in line): the agent's memory is both
        "learner_rss_mb": learner_memory.rss / 2**20 if learner_memory else 0.0,
        "learner_pss_mb": getattr(learner_memory, "pss", 0.0) / 2**20 if learner_memory else 0.0,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "fallbacks": int(fallbacks),
        "solver_failures": int(failures),
        "rti_handovers": controller.nmpc.rti_handovers,  # solver rti's steps that IPOPT solved instead
        "steps": len(sequence.scans),
        "navigating_steps": navigating,
        "config": _config_dict(settings),
    }


def _config_dict(settings: ControllerSettings) -> dict:
    def plain(v):
        return list(v) if isinstance(v, tuple) else v

    flat = {}
    for group in GROUPS:
        flat.update({k: plain(v) for k, v in dataclasses.asdict(getattr(settings, group)).items()})
    flat.update({f.name: getattr(settings, f.name) for f in dataclasses.fields(settings) if f.name not in GROUPS})
    return flat


def machine() -> dict:
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _table(results: dict[str, dict]) -> str:
    names = list(results)
    rows = [
        ("cpu_ms_per_step p50", lambda r: r["cpu_ms_per_step"]["p50"]),
        ("cpu_ms_per_step p95", lambda r: r["cpu_ms_per_step"]["p95"]),
        ("cpu_ms_per_step mean", lambda r: r["cpu_ms_per_step"]["mean"]),
        ("control latency p50 ms", lambda r: r["control_latency_ms"]["p50"]),
        ("control latency p95 ms", lambda r: r["control_latency_ms"]["p95"]),
        ("control CPU p50 ms", lambda r: r["control_latency_cpu_ms"]["p50"]),
        ("control CPU p95 ms", lambda r: r["control_latency_cpu_ms"]["p95"]),
        ("solve p50 ms", lambda r: r["solve_ms"]["p50"]),
        ("solve p95 ms", lambda r: r["solve_ms"]["p95"]),
        ("barrier update p50 ms", lambda r: r["update_ms"]["p50"]),
        ("barrier update p95 ms", lambda r: r["update_ms"]["p95"]),
        ("update CPU p50 ms", lambda r: r["update_cpu_ms"]["p50"]),
        ("update CPU p95 ms", lambda r: r["update_cpu_ms"]["p95"]),
        ("sampling p50 ms", lambda r: r["sample_ms"]["p50"]),
        ("sampling p95 ms", lambda r: r["sample_ms"]["p95"]),
        ("training p50 ms", lambda r: r["train_ms"]["p50"]),
        ("training p95 ms", lambda r: r["train_ms"]["p95"]),
        ("local planner mean ms", lambda r: r["planner_ms"]["mean"]),
        ("local planner p95 ms", lambda r: r["planner_ms"]["p95"]),
        ("tracker mean ms", lambda r: r["tracker_ms"]["mean"]),
        ("tracker p95 ms", lambda r: r["tracker_ms"]["p95"]),
        ("safety monitor mean ms", lambda r: r.get("monitor_ms", {}).get("mean", 0.0)),
        ("safety monitor p95 ms", lambda r: r.get("monitor_ms", {}).get("p95", 0.0)),
        ("monitor interventions", lambda r: r.get("monitor_interventions", 0)),
        ("steps with moving tracks", lambda r: r.get("moving_track_steps", 0)),
        ("iterations p50", lambda r: r["iterations"]["p50"]),
        ("cycle (step + learn) p50 ms", lambda r: r.get("cycle_ms", {}).get("p50", 0.0)),
        ("cycle (step + learn) p95 ms", lambda r: r.get("cycle_ms", {}).get("p95", 0.0)),
        ("barrier updates", lambda r: r["updates"]),
        ("skipped updates", lambda r: r["skipped_updates"]),
        ("untrusted steps", lambda r: r["untrusted_steps"]),
        ("false-safe rate p50 %", lambda r: 100 * r["false_safe_rate"]["p50"]),
        ("false-safe rate p95 %", lambda r: 100 * r["false_safe_rate"]["p95"]),
        ("fallbacks", lambda r: r["fallbacks"]),
        ("rti steps solved by IPOPT", lambda r: r.get("rti_handovers", 0)),
        ("navigating steps", lambda r: r["navigating_steps"]),
        ("rss MB", lambda r: r["rss_mb"]),
        ("pss MB", lambda r: r["pss_mb"]),
        ("learner process rss MB", lambda r: r.get("learner_rss_mb", 0.0)),
        ("learner process pss MB", lambda r: r.get("learner_pss_mb", 0.0)),
    ]
    width = max([14, *(len(n) + 2 for n in names)])
    header = f"{'':<26}" + "".join(f"{n:>{width}}" for n in names)
    header += "".join(f"{'ratio ' + str(i):>10}" for i in range(1, len(names)))  # each / the first
    lines = [header]

    def value(get, result) -> float:
        try:
            return float(get(result))
        except (KeyError, TypeError):  # a figure an older commit's benchmark did not report
            return float("nan")

    for label, get in rows:
        values = [value(get, results[n]) for n in names]
        line = f"{label:<26}" + "".join(f"{v:>{width}.2f}" for v in values)
        line += "".join(f"{(v / values[0] if values[0] else float('nan')):>10.2f}" for v in values[1:])
        lines.append(line)
    return "\n".join(lines)


#: `nmpc-lbf bench controller --help`'s description (the module docstring has the details).
HELP_DESCRIPTION = """\
Latency and memory of one agent's controller, one thread, on a fixed seeded
sequence of scans and poses (no world, no Zenoh): Controller.step, then
Controller.learn, as the agent node runs them. Prints a table (and ratios with
--compare); --json writes the results. The settings below configure the run.
Exit codes: 0 measured, 2 bad arguments."""


class BaselineError(RuntimeError):
    """The baseline commit could not be checked out or benchmarked."""


def _checkout(ref: str, into: Path) -> str:
    """Commit REF of this checkout's repository as plain files in `into`; its full hash."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--verify", f"{ref}^{{commit}}"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
        archive = subprocess.run(["git", "-C", str(root), "archive", commit], capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        detail = detail.decode() if isinstance(detail, bytes) else detail
        raise BaselineError(f"cannot check out {ref!r} from {root}: {detail.strip() or exc}") from None
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return commit


def _run_tree(root: Path, arguments: list[str], out: Path) -> dict:
    """`nmpc-lbf bench controller ARGUMENTS` of the source tree at `root` (its packages first on
    the path), in a fresh process; its JSON results."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(root / "logging")]))
    command = [sys.executable, "-m", "nmpc_lbf.cli", "bench", "controller", *arguments, "--json", str(out)]
    done = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise BaselineError(f"the benchmark of {root} failed (exit {done.returncode}): {done.stderr.strip()[-600:]}")
    return json.loads(out.read_text())


def compare_with_baseline(
    ref: str,
    sequence_arguments: list[str],
    rounds: int,
    json_path: str | None,
    this_tree_arguments: list[str],
) -> int:
    """This tree's and commit REF's benchmark, each in its own process, alternating for `rounds`;
    the round with the lowest cpu_ms_per_step p50 counts for each. Prints the table with ratios.

    Both run the same sequence (`sequence_arguments`: --steps, --scene-seed and a --scan-period
    given on the command line). REF runs with its own defaults; this tree's run also gets
    `this_tree_arguments` (settings flags), so a ratio can be taken against a configuration that
    is not the default here (`--solver ipopt`)."""
    import tempfile

    this_tree = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as tmp:
        base_tree = Path(tmp) / "tree"
        base_tree.mkdir()
        commit = _checkout(ref, base_tree)
        common = sequence_arguments
        this_name = " ".join(["this tree", *this_tree_arguments])
        runs = {f"baseline {commit[:7]}": (base_tree, common), this_name: (this_tree, common + this_tree_arguments)}
        results: dict[str, dict] = {}
        for round_index in range(rounds):
            for name, (root, arguments) in runs.items():
                print(f"round {round_index + 1}/{rounds}: {name} ...", flush=True)
                result = _run_tree(root, arguments, Path(tmp) / f"{round_index}-{len(results)}.json")
                if name not in results or result["cpu_ms_per_step"]["p50"] < results[name]["cpu_ms_per_step"]["p50"]:
                    results[name] = result
    print(_table(results))
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_avg']}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"baseline": commit, "rounds": rounds, "machine": info, **results}, f, indent=2)
    return 0


#: Options of the comparison itself and of the sequence both trees run, not passed on to this
#: tree's run alone by --baseline.
_BASELINE_OWN_OPTIONS = ("--baseline", "--rounds", "--json", "--steps", "--scene-seed", "--scan-period")


def _sequence_arguments(args: argparse.Namespace) -> list[str]:
    """The sequence's options for both trees' runs. --scan-period only when it is not the
    default, so a baseline older than the option (dcbfd53) still runs its scan-every-tick bench."""
    arguments = ["--steps", str(args.steps), "--scene-seed", str(args.scene_seed)]
    return arguments + (["--scan-period", str(args.scan_period)] if abs(args.scan_period - DT) > 1e-9 else [])


def _this_tree_arguments(argv: list[str]) -> list[str]:
    """argv without the comparison's own options and their values: the settings flags that
    --baseline applies to this tree's run only."""
    kept, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item in _BASELINE_OWN_OPTIONS:
            skip = True
        elif not item.startswith(tuple(f"{option}=" for option in _BASELINE_OWN_OPTIONS)):
            kept.append(item)
    return kept


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="nmpc-lbf bench controller",
        usage="%(prog)s [--compare KEY=VALUE ...] [--OPTION ...]",
        description=HELP_DESCRIPTION,
        formatter_class=SettingsHelpFormatter,
    )
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--steps", type=int, default=300, help="control steps to feed (default: %(default)s, 15 s)")
    parser.add_argument(
        "--scene-seed", type=int, default=0, help="seed of the generated obstacle field (default: %(default)s)"
    )
    parser.add_argument(
        "--scan-period",
        type=float,
        default=DT,
        metavar="S",
        help="a new scan every S s, a multiple of the 0.05 s step (0.2: the 5 Hz LiDAR of tb3_burger) "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--compare-paper",
        action="store_true",
        help="also run the paper's configuration (full batch, 20 epochs, train then solve) and print ratios",
    )
    parser.add_argument(
        "--learner-process",
        action="store_true",
        help="learn in a process of its own, as the agent does (its CPU counts in cpu_ms_per_step); "
        "with --baseline REF, e.g. HEAD, beside the in-line learner",
    )
    parser.add_argument(
        "--compare",
        nargs="+",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="also run with these setting overrides and print ratios; repeatable, e.g. --compare fit_check=false",
    )
    parser.add_argument(
        "--baseline",
        metavar="REF",
        help="also run commit REF's own benchmark (its defaults) alternating with this tree's, print ratios; "
        "the same sequence, settings flags to this tree's run",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="interleaved runs of each configuration; the one with the lowest cpu_ms_per_step p50 counts "
        "(default: %(default)s)",
    )
    add_settings_arguments(parser)
    args = parser.parse_args(argv)
    compares = []
    for items in args.compare:
        if any("=" not in item for item in items):
            parser.error("--compare takes KEY=VALUE ...")
        compares.append(dict(item.split("=", 1) for item in items))

    if not (args.scan_period >= DT - 1e-9 and abs(args.scan_period / DT - round(args.scan_period / DT)) < 1e-6):
        parser.error(f"--scan-period must be a multiple of {DT} s")
    if args.baseline:
        if compares or args.compare_paper:
            parser.error("--baseline compares the two trees' defaults: it takes no --compare or --compare-paper")
        try:
            return compare_with_baseline(
                args.baseline, _sequence_arguments(args), max(args.rounds, 1), args.json, _this_tree_arguments(argv)
            )
        except BaselineError as exc:
            print(f"nmpc-lbf bench controller: {exc}", file=sys.stderr)
            return 2

    from robot_agent.settings_error import SettingsError

    try:
        settings = settings_from_args(args)
        compared = {" ".join(f"{k}={v}" for k, v in o.items()): settings_from_overrides(o, settings) for o in compares}
    except SettingsError as exc:
        parser.error(str(exc))

    import torch

    torch.set_num_threads(1)
    sequence = generate_sequence(args.steps, args.scene_seed, args.scan_period)
    print(
        f"bench controller: {args.steps} steps, {RAYS} rays, a scan every {args.scan_period:g} s, "
        f"Np={settings.nmpc.horizon}, solver={settings.nmpc.solver}, one thread"
        + (", learning in a process of its own" if args.learner_process else ""),
        flush=True,
    )
    configs = {"default": settings}
    if args.compare_paper:
        configs["paper"] = settings_from_overrides(PAPER_OVERRIDES, settings)
    configs.update(compared)
    results: dict[str, dict] = {}
    for _ in range(max(args.rounds, 1)):
        for name, config in configs.items():
            result = {**run_config(config, sequence, args.learner_process), "scan_period_s": args.scan_period}
            if name not in results or result["cpu_ms_per_step"]["p50"] < results[name]["cpu_ms_per_step"]["p50"]:
                results[name] = result
    info = machine()
    print(_table(results))
    print(f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_avg']}")
    bars = results["default"]
    print(
        f"bars (docs/architecture.md): control p95 {bars['control_latency_ms']['p95']:.1f} ms (<= 5), "
        f"update p95 {bars['update_ms']['p95']:.1f} ms (<= 10), cpu_ms_per_step p50/p95 "
        f"{bars['cpu_ms_per_step']['p50']:.1f}/{bars['cpu_ms_per_step']['p95']:.1f} ms (<= 8/15 for the whole "
        f"agent process; this is the controller alone), rss {bars['rss_mb']:.0f} MB (<= 450)"
    )
    if args.json:
        out = {**results["default"], "machine": info}
        out.update({name: r for name, r in results.items() if name != "default"})
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
