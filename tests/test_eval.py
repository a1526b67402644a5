"""`nmpc-lbf eval` end to end: a tiny suite through the real command, in-process vs the real runtime,
resume, report, export and a local Dask cluster.

The tiny suite is built so each outcome shows up: an obstacle straight ahead (no_barrier must
collide: the suite detects unsafety; nmpc_lbf must reach), a swap too short to finish (a timeout,
re-run through `nmpc-lbf run` into failures/), and a scenario whose [agent] settings cannot build a
controller (an error row with its traceback; the sweep goes on).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from polling import wait_until

from evaluation.episode import EpisodeSettings, run_episode
from evaluation.runner import metrics_from_run, read_rows
from evaluation.suite import load_suite
from world_server.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]

OBSTACLE_AHEAD = """
[world]
name = "obstacle_ahead"
bounds = [-1.6, -1.0, 1.6, 1.0]
duration = 30.0

[[obstacles]]
shape = "circle"
center = [0.0, 0.0]
radius = 0.2

[[robots]]
name = "tb3_1"
start = [-1.1, 0.0, 0.0]
goal = [1.1, 0.0]
"""

BAD_AGENT = """
[world]
name = "bad_agent"
bounds = [-1.0, -1.0, 1.0, 1.0]
duration = 5.0

[agent]
horizon = 1

[[robots]]
name = "tb3_1"
start = [-0.5, 0.0, 0.0]
goal = [0.5, 0.0]
"""

SUITE = """
[suite]
name = "tiny"
seed = 3
methods = ["nmpc_lbf", "no_barrier"]

[[family]]
kind = "file"
name = "obstacle_ahead"
paths = ["obstacle_ahead.toml"]

[[family]]
kind = "swap"
name = "short_swap"
episodes = 1
robots = 2
radius = 0.8
duration = 4.0

[[family]]
kind = "file"
name = "broken"
paths = ["bad_agent.toml"]
"""


def eval_command(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "nmpc_lbf.cli", "eval", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


@pytest.fixture
def tiny_suite(tmp_path) -> Path:
    (tmp_path / "obstacle_ahead.toml").write_text(OBSTACLE_AHEAD)
    (tmp_path / "bad_agent.toml").write_text(BAD_AGENT)
    path = tmp_path / "tiny.toml"
    path.write_text(SUITE)
    return path


def expected_cells(rows: list[dict]) -> dict:
    """Outcome counts per (method, family) computed here, independently of evaluation.results."""
    cells = {}
    for row in rows:
        for family in (row["family"], "total"):
            cells.setdefault((row["method"], family), Counter())[row["outcome"]] += 1
    return cells


@pytest.mark.integration
def test_tiny_suite_end_to_end(tiny_suite, tmp_path):
    out = tmp_path / "eval"
    result = eval_command(str(tiny_suite), "--out", str(out), "--workers", "2", "--rerun-failures", "1")
    assert result.returncode == 1, result.stdout + result.stderr  # 1: the broken episode is an error row
    rows = read_rows(out / "results.jsonl")
    assert sorted((r["episode"], r["method"]) for r in rows) == sorted(
        (e, m) for e in ("obstacle_ahead/000", "short_swap/000", "broken/000") for m in ("nmpc_lbf", "no_barrier")
    )
    by_key = {(r["episode"], r["method"]): r for r in rows}

    # the suite detects unsafety, and the learned barrier is what prevents it
    unsafe = by_key[("obstacle_ahead/000", "no_barrier")]
    assert unsafe["outcome"] == "collision" and unsafe["collisions"] >= 1 and unsafe["min_clearance_obstacle_m"] < 0
    safe = by_key[("obstacle_ahead/000", "nmpc_lbf")]
    assert safe["outcome"] == "success" and safe["min_clearance_obstacle_m"] > 0 and safe["path_length_ratio"] > 1
    assert by_key[("short_swap/000", "nmpc_lbf")]["outcome"] == "timeout"
    broken = by_key[("broken/000", "nmpc_lbf")]
    assert broken["outcome"] == "error" and "horizon" in Path(broken["log"]).read_text()

    # summary.json agrees with the rows
    summary = json.loads((out / "summary.json").read_text())
    assert summary["suite"] == "tiny" and summary["episodes"] == 3
    assert summary["methods"] == ["nmpc_lbf", "no_barrier"]
    assert summary["families"] == ["obstacle_ahead", "short_swap", "broken"]
    for (method, family), counts in expected_cells(rows).items():
        cell = summary["results"][method][family]
        n = sum(counts.values())
        assert cell["episodes"] == n
        for outcome, key in (
            ("success", "success_rate"),
            ("collision", "collision_rate"),
            ("timeout", "timeout_rate"),
            ("error", "error_rate"),
        ):
            assert cell[key] == pytest.approx(counts[outcome] / n)
        assert cell["success_ci95"][0] <= cell["success_rate"] <= cell["success_ci95"][1]
    table = (out / "table.md").read_text()
    assert "| nmpc_lbf |" in table and "| no_barrier |" in table and "obstacle_ahead" in table
    assert len((out / "results.csv").read_text().splitlines()) == 1 + len(rows)
    for name in ("success_rate", "makespan", "clearance_obstacle", "clearance_robot", "failures"):
        assert (out / "plots" / f"{name}.png").stat().st_size > 1000

    # failures/: runnable scenarios, and the default method's failure through the real runtime
    failed = out / "failures" / "short_swap" / "000"
    assert load_scenario(failed / "scenario.toml").world.duration == 4.0
    assert (failed / "nmpc_lbf" / "run.mcap").stat().st_size > 0
    rerun = json.loads((failed / "nmpc_lbf" / "summary.json").read_text())
    assert rerun["success"] is False and rerun["collisions"] == 0
    assert load_scenario(out / "failures" / "obstacle_ahead" / "000" / "scenario.toml").robots[0].name == "tb3_1"

    # --resume runs only the error rows again, --report redraws from results.jsonl alone
    again = eval_command(str(tiny_suite), "--out", str(out), "--resume", "--rerun-failures", "0")
    assert again.returncode == 1 and "4 already done" in again.stdout, again.stdout + again.stderr
    assert len(read_rows(out / "results.jsonl")) == len(rows)
    (out / "summary.json").unlink()
    (out / "table.md").unlink()
    redraw = eval_command("--report", str(out))
    assert redraw.returncode == 0, redraw.stderr
    assert json.loads((out / "summary.json").read_text()) == summary


@pytest.mark.integration
@pytest.mark.parametrize("realism", ["ideal", "tb3_burger"])
def test_in_process_episode_equals_the_real_runtime(tmp_path, realism):
    """Same scenario, same method: the in-process loop and `nmpc-lbf run` give the same trajectories,
    in the ideal world and at tb3_burger's mixed rates (a 5 Hz scan, 30 Hz odometry, 20 Hz control)."""
    scenario_path = REPO / "tests" / "data" / "two_robots.toml"
    scenario = load_scenario(scenario_path, realism)
    in_process = run_episode(scenario, "nmpc_lbf")
    out = tmp_path / "run"
    command = [sys.executable, "-m", "nmpc_lbf.cli", "run", str(scenario_path), "--out", str(out), "--quiet"]
    run = subprocess.run([*command, "--realism", realism], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert run.returncode == 0, run.stdout + run.stderr
    assert json.loads((out / "summary.json").read_text())["realism"] == realism
    suite_path = tmp_path / "one.toml"
    suite_path.write_text(f'[suite]\nname = "one"\n\n[[family]]\nkind = "file"\npaths = ["{scenario_path}"]\n')
    episode = load_suite(suite_path).episodes()[0]
    metrics, trajectories = metrics_from_run(episode, out, 0.0, EpisodeSettings())
    for name, poses in in_process.trajectories().items():
        recorded = trajectories[name]
        assert len(recorded) == len(poses)
        np.testing.assert_allclose(recorded[:, :2], poses[:, :2], atol=1e-6)
    for key in ("outcome", "reached", "collisions", "makespan_s", "mean_time_to_goal_s"):
        assert metrics[key] == in_process.metrics[key], key
    assert metrics["path_length_ratio"] == pytest.approx(in_process.metrics["path_length_ratio"], abs=1e-3)


@pytest.mark.integration
def test_export_writes_runnable_scenarios(tiny_suite, tmp_path):
    out = tmp_path / "exported"
    result = eval_command(str(tiny_suite), "--export", str(out))
    assert result.returncode == 0, result.stderr
    files = sorted(out.rglob("*.toml"))
    assert [f.relative_to(out).as_posix() for f in files] == [
        "broken/000.toml",
        "obstacle_ahead/000.toml",
        "short_swap/000.toml",
    ]
    assert len(load_scenario(out / "short_swap" / "000.toml").robots) == 2


def test_bad_suite_and_method_are_clear_errors(tiny_suite, tmp_path):
    result = eval_command(str(tiny_suite), "--out", str(tmp_path / "x"), "--methods", "nmpc_lbf,bogus")
    assert result.returncode == 2 and "bogus" in result.stderr and "scan_cbf" in result.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[suite]\nname = "bad"\n\n[[family]]\nkind = "swap"\nepisodes = 1\nradius = -1.0\n')
    result = eval_command(str(bad), "--out", str(tmp_path / "y"))
    assert result.returncode == 2 and "radius" in result.stderr and str(bad) in result.stderr
    assert not (tmp_path / "y" / "results.jsonl").exists()


@pytest.mark.integration
def test_dask_local_cluster_runs_the_episodes(tiny_suite, tmp_path):
    import distributed  # the [test] extra installs it

    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        out = tmp_path / "dask"
        result = eval_command(
            str(tiny_suite),
            "--out",
            str(out),
            "--dask",
            cluster.scheduler_address,
            "--families",
            "obstacle_ahead",
            "--methods",
            "no_barrier",
            "--rerun-failures",
            "0",
        )
        assert result.returncode == 0, result.stdout + result.stderr
    rows = read_rows(out / "results.jsonl")
    assert [(r["episode"], r["method"], r["outcome"]) for r in rows] == [
        ("obstacle_ahead/000", "no_barrier", "collision")
    ]


@pytest.mark.integration
def test_zenoh_transport_gives_the_in_process_outcome(tiny_suite, tmp_path):
    """--transport zenoh runs the episode through `nmpc-lbf run`; its row matches the in-process row."""
    rows = {}
    for transport in ("inprocess", "zenoh"):
        out = tmp_path / transport
        result = eval_command(
            str(tiny_suite),
            "--out",
            str(out),
            "--transport",
            transport,
            "--workers",
            "1",
            "--families",
            "obstacle_ahead",
            "--methods",
            "nmpc_lbf",
            "--rerun-failures",
            "0",
        )
        assert result.returncode == 0, result.stdout + result.stderr
        (rows[transport],) = read_rows(out / "results.jsonl")
    assert (tmp_path / "zenoh" / "runs" / "obstacle_ahead" / "000" / "nmpc_lbf" / "run.mcap").stat().st_size > 0
    for key in ("outcome", "reached", "collisions", "makespan_s", "mean_time_to_goal_s"):
        assert rows["zenoh"][key] == rows["inprocess"][key], key
    assert rows["zenoh"]["min_clearance_obstacle_m"] == pytest.approx(
        rows["inprocess"]["min_clearance_obstacle_m"], abs=0.02
    )


LONG_SUITE = """
[suite]
name = "long"
seed = 3
methods = ["nmpc_lbf"]

[[family]]
kind = "swap"
name = "long_swap"
episodes = 2
robots = 4
radius = 1.8
duration = 300.0
"""


@pytest.mark.integration
def test_a_killed_sweep_stops_its_workers_at_once_and_keeps_its_rows(tmp_path):
    """`kill PID` of a sweep with 2 workers mid-episode: it stops the running episodes (not after
    they finish), exits 130 and no worker process is left."""
    import signal
    import time

    import psutil

    suite = tmp_path / "long.toml"
    suite.write_text(LONG_SUITE)
    out = tmp_path / "eval"
    argv = [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(suite), "--out", str(out), "--workers", "2"]
    sweep = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers: list[psutil.Process] = []

    def both_workers_started() -> bool:  # both workers started their episodes
        children = psutil.Process(sweep.pid).children(recursive=True)
        workers[:] = [c for c in children if "spawn_main" in " ".join(c.cmdline())]
        return len(workers) >= 2

    try:
        wait_until(both_workers_started, timeout=120, what="the sweep to start its 2 workers", period=1.0)
        assert len(workers) == 2, "the sweep never started its 2 workers"
        time.sleep(5.0)
        sweep.send_signal(signal.SIGTERM)
        _, stderr = sweep.communicate(timeout=60)
        assert sweep.returncode == 130, stderr
        assert "interrupted" in stderr and "--resume" in stderr
        gone, alive = psutil.wait_procs(workers, timeout=10)
        assert not alive, f"workers left running: {[p.pid for p in alive]}"
    finally:
        for process in [psutil.Process(sweep.pid), *workers] if sweep.poll() is None else workers:
            try:
                process.kill()
            except psutil.NoSuchProcess:
                pass
        sweep.wait(10)


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGINT"])
def test_a_killed_one_worker_sweep_stops_mid_episode_though_a_solve_swallows_the_interrupt(tmp_path, signal_name):
    """With one worker the episodes run in the sweep's own process, mostly inside IPOPT, and CasADi
    turns a KeyboardInterrupt raised there into a failed solve. The handler also sets a flag that the
    episode loop checks every step: the sweep stops mid-episode and exits 130."""
    import signal

    suite = tmp_path / "long.toml"
    suite.write_text(LONG_SUITE.replace("radius = 1.8", "radius = 3.0"))  # 6 m swaps: 30 s or more
    out = tmp_path / "eval"
    argv = [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(suite), "--out", str(out), "--workers", "1"]
    # SIGINT back to its default in the sweep: a CI started in the background ignores it, and an
    # ignored SIGINT is inherited (and then rightly left alone by the sweep)
    sweep = subprocess.Popen(
        argv,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        time.sleep(12.0)  # imports, the controllers built, some seconds into the first swap
        assert sweep.poll() is None, sweep.communicate()[1]
        sweep.send_signal(getattr(signal, signal_name))
        _, stderr = sweep.communicate(timeout=300)
        # a swallowed interrupt lets the sweep run both swaps to the end and exit 0, at any speed
        assert sweep.returncode == 130, stderr
        assert "interrupted" in stderr
        assert not (out / "results.jsonl").exists() or not (out / "results.jsonl").read_text().strip()
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait(10)


def test_realtime_eval_flags_pick_zenoh_and_bounded_workers_and_refuse_what_cannot_be():
    import os

    from evaluation.cli import parse_args, realtime_workers

    realtime = parse_args(["quick", "--out", "x", "--mode", "realtime", "--real-time-factor", "2"])
    assert (realtime.transport, realtime.workers, realtime.real_time_factor) == ("zenoh", realtime_workers(), 2.0)
    assert realtime_workers() == max(1, (os.cpu_count() or 1) // 2)  # 1 on 2 cores
    lockstep = parse_args(["quick", "--out", "x"])
    assert (lockstep.mode, lockstep.transport, lockstep.workers) == ("lockstep", "inprocess", os.cpu_count() or 1)
    assert parse_args(["quick", "--out", "x", "--mode", "realtime", "--workers", "3"]).workers == 3
    for bad in (
        ["--real-time-factor", "2"],  # lockstep
        ["--mode", "realtime", "--transport", "inprocess"],
        ["--mode", "realtime", "--dask", "tcp://127.0.0.1:1"],
        ["--mode", "realtime", "--real-time-factor", "0"],
        ["--mode", "realtime", "--real-time-factor", "nan"],
    ):
        with pytest.raises(SystemExit) as exited:
            parse_args(["quick", "--out", "x", *bad])
        assert exited.value.code == 2, bad


def test_resume_refuses_another_clock(tmp_path):
    from evaluation.cli import resumable

    (tmp_path / "eval.json").write_text(json.dumps({"perturbations": 0, "realism": "ideal", "mode": "lockstep"}))
    resumable(tmp_path, 0, "ideal", "lockstep", 1.0)
    with pytest.raises(ValueError, match="--real-time-factor"):
        resumable(tmp_path, 0, "ideal", "realtime", 2.0)


@pytest.mark.integration
def test_realtime_eval_runs_episodes_through_real_processes_at_the_factor(tiny_suite, tmp_path):
    """--mode realtime --real-time-factor 2: the episode runs through `nmpc-lbf run` in realtime at
    F=2 (its summary.json says so), the row says the clock, the factor, the episodes at once and the
    missed ticks, and the table says how many ran at once. Every process is killed if the test fails."""
    import psutil

    out = tmp_path / "eval"
    argv = [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(tiny_suite), "--out", str(out), "--mode", "realtime"]
    argv += ["--real-time-factor", "2", "--families", "obstacle_ahead", "--methods", "nmpc_lbf"]
    argv += ["--rerun-failures", "0"]
    sweep = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen: dict[int, psutil.Process] = {}
    try:
        deadline = time.monotonic() + 400
        while sweep.poll() is None:  # collect every descendant while it runs, to kill them if need be
            try:
                seen.update({p.pid: p for p in psutil.Process(sweep.pid).children(recursive=True)})
            except psutil.Error:
                pass
            assert time.monotonic() < deadline, "the realtime sweep did not finish in 400 s"
            time.sleep(0.2)
        output = sweep.communicate(timeout=10)[0]
        assert sweep.returncode == 0, output
        (row,) = read_rows(out / "results.jsonl")
        assert (row["mode"], row["real_time_factor"], row["episodes_at_once"]) == ("realtime", 2.0, 1)
        assert row["outcome"] in ("success", "timeout", "collision") and row["ended"] == "launcher"
        assert 0.0 <= row["missed_tick_rate"] <= 1.0
        run = json.loads((out / "runs" / "obstacle_ahead" / "000" / "nmpc_lbf" / "summary.json").read_text())
        assert (run["mode"], run["real_time_factor"]) == ("realtime", 2.0)
        table = (out / "table.md").read_text()
        assert "Clock: realtime over Zenoh at real-time factor 2, 1 episode at a time." in table
        assert "Missed control ticks" in table
        assert json.loads((out / "eval.json").read_text())["mode"] == "realtime"
    finally:
        for process in [*seen.values(), psutil.Process(sweep.pid)] if sweep.poll() is None else seen.values():
            try:
                process.kill()
            except psutil.Error:
                pass
        sweep.wait(10)


def test_a_launcher_run_past_its_timeout_stops_the_launcher_and_every_process_it_started(tmp_path):
    """evaluation.runner.launcher_run with a timeout: the launcher gets SIGINT and stops its world,
    agents, router and recorder (a SIGKILL would have left them running), and the call returns -1."""
    import threading

    import psutil

    from evaluation.runner import launcher_run

    scenario = tmp_path / "walled.toml"  # a wall across the way: the run lasts its 120 s, past the timeout
    scenario.write_text(
        (REPO / "tests/data/two_robots.toml").read_text().replace("duration = 40.0", "duration = 120.0")
        + '\n[[obstacles]]\nshape = "box"\ncenter = [0.3, 0.0]\nsize = [0.1, 2.6]\n'
    )
    out = tmp_path / "run"
    result: list[int] = []
    call = threading.Thread(target=lambda: result.append(launcher_run(scenario, out, "nmpc_lbf", 45.0, "realtime")))
    started: list[psutil.Process] = []

    def agents_up() -> bool:  # the launcher and, among its children, two agents
        launchers = [p for p in psutil.Process().children() if str(out) in " ".join(p.cmdline())]
        started[:] = [*launchers, *(c for p in launchers for c in p.children(recursive=True))]
        return sum(" agent " in f" {' '.join(p.cmdline())} " for p in started) >= 2

    call.start()
    try:
        wait_until(agents_up, timeout=40, what="the launcher to start its two agents", period=0.2)
        assert len(started) >= 4, [p.cmdline() for p in started]  # the launcher, a world, two agents, ...
        call.join(120)
        assert result == [-1]
        _, alive = psutil.wait_procs(started, timeout=10)
        assert not alive, f"left running: {[p.cmdline() for p in alive]}"
    finally:
        for process in started:
            try:
                process.kill()
            except psutil.NoSuchProcess:
                pass
        call.join(60)


@pytest.mark.integration
@pytest.mark.parametrize("workers", [1, 2])  # 1: the episode runs in the sweep's own process
def test_a_killed_realtime_sweep_leaves_no_launcher_world_or_agent_running(tmp_path, workers):
    """`kill PID` of a realtime sweep whose episodes run through `nmpc-lbf run`: every process
    below the sweep (workers, launchers, worlds, agents, their learners, routers, recorders) is
    gone well before the episodes (6 m swaps, 30 s or more of wall time in realtime) could have ended. The
    launcher used to be SIGKILLed, which left its agents, router and recorder running."""
    import signal

    import psutil

    suite = tmp_path / "long_realtime.toml"
    suite.write_text(LONG_SUITE.replace("robots = 4", "robots = 2").replace("radius = 1.8", "radius = 3.0"))
    out = tmp_path / "eval"
    argv = [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(suite), "--out", str(out), "--mode", "realtime"]
    sweep = subprocess.Popen(
        [*argv, "--workers", str(workers)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    below: list[psutil.Process] = []

    def agents_up() -> bool:  # two agents in each episode running
        for child in psutil.Process(sweep.pid).children(recursive=True):
            if child not in below:
                below.append(child)
        running = [p for p in below if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        return sum(" agent " in f" {' '.join(p.cmdline())} " for p in running) >= 2 * workers

    try:
        wait_until(agents_up, timeout=180, what="the sweep's episodes to start their agents", period=0.5)
        sweep.send_signal(signal.SIGTERM)
        sweep.communicate(timeout=60)
        assert sweep.returncode == 130
        _, alive = psutil.wait_procs(below, timeout=20)  # an orphaned episode would run 30 s or more
        assert not alive, f"left running: {[' '.join(p.cmdline())[:120] for p in alive]}"
    finally:
        for process in list(below):  # what a launcher started after the last look, too
            try:
                below.extend(c for c in process.children(recursive=True) if c not in below)
            except psutil.NoSuchProcess:
                pass
        for process in [psutil.Process(sweep.pid), *below] if sweep.poll() is None else below:
            try:
                process.kill()
            except psutil.NoSuchProcess:
                pass
        sweep.wait(10)


def test_failures_say_how_to_rerun_each_method(tmp_path):
    """methods.txt gives a runnable `nmpc-lbf run` line per failed method: a variant's settings are
    named for the scenario's [agent] table (run takes a method's name, not NAME:key=value)."""
    from types import SimpleNamespace

    from evaluation.cli import write_failures

    episode = SimpleNamespace(id="door/000/p2", family="door", folder="000/p2", to_toml=lambda: "# scenario\n")
    rows = [
        {"episode": "door/000/p2", "method": "nmpc_lbf:planner_after_command=true", "outcome": "timeout"},
        {"episode": "door/000/p2", "method": "no_barrier", "outcome": "collision"},
        {"episode": "door/000/p2", "method": "nmpc_lbf", "outcome": "success"},
    ]
    kept = write_failures(rows, {"door/000/p2": episode}, tmp_path)
    assert len(kept) == 3
    text = (tmp_path / "failures" / "door" / "000" / "p2" / "methods.txt").read_text()
    scenario = tmp_path / "failures" / "door" / "000" / "p2" / "scenario.toml"
    assert "--method nmpc_lbf (with planner_after_command = true in its [agent] table)" in text
    assert f"reproduce no_barrier: nmpc-lbf run {scenario} --out runs/door_000_p2 --method no_barrier\n" in text
    assert "nmpc_lbf: success" not in text and "METHOD" not in text
