"""Runs the (episode, method) tasks of a suite: in-process or through the launcher, on local worker
processes or a Dask cluster, appending one result row per task to results.jsonl as it finishes.
Through the launcher an episode may run in realtime (at a real-time factor): every row then says
the clock mode, the factor, how many episodes ran at once and the share of control ticks missed.

Contract: a task never takes the sweep down. An exception becomes an `error` row whose traceback is
in DIR/logs/<family>_<index>_<method>.log; rows are flushed one by one, so an interrupted sweep
keeps everything finished and `--resume` runs only what is missing (error rows are run again).
Tasks are submitted largest first (robots x duration) so the pool does not end on one long episode.
Every worker process runs torch on one thread, as an agent process does.
"""

from __future__ import annotations

import concurrent.futures as futures
import gc
import json
import multiprocessing
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import tomli_w

from evaluation.episode import INTERRUPTED, EpisodeSettings, parse_method
from evaluation.outcomes import COLLIDED, ERROR, SUCCESS, TIMEOUT
from evaluation.suite_episode import Episode
from nmpc_lbf.process_tuning import single_threaded
from nmpc_lbf.processes import spawn, stop

TRANSPORTS = ("inprocess", "zenoh")
MODES = ("lockstep", "realtime")  # the world's clock (in-process episodes are always lockstep)
TRAJECTORY_PERIOD_S = 0.5  # trajectories kept in a failed row are sampled at this period


@dataclass(frozen=True)
class Task:
    """One episode run with one method."""

    episode: Episode
    method: str

    @property
    def key(self) -> tuple[str, str]:
        return (self.episode.id, self.method)

    @property
    def method_slug(self) -> str:
        """The method spec as a file name (a variant's ':' and '=' become '_')."""
        return "".join(c if c.isalnum() or c in "_-." else "_" for c in self.method)

    @property
    def slug(self) -> str:
        return f"{self.episode.family}_{self.episode.folder.replace('/', '_')}_{self.method_slug}"

    def cost(self) -> float:
        """A rough size for scheduling: robots x simulated seconds."""
        return len(self.episode.scenario.get("robots", [])) * float(self.episode.scenario["world"].get("duration", 90))


@dataclass(frozen=True)
class RunOptions:
    out: Path
    transport: str = "inprocess"
    episode: EpisodeSettings = EpisodeSettings()
    keep_trajectories: bool = False  # every row keeps its trajectories (tests); else failed rows only
    mode: str = "lockstep"  # the world's clock mode (realtime only with transport zenoh)
    real_time_factor: float = 1.0  # realtime: the world steps every dt / factor of wall time
    episodes_at_once: int | None = 1  # tasks running side by side (local workers); None: unknown (Dask)


def sweep_fields(options: RunOptions) -> dict:
    """What every row of this sweep says about its timing: clock mode, factor, episodes at once."""
    return {
        "mode": options.mode,
        "real_time_factor": options.real_time_factor,
        "episodes_at_once": options.episodes_at_once,
    }


def base_row(task: Task) -> dict:
    e = task.episode
    return {
        "suite": e.suite,
        "family": e.family,
        "kind": e.kind,
        "episode": e.id,
        "index": e.index,
        "seed": e.seed,
        "perturbation": e.perturbation,
        "realism": e.scenario["world"].get("realism", "ideal"),
        "method": task.method,
    }


def _downsample(trajectories: dict[str, np.ndarray], dt: float) -> dict[str, list]:
    every = max(1, int(round(TRAJECTORY_PERIOD_S / dt)))
    out = {}
    for name, poses in trajectories.items():
        poses = np.asarray(poses)[:, :2]
        picked = poses[::every]
        if len(poses) and (len(poses) - 1) % every:
            picked = np.vstack([picked, poses[-1:]])
        out[name] = np.round(picked, 3).tolist()
    return out


def run_task(task: Task, options: RunOptions) -> dict:
    """The result row of one task; never raises (an exception is an error row with a log)."""
    _one_thread()
    row = {**base_row(task), **sweep_fields(options)}
    started = time.perf_counter()
    try:
        if options.transport == "zenoh":
            metrics, trajectories = _run_through_launcher(task, options)
        else:
            metrics, trajectories = _run_in_process(task, options)
        row.update(metrics)
        row["error"] = None
        if options.keep_trajectories or row["outcome"] != SUCCESS:
            row["trajectories"] = _downsample(trajectories, float(task.episode.scenario["world"].get("dt", 0.05)))
    except Exception as exc:  # noqa: BLE001 - one bad episode must not end the sweep
        log = options.out / "logs" / f"{task.slug}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(traceback.format_exc())
        row.update(
            outcome=ERROR,
            error=f"{type(exc).__name__}: {exc}"[:300],
            log=str(log),
            wall_s=round(time.perf_counter() - started, 3),
        )
    finally:
        # run_episode freezes the heap (gc.freeze) for its loop; a worker runs many episodes, so
        # unfreeze and collect what the finished one left in reference cycles.
        gc.unfreeze()
        gc.collect()
    return row


def _one_thread() -> None:
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _run_in_process(task: Task, options: RunOptions) -> tuple[dict, dict]:
    from evaluation.episode import run_episode

    run = run_episode(task.episode.load(), task.method, options.episode)
    return run.metrics, run.trajectories()


def launcher_run(
    scenario_path: Path,
    out: Path,
    method: str,
    timeout_s: float | None = None,
    mode: str | None = None,
    real_time_factor: float = 1.0,
) -> int:
    """`nmpc-lbf run SCENARIO --out OUT --method METHOD --quiet [--mode M] [--real-time-factor F]`;
    returns its exit code."""
    command = [
        sys.executable,
        "-m",
        "nmpc_lbf.cli",
        "run",
        str(scenario_path),
        "--out",
        str(out),
        "--method",
        method,
        "--quiet",
        *(["--mode", mode] if mode else []),
        *(["--real-time-factor", repr(float(real_time_factor))] if real_time_factor != 1.0 else []),
    ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "launcher.log").unlink(missing_ok=True)
    launcher = spawn(command, out / "launcher.log")
    try:
        return launcher.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return -1
    finally:
        # a timeout, or this process interrupted: SIGINT lets the launcher stop the world and the
        # agents it started; its process group is killed only if it does not within 30 s
        if launcher.poll() is None:
            stop(launcher, timeout=30.0, sig=signal.SIGINT)


def _run_through_launcher(task: Task, options: RunOptions) -> tuple[dict, dict]:
    out = options.out / "runs" / task.episode.family / task.episode.folder / task.method_slug
    out.mkdir(parents=True, exist_ok=True)
    method, variant = parse_method(task.method)
    scenario = dict(task.episode.scenario)
    scenario["agent"] = {**scenario.get("agent", {}), **variant}  # a variant's settings reach the agents
    scenario_path = out / "episode.toml"  # the launcher copies it to scenario.toml beside its outputs
    scenario_path.write_text(tomli_w.dumps(scenario))
    started = time.perf_counter()
    realtime = options.mode == "realtime"
    code = launcher_run(scenario_path, out, method, mode=options.mode, real_time_factor=options.real_time_factor)
    summary_path = out / "summary.json"
    if not summary_path.exists():
        raise RuntimeError(f"nmpc-lbf run exited {code} without a summary (see {out / 'launcher.log'})")
    metrics, trajectories = metrics_from_run(task.episode, out, time.perf_counter() - started, options.episode)
    if realtime:
        metrics["missed_tick_rate"] = missed_tick_rate(
            out / "run.mcap", [r["name"] for r in task.episode.scenario["robots"]]
        )
    return metrics, trajectories


def missed_tick_rate(mcap: Path, robots: list[str]) -> float | None:
    """The share of (robot, control tick) pairs whose command came after the next tick, or never
    (benchmarks.fleet's missed deadline, over the whole run); None without ticks."""
    from benchmarks.fleet import analyse

    counted = analyse(mcap, robots, warmup_s=0.0)
    return round(counted["missed"] / counted["steps"], 4) if counted["steps"] else None


def metrics_from_run(episode: Episode, run_dir: Path, wall_s: float, settings: EpisodeSettings) -> tuple[dict, dict]:
    """The row's metrics and the true trajectories of a run of the real runtime (its MCAP and summary)."""
    from nmpc_log.rundata import load_run

    summary = json.loads((run_dir / "summary.json").read_text())
    run = load_run(run_dir / "run.mcap")
    trajectories = {n: np.column_stack([t.x, t.y, t.yaw]) for n, t in run.ground_truth.items()}
    robots = summary["robots"]
    specs = {r["name"]: r for r in episode.scenario["robots"]}
    reached = [n for n, r in robots.items() if r["reached"] and not r["collisions"]]
    collisions = int(summary.get("collisions", 0))
    outcome = COLLIDED if collisions else (SUCCESS if len(reached) == len(specs) else TIMEOUT)
    dt = float(episode.scenario["world"].get("dt", 0.05))
    window = int(round(settings.deadlock_window_s / dt))
    deadlocked = 0
    for name in specs:
        poses = trajectories.get(name)
        if name in reached or robots.get(name, {}).get("collisions") or poses is None:
            continue
        if len(poses) > window and np.hypot(*(poses[-1, :2] - poses[-1 - window, :2])) < settings.stall_distance_m:
            deadlocked += 1
    ratios = []
    for name in reached:
        start, goal = specs[name]["start"], specs[name]["goal"]
        ratios.append(
            robots[name]["path_length_m"] / max(float(np.hypot(goal[0] - start[0], goal[1] - start[1])), 1e-6)
        )
    times = [robots[n]["time_to_goal_s"] for n in reached]
    clearances_robot = [r["min_clearance_robot_m"] for r in robots.values() if r["min_clearance_robot_m"] is not None]
    metrics = {
        "outcome": outcome,
        "robots": len(specs),
        "reached": len(reached),
        "collisions": collisions,
        "makespan_s": summary.get("makespan_s") if outcome == SUCCESS else None,
        "mean_time_to_goal_s": round(float(np.mean(times)), 3) if times else None,
        "path_length_ratio": round(float(np.mean(ratios)), 4) if ratios else None,
        "min_clearance_obstacle_m": min((r["min_clearance_obstacle_m"] for r in robots.values()), default=None),
        "min_clearance_robot_m": min(clearances_robot) if clearances_robot else None,
        "deadlocked_robots": deadlocked,
        "step_ms_p95": max((r["step_ms"]["p95"] for r in robots.values()), default=None),
        "missed_tick_rate": None,  # realtime runs only (missed_tick_rate)
        "compute_ms_p50": None,
        "compute_ms_p95": None,
        "solver_failures": sum(r["solver_failures"] for r in robots.values()),
        "fallbacks": sum(r["fallbacks"] for r in robots.values()),
        "monitor_interventions": int(summary.get("monitor_interventions", 0)),
        "robot_minutes": round(len(specs) * float(summary.get("sim_time_s") or 0.0) / 60.0, 4),
        "sim_time_s": summary.get("sim_time_s"),
        "ended": "launcher",
        "wall_s": round(wall_s, 3),
    }
    return metrics, trajectories


# ---- results file ------------------------------------------------------------------------------


def read_rows(path: Path) -> list[dict]:
    """Rows of a results.jsonl; a torn last line (an interrupted write) is ignored."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def pending_tasks(tasks: list[Task], rows: list[dict]) -> list[Task]:
    """The tasks without a finished (non-error) row."""
    done = {(r["episode"], r["method"]) for r in rows if r.get("outcome") != ERROR}
    return [t for t in tasks if t.key not in done]


class ResultsFile:
    """results.jsonl, appended and flushed row by row."""

    def __init__(self, path: Path, resume: bool):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        if resume and path.exists():
            rows = read_rows(path)  # rewrite without error rows (they are run again) or a torn line
            path.write_text("".join(json.dumps(r) + "\n" for r in rows if r.get("outcome") != ERROR))
        else:
            path.write_text("")
        self._file = open(path, "a")

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


# ---- execution ----------------------------------------------------------------------------------


def _initialize_worker() -> None:
    single_threaded()  # a Dask worker's: the local pool's inherit the command's
    _die_with_parent()
    _exit_on_sigterm()
    _one_thread()


def _exit_on_sigterm() -> None:
    """SIGTERM (the sweep stopping its workers) raises SystemExit, so that `finally` blocks run: a
    realtime episode's launcher_run then stops its launcher, which stops its world and agents
    (by default a terminated worker died at once and left the launcher running its episode)."""
    import signal

    def leave(signum: int, frame: object) -> None:
        INTERRUPTED.set()  # an in-process episode stops at its next step even if a solve swallows this
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, leave)


def _die_with_parent() -> None:
    """Linux: the kernel sends this worker SIGTERM when the sweep's process dies, however it dies
    (a worker outliving a killed sweep went on burning a core for minutes)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the sweep's own clean-up still stops them
        pass


def execute(
    tasks: list[Task], options: RunOptions, workers: int, dask_address: str | None, on_row: Callable[[dict], None]
) -> None:
    """Run every task, calling on_row(row) in this process as each one finishes (largest first)."""
    ordered = sorted(tasks, key=lambda t: -t.cost())
    if not ordered:
        return
    if dask_address:
        _execute_dask(ordered, options, dask_address, on_row)
    elif workers <= 1:
        for task in ordered:
            on_row(run_task(task, options))
    else:
        _execute_pool(ordered, options, workers, on_row)


def _execute_pool(tasks: list[Task], options: RunOptions, workers: int, on_row) -> None:
    context = multiprocessing.get_context("spawn")
    before = set(multiprocessing.active_children())
    # No max_tasks_per_child: on Python 3.11 the pool stops replacing retired workers and hangs.
    pool = futures.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_initialize_worker)
    try:
        submitted = {pool.submit(run_task, task, options): task for task in tasks}
        for future in futures.as_completed(submitted):
            on_row(_result_or_error(future, submitted[future], options))
    except BaseException:  # interrupted: stop the running episodes now, not after they finish
        _terminate_children_since(before)
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _terminate_children_since(before: set) -> None:
    """SIGTERM every multiprocessing child of this process that `before` does not hold: the
    pool's workers. ProcessPoolExecutor has no public way to stop its running workers before
    Python 3.14's terminate_workers(); active_children() is multiprocessing's own list."""
    for process in multiprocessing.active_children():
        if process not in before:
            process.terminate()


def _execute_dask(tasks: list[Task], options: RunOptions, address: str, on_row) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise RuntimeError("--dask needs the optional extra: pip install -e '.[cluster]'") from exc
    with Client(address, timeout="30s") as client:
        submitted = {
            client.submit(run_task, task, options, pure=False, key=f"episode-{task.slug}"): task for task in tasks
        }
        for future in as_completed(submitted):
            on_row(_result_or_error(future, submitted[future], options))


def _result_or_error(future, task: Task, options: RunOptions) -> dict:
    """The row a worker returned, or an error row if the worker itself died."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 - a killed worker process, a lost Dask worker
        row = {**base_row(task), **sweep_fields(options)}
        row.update(outcome=ERROR, error=f"worker failed: {type(exc).__name__}: {exc}"[:300], wall_s=None)
        return row


def tasks_of(episodes: Iterable[Episode], methods: tuple[str, ...]) -> list[Task]:
    """Every (episode, method) pair, with a family's own `methods` restricting the suite's (a
    variant NAME:key=value runs wherever NAME does)."""
    tasks = []
    for episode in episodes:
        for method in methods:
            if episode.methods is None or parse_method(method)[0] in episode.methods:
                tasks.append(Task(episode, method))
    return tasks


def options_dict(options: RunOptions) -> dict:
    d = asdict(options)
    d["out"] = str(options.out)
    return d
