"""End to end with the real world server: record a live run, read it independently, report it, replay its scans."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest
from conftest import SCENARIOS
from nmpc_log.report import write_report
from rosbags.highlevel import AnyReader

from nmpc_lbf.processes import stop, wait_for_line
from nmpc_lbf.wire import decode, encode, open_session
from nmpc_lbf.wire.codec import header, msg_class
from nmpc_lbf.wire.keys import RobotKeys

pytestmark = pytest.mark.integration

SCENARIO = SCENARIOS / "scenario2_four_robots.toml"


def drive(endpoint: str, robot: RobotKeys, v: float, done: threading.Event) -> None:
    """A stand-in agent: its liveliness token and a constant command stamped with the newest clock."""
    latest = {"t": 0.0}

    def on_clock(sample):
        clock = decode(sample.payload.to_bytes(), "rosgraph_msgs/msg/Clock").clock
        latest["t"] = clock.sec + clock.nanosec * 1e-9

    twist = msg_class("geometry_msgs/msg/Twist")
    vec = msg_class("geometry_msgs/msg/Vector3")
    with open_session(endpoint) as session:
        session.declare_subscriber("clock", on_clock)
        token = session.liveliness().declare_token(robot.agent_token)
        publisher = session.declare_publisher(robot.cmd_vel)
        while not done.wait(0.05):
            cmd = msg_class("geometry_msgs/msg/TwistStamped")(
                header=header(latest["t"], "base_footprint"),
                twist=twist(linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)),
            )
            publisher.put(encode(cmd, "geometry_msgs/msg/TwistStamped"))
        token.undeclare()


def test_live_world_recording_reads_reports_and_replays(router, processes, tmp_path):
    run = tmp_path / "run.mcap"
    recorder = processes.start("recorder", "record", "--out", str(run), "--connect", router, ready="recorder ready")
    done = threading.Event()
    agent = threading.Thread(target=drive, args=(router, RobotKeys("tb3_1"), 0.1, done), daemon=True)
    agent.start()
    time.sleep(0.5)
    world = processes.start(
        "world",
        "world",
        str(SCENARIO),
        "--connect",
        router,
        "--mode",
        "realtime",
        "--duration",
        "3",
        ready="world ready",
    )
    world.wait(30)
    done.set()
    agent.join(5)
    time.sleep(0.3)
    assert stop(recorder) == 0, processes.log("recorder")

    counts = Counter()
    with AnyReader([run]) as reader:
        for connection, _t, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)  # every message deserializes
            counts[connection.topic] += 1
    assert counts["/tb3_4/scan"] >= 40 and counts["/world/markers"] >= 2 and counts["/tb3_1/cmd_vel"] >= 20
    assert counts["/tf"] >= 40 and counts["/clock"] >= 40

    summary = write_report(run, tmp_path / "report")
    assert summary["scenario"] == "scenario2_four_robots" and summary["mode"] == "realtime"
    assert sorted(summary["robots"]) == ["tb3_1", "tb3_2", "tb3_3", "tb3_4"]
    assert not summary["success"]  # a 3 s timeout
    assert summary["sim_time_s"] == pytest.approx(3.0, abs=0.1)
    assert summary["robots"]["tb3_1"]["path_length_m"] > 0.15
    assert summary["robots"]["tb3_2"]["path_length_m"] == pytest.approx(0.0, abs=1e-9)
    for robot in summary["robots"].values():
        assert 0.0 < robot["min_clearance_obstacle_m"] < 1.0  # the walls are 0.5 m away, minus the radius
        assert robot["min_clearance_robot_m"] > 0.0
    assert (tmp_path / "report" / "plots" / "trajectories.png").exists()

    received = Counter()
    with open_session(router) as session:
        session.declare_subscriber("*/scan", lambda s: received.update([str(s.key_expr)]))
        time.sleep(0.3)
        replay = processes.start(
            "replay", "replay", str(run), "--connect", router, "--keys", "*/scan", ready="replay ready"
        )
        assert wait_for_line(processes.log_dir / "replay.log", "replay: sent", 30, replay), processes.log("replay")
        replay.wait(10)
        time.sleep(0.3)
    for robot in ("tb3_1", "tb3_2", "tb3_3", "tb3_4"):
        assert received[f"{robot}/scan"] >= 0.99 * counts[f"/{robot}/scan"], (robot, received, counts)
