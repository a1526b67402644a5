"""Faults the runtime survives (DESIGN section 10), each with real processes and a real router.

1. The router killed with SIGKILL and restarted on the same endpoint, in realtime mode, under
   access control: every client reconnects with its identity; during the outage the world's
   watchdog stops the robots; the run completes; the recording has both sides of the gap.
2. An agent frozen with SIGSTOP, then resumed with SIGCONT, in lockstep: the world steps after
   the step timeout with that robot stopped (commands (0, 0)) while the other robot goes on; the
   resumed agent rejoins and the run completes.
The figures (outage, steps lost, distance moved while stopped) are printed with -s.
"""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest
from conftest import REPO
from test_mission import EVENT, ODOMETRY, goals, read_mcap

from nmpc_lbf.processes import endpoint, free_port
from nmpc_lbf.secure import write_run_secrets
from nmpc_lbf.wire.codec import decode, seconds_from_stamp
from nmpc_lbf.wire.session import open_session

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"
ROBOTS = ["tb3_1", "tb3_2"]
DT = 0.05

pytestmark = pytest.mark.integration


class Watch:
    """Live ground truth and simulation time (only to time the faults; results come from the MCAP)."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.pose: dict[str, tuple[float, float]] = {}
        self.t = 0.0
        self.subs = [session.declare_subscriber("*/ground_truth", self._on_pose),
                     session.declare_subscriber("clock", self._on_clock)]

    def _on_pose(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), ODOMETRY)
        with self.lock:
            self.pose[str(sample.key_expr).split("/")[0]] = (msg.pose.pose.position.x, msg.pose.pose.position.y)

    def _on_clock(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), "rosgraph_msgs/msg/Clock")
        with self.lock:
            self.t = seconds_from_stamp(msg.clock)

    def snapshot(self) -> tuple[float, dict]:
        with self.lock:
            return self.t, dict(self.pose)

    def wait_moved(self, robot: str, start_x: float, distance: float, timeout: float = 180.0) -> None:
        deadline = time.monotonic() + timeout
        while self.snapshot()[1].get(robot, (start_x, 0.0))[0] < start_x + distance:
            assert time.monotonic() < deadline, f"{robot} did not move {distance} m"
            time.sleep(0.05)


def agent_args(robot: str, *connection: str) -> tuple[str, ...]:
    return ("agent", "--robot", robot, "--goal", *map(str, goals()[robot]), *connection)


def finished(run) -> list[str]:
    return [e.detail for e in run["world/events"] if e.kind == "run_finished"]


def test_router_killed_and_restarted_in_realtime_the_run_completes(processes, tmp_path):
    ep = endpoint(free_port())
    secrets = write_run_secrets(tmp_path / "secrets", ROBOTS, ep)
    identity = lambda name: ("--config", str(secrets.client(name)))
    router_args = ("router", "--config", str(secrets.router), "--listen", ep)
    mcap = tmp_path / "run.mcap"
    router = processes.start("router", *router_args, ready="router ready")
    with open_session(ep, file=secrets.client("recorder")) as session:
        watch = Watch(session)
        recorder = processes.start("recorder", "record", "--out", str(mcap), *identity("recorder"),
                                   ready="recorder ready")
        for robot in ROBOTS:
            processes.start(robot, *agent_args(robot, *identity(robot)), ready="agent ready", timeout=180)
        world = processes.start("world", "world", str(SCENARIO), "--mode", "realtime", *identity("world"),
                                ready="world ready")
        watch.wait_moved("tb3_1", -1.0, 0.3)
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        killed = time.monotonic()
        time.sleep(2.0)
        processes.start("router_restarted", *router_args, ready="router ready")
        outage = time.monotonic() - killed
        assert world.wait(180) == 0, processes.log("world")
    recorder.send_signal(signal.SIGINT)
    recorder.wait(30)

    run = read_mcap(mcap, {"world/events": EVENT, **{f"{r}/ground_truth": ODOMETRY for r in ROBOTS}})
    assert finished(run) == ["all_reached"], f"{finished(run)}; world log:\n{processes.log('world')}"
    assert "collision" not in [e.kind for e in run["world/events"]]
    for robot in ROBOTS:
        steps = [round(seconds_from_stamp(m.header.stamp) / DT) for m in run[f"{robot}/ground_truth"]]
        gaps = [(b - a - 1, i) for i, (a, b) in enumerate(zip(steps, steps[1:], strict=False))]
        lost, i = max(gaps)
        assert lost * DT >= 1.0, f"{robot}: the recording shows no outage (largest gap {lost} steps)"
        before, after = run[f"{robot}/ground_truth"][i], run[f"{robot}/ground_truth"][i + 1]
        moved = math.dist((before.pose.pose.position.x, before.pose.pose.position.y),
                          (after.pose.pose.position.x, after.pose.pose.position.y))
        print(f"\n{robot}: router down {outage:.1f} s wall, {lost} steps ({lost * DT:.2f} s) missing from the "
              f"recording, moved {moved:.3f} m across the gap")
        assert moved < 0.15, f"{robot} drove {moved:.3f} m while the router was down (the watchdog should stop it)"
        assert steps[0] < steps[i] and steps[i + 1] < steps[-1], "the recording keeps both sides of the gap"


def test_a_frozen_agent_is_stepped_past_and_rejoins_in_lockstep(processes, router, tmp_path):
    mcap = tmp_path / "run.mcap"
    step_timeout = 0.5
    with open_session(router) as session:
        watch = Watch(session)
        recorder = processes.start("recorder", "record", "--out", str(mcap), "--connect", router,
                                   ready="recorder ready")
        agents = {robot: processes.start(robot, *agent_args(robot, "--connect", router), ready="agent ready",
                                         timeout=180) for robot in ROBOTS}
        world = processes.start("world", "world", str(SCENARIO), "--connect", router, "--step-timeout",
                                str(step_timeout), ready="world ready")
        watch.wait_moved("tb3_2", -1.0, 0.3)
        agents["tb3_2"].send_signal(signal.SIGSTOP)
        try:
            time.sleep(2 * step_timeout)  # the steps in flight when it froze
            t0, p0 = watch.snapshot()
            time.sleep(3.0)
            t1, p1 = watch.snapshot()
        finally:
            agents["tb3_2"].send_signal(signal.SIGCONT)
        assert world.wait(240) == 0, processes.log("world")
    recorder.send_signal(signal.SIGINT)
    recorder.wait(30)

    steps = round((t1 - t0) / DT)
    moved = {robot: math.dist(p0[robot], p1[robot]) for robot in ROBOTS}
    print(f"\nfrozen 3 s wall: the world stepped {steps} times ({t1 - t0:.2f} s); tb3_2 moved {moved['tb3_2']:.4f} m, "
          f"tb3_1 {moved['tb3_1']:.3f} m")
    assert steps >= 3, "the world must step after the step timeout without the frozen agent"
    assert moved["tb3_2"] < 1e-3, "the frozen agent's robot must stand still"
    assert moved["tb3_1"] > 0.01 or math.dist(p1["tb3_1"], goals()["tb3_1"]) < 0.1, "the other robot goes on"
    run = read_mcap(mcap, {"world/events": EVENT})
    assert finished(run) == ["all_reached"], "the resumed agent rejoins and reaches its goal"
    assert "step timeout" in processes.log("world")
