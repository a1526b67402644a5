"""`nmpc-lbf run`: validation before anything starts, the [agent] overrides reaching the agents
as flags, a crashed agent detected and reported, Ctrl-C stopping every process with a valid MCAP."""

from __future__ import annotations

import json
import signal
import subprocess
import time
import tomllib

import numpy as np
import psutil
import pytest
import tomli_w
from conftest import REPO
from mcap.reader import make_reader
from nmpc_lbf_deploy.launch import (
    EXIT_COLLISION,
    EXIT_CRASH,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_TIMEOUT,
    EXIT_USAGE,
    LaunchError,
    agent_flags,
    plan_run,
)
from polling import wait_until

from nmpc_lbf.processes import nmpc_lbf_command

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(nmpc_lbf_command("run", *args), capture_output=True, text=True, timeout=timeout)


def scenario_with(tmp_path, extra: str, name: str = "bad.toml"):
    path = tmp_path / name
    path.write_text(SCENARIO.read_text() + "\n" + extra + "\n")
    return path


def test_exit_codes_are_distinct_and_documented():
    codes = [EXIT_OK, EXIT_USAGE, EXIT_COLLISION, EXIT_TIMEOUT, EXIT_CRASH, EXIT_INTERRUPTED]
    assert len(set(codes)) == len(codes)
    text = subprocess.run(nmpc_lbf_command("run", "--help"), capture_output=True, text=True).stdout
    for code in codes:
        assert f"\n  {code} " in text, f"exit code {code} is not documented in --help"


@pytest.mark.parametrize(
    "extra, named",
    [
        ("[lidar]\nrays = 360\nspam = 1", "spam"),  # unknown key in the scenario itself
        ("[agent]\nhorizn = 12", "horizn"),  # unknown controller setting
        ('[agent]\nhorizon = "long"', "horizon"),  # bad value of a known one
        ("[agent]\ndt = 0.1", "dt"),  # the controller's period must be the world's
    ],
)
def test_a_bad_scenario_is_refused_naming_the_file_and_the_key(tmp_path, extra, named):
    with pytest.raises(LaunchError) as error:
        plan_run(scenario_with(tmp_path, extra), None)
    assert named in str(error.value) and "bad.toml" in str(error.value)


def test_a_bad_scenario_exits_2_before_starting_anything(tmp_path):
    out = tmp_path / "out"
    done = run(str(scenario_with(tmp_path, "[agent]\nhorizn = 12")), "--out", str(out))
    assert done.returncode == EXIT_USAGE, done.stderr
    assert "horizn" in done.stderr and "bad.toml" in done.stderr
    assert not out.exists(), "nothing may be started (or written) for a bad scenario"


def test_a_missing_scenario_exits_2(tmp_path):
    done = run(str(tmp_path / "nope.toml"), "--out", str(tmp_path / "out"))
    assert done.returncode == EXIT_USAGE and "nope.toml" in done.stderr


def test_agent_overrides_become_flags_that_give_the_same_settings(tmp_path):
    from robot_agent.agent_cli import build_parser
    from robot_agent.settings_cli import settings_from_args, settings_from_overrides

    overrides = {
        "horizon": 15,
        "q_weights": [5.0, 5.0, 0.1],
        "allow_reverse": True,
        "state_bounds": None,
        "labeling": "paper",
        "gamma": 0.2,
        "fit_check": False,
    }
    assert {"--allow-reverse", "--no-fit-check"} <= set(agent_flags(overrides))  # booleans are flags
    args = build_parser().parse_args(["--robot", "tb3_1", *agent_flags(overrides)])
    assert settings_from_args(args) == settings_from_overrides(overrides)

    table = "\n".join(
        f"{k} = {v}"
        for k, v in {"horizon": 15, "q_weights": "[5.0, 5.0, 0.1]", "allow_reverse": "false", "gamma": 0.2}.items()
    )
    plan = plan_run(scenario_with(tmp_path, "[agent]\n" + table, "ok.toml"), None)
    flags = plan.agent_args["tb3_2"]
    assert flags[:6] == ["--robot", "tb3_2", "--goal", "1.0", "-0.5", "--horizon"]
    assert "--no-allow-reverse" in flags and "false" not in flags
    parsed = build_parser().parse_args(flags)
    settings = settings_from_args(parsed)
    assert (
        settings.nmpc.horizon,
        settings.nmpc.q_weights,
        settings.nmpc.allow_reverse,
        settings.nmpc.gamma,
        settings.nmpc.dt,
    ) == (15, (5.0, 5.0, 0.1), False, 0.2, 0.05)
    realtime = plan_run(scenario_with(tmp_path, "[agent]\n" + table, "ok.toml"), "realtime")
    assert settings_from_args(build_parser().parse_args(realtime.agent_args["tb3_2"])).learner_waits, (
        "realtime waits for each update too (on a loaded CPU not waiting braked or touched)"
    )
    told = plan_run(scenario_with(tmp_path, "[agent]\nlearner_waits = false", "told.toml"), "realtime")
    assert not settings_from_args(build_parser().parse_args(told.agent_args["tb3_1"])).learner_waits


class Launcher:
    """`nmpc-lbf run` in the background; its children's PIDs are collected so they can always be killed."""

    def __init__(self, tmp_path, scenario=SCENARIO, *extra: str):
        self.out = tmp_path / "run"
        self.proc = subprocess.Popen(
            nmpc_lbf_command("run", str(scenario), "--out", str(self.out), *extra),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.pids: set[int] = set()

    def children(self) -> list[psutil.Process]:
        kids = psutil.Process(self.proc.pid).children(recursive=True)
        self.pids |= {k.pid for k in kids}
        return kids

    def wait_for_world(self, timeout: float = 180) -> None:
        log = self.out / "logs" / "world.log"

        def world_ready() -> bool:
            if log.exists() and "world ready" in log.read_text():
                return True
            assert self.proc.poll() is None, self.proc.stdout.read()  # the launcher still runs
            return False

        wait_until(world_ready, timeout, "the world to become ready", period=0.1)
        time.sleep(1.0)  # a few steps
        assert len(self.children()) == 7  # router, recorder, 2 agents and their learners, world

    def finish(self, timeout: float) -> tuple[int, str]:
        """Wait for the launcher to end (collecting its children's PIDs meanwhile, so the fixture can
        kill them if it never does); its exit code and output. Fails after `timeout` s."""
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None:
            try:
                self.children()
            except psutil.Error:  # it ended between poll() and here
                break
            assert time.monotonic() < deadline, f"nmpc-lbf run still running after {timeout:.0f} s"
            time.sleep(0.2)
        out, _ = self.proc.communicate(timeout=10)
        return self.proc.returncode, out

    def alive_children(self) -> list[int]:
        return [
            pid for pid in self.pids if psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        ]

    def kill_all(self) -> None:
        if self.proc.poll() is None:
            try:
                self.children()  # the newest ones too
            except psutil.Error:
                pass
        for pid in [*self.pids, self.proc.pid]:
            try:
                psutil.Process(pid).kill()
            except psutil.Error:
                pass


@pytest.fixture
def launcher(tmp_path):
    launch = Launcher(tmp_path)
    try:
        yield launch
    finally:
        launch.kill_all()


@pytest.fixture
def launch_run(tmp_path):
    """`launch_run(scenario, *flags)`: `nmpc-lbf run` in the background, every process it started
    killed at teardown, even when the test fails."""
    launched = []

    def start(scenario, *extra: str) -> Launcher:
        launched.append(Launcher(tmp_path, scenario, *extra))
        return launched[-1]

    try:
        yield start
    finally:
        for launch in launched:
            launch.kill_all()


@pytest.mark.integration
def test_a_crashed_agent_is_detected_and_reported_with_its_log(launcher):
    launcher.wait_for_world()
    (victim,) = [p for p in launcher.children() if "tb3_2" in p.cmdline()]
    victim.kill()
    out, _ = launcher.proc.communicate(timeout=120)
    assert launcher.proc.returncode == EXIT_CRASH, out
    assert "agent tb3_2 exited with -9" in out and "last lines of" in out and "tb3_2.log" in out
    assert launcher.alive_children() == []


@pytest.mark.integration
def test_ctrl_c_stops_every_process_and_leaves_a_valid_mcap(launcher):
    launcher.wait_for_world()
    launcher.proc.send_signal(signal.SIGINT)
    out, _ = launcher.proc.communicate(timeout=60)
    assert launcher.proc.returncode == EXIT_INTERRUPTED, out
    assert launcher.alive_children() == []
    with open(launcher.out / "run.mcap", "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    assert "interrupted" in out


ONE_ROBOT = REPO / "tests" / "data" / "one_robot.toml"


def one_robot(path, name: str, duration: float, agent: dict | None = None):
    """tests/data/one_robot.toml as `path`, with this world name and duration and an [agent] table."""
    scenario = tomllib.loads(ONE_ROBOT.read_text())
    scenario["world"].update(name=name, duration=duration)
    if agent:
        scenario["agent"] = agent
    path.write_text(tomli_w.dumps(scenario))
    return path


@pytest.mark.integration
def test_timeout_exits_4(tmp_path):
    path = one_robot(tmp_path / "short.toml", "too_short", 1.0)
    done = run(str(path), "--out", str(tmp_path / "out"), "--quiet", timeout=180)
    assert done.returncode == EXIT_TIMEOUT, done.stdout + done.stderr
    assert "timeout" in done.stdout


@pytest.mark.integration
def test_collision_exits_3_and_the_agent_overrides_reach_the_agent(tmp_path):
    # without the barrier condition, the detour, the side bias, the local planner and the safety
    # monitor the NMPC is the paper's plain NMPC: it drives straight into the obstacle it does not
    # know; only the [agent] table says so
    blind = {
        "barrier_condition": False, "detour_angle": 0.0, "side_bias": 0.0, "planner": "none", "safety_monitor": False,
    }  # fmt: skip
    path = one_robot(tmp_path / "blind.toml", "blind", 30.0, blind)
    done = run(str(path), "--out", str(tmp_path / "out"), "--quiet", timeout=300)
    assert done.returncode == EXIT_COLLISION, done.stdout + done.stderr
    assert "collision" in done.stdout


@pytest.mark.integration
def test_the_safety_monitor_alone_keeps_a_blind_robot_off_the_obstacle_as_in_process(tmp_path):
    """no_barrier drives straight at the circle; with the monitor on it stops short of it (a
    timeout, no collision), every intervention is in the recording and summary.json, and the
    in-process episode of the same scenario does exactly the same."""
    from nmpc_log.rundata import load_run

    from evaluation.episode import run_episode
    from world_server.scenario import load_scenario

    path = one_robot(tmp_path / "monitored.toml", "monitored", 8.0, {"safety_monitor": True})
    out = tmp_path / "out"
    done = run(str(path), "--out", str(out), "--method", "no_barrier", "--quiet", timeout=300)
    assert done.returncode == EXIT_TIMEOUT, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    robot = summary["robots"]["tb3_1"]
    assert summary["collisions"] == 0 and robot["min_clearance_obstacle_m"] > 0.0
    assert robot["monitor_stops"] > 0 and summary["monitor_interventions"] == robot["monitor_interventions"]
    recorded = load_run(out / "run.mcap")
    assert recorded.diagnostics["tb3_1"]["monitor_interventions_total"][-1] == robot["monitor_interventions"]
    assert (out / "plots" / "trajectories.png").stat().st_size > 1000

    in_process = run_episode(load_scenario(path), "no_barrier")
    assert in_process.metrics["collisions"] == 0
    # the agent also answers the world's last scan, at the end time, which no world step follows
    answered = recorded.monitor_actions["tb3_1"][:, 0] < in_process.metrics["sim_time_s"] - 1e-6
    assert in_process.metrics["monitor_interventions"] == int(answered.sum())
    truth = recorded.ground_truth["tb3_1"]
    poses = in_process.trajectories()["tb3_1"]
    assert len(poses) == len(truth.t)
    np.testing.assert_allclose(np.column_stack([truth.x, truth.y]), poses[:, :2], atol=1e-6)


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--real-time-factor", "0"], "expected a finite number > 0"),
        (["--real-time-factor", "-2"], "expected a finite number > 0"),
        (["--real-time-factor", "nan"], "expected a finite number > 0"),
        (["--mode", "lockstep", "--real-time-factor", "2"], "needs realtime mode"),
        (["--real-time-factor", "3"], "but the mode is lockstep (the scenario's world.mode)"),  # one_robot.toml's
    ],
)
def test_a_bad_real_time_factor_exits_2_before_starting_anything(tmp_path, flags, says):
    out = tmp_path / "out"
    done = run(str(ONE_ROBOT), "--out", str(out), *flags)
    assert done.returncode == EXIT_USAGE, done.stdout + done.stderr
    assert says in done.stderr
    assert not out.exists(), "nothing may be started (or written) for a bad factor"


@pytest.mark.integration
def test_realtime_at_factor_2_runs_twice_as_fast_and_records_the_factor(tmp_path, launch_run):
    """One robot at --real-time-factor 2: the recording's clock runs about twice as fast as the
    wall clock (a loose bound: machines are noisy), summary.json says 2.0 beside the mode, and
    `nmpc-lbf report` gives the same from the MCAP alone."""
    from nmpc_log.rundata import load_run

    launch = launch_run(ONE_ROBOT, "--mode", "realtime", "--real-time-factor", "2", "--quiet")
    code, out = launch.finish(timeout=300)
    assert code in (EXIT_OK, EXIT_TIMEOUT), out  # the outcome is not what this test is about
    assert launch.alive_children() == []
    summary = json.loads((launch.out / "summary.json").read_text())
    assert (summary["mode"], summary["real_time_factor"]) == ("realtime", 2.0)
    assert list(summary)[:3] == ["scenario", "mode", "real_time_factor"]
    assert "realtime x2" in out
    clock = load_run(launch.out / "run.mcap").clock  # (sim t s, log time ns)
    sim = clock[-1, 0] - clock[0, 0]
    wall = (clock[-1, 1] - clock[0, 1]) * 1e-9
    assert sim > 2.0 and 1.3 < sim / wall < 4.0, (sim, wall)

    again = tmp_path / "again"
    report = subprocess.run(
        nmpc_lbf_command("report", str(launch.out / "run.mcap"), "--out", str(again), "--no-plots"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert report.returncode == 0, report.stdout + report.stderr
    recomputed = json.loads((again / "summary.json").read_text())
    assert recomputed["real_time_factor"] == 2.0 and recomputed["mode"] == "realtime"
