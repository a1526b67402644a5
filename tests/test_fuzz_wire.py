"""Bad input on every key the world, an agent, the recorder and the view subscribe, fuzzed with hypothesis.

While a lockstep world, two agents, a recorder and a viewer run, a fuzzing session publishes random bytes and
valid-but-absurd messages on `tb3_1/scan`, `tb3_1/odom`, `tb3_1/goal_pose`, `clock` (the agent's
keys) and `tb3_1/cmd_vel`, `tb3_2/cmd_vel` (the world's): huge and empty arrays, lengths that do
not match, zero or negative angle increments, NaN and inf in every float field, stamps far in the
past or future, some with the stamp of the step being answered. Then: no process died, nothing
the world or an agent published is non-finite (the fuzzer's own puts carry an attachment and are
told apart), both agents still answer and the world still steps, and the recorder's file reads
back with no payload over its key's size limit in it.
Memory is checked elsewhere: a payload over its key's size limit is dropped undecoded
(tests/test_size_limit.py: 10 MB scans), and an absurd goal or pose costs the local planner what a
near one does (tests/test_local_planner.py).
"""

from __future__ import annotations

import importlib.util
import math
import signal
import threading
import time

import numpy as np
import pytest
from conftest import REPO
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msg_factory import random_message
from polling import wait_until

from nmpc_lbf.wire.codec import decode, encode, seconds_from_stamp
from nmpc_lbf.wire.session import open_session

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"
FUZZ = b"fuzz"
TYPES = {
    "tb3_1/scan": "sensor_msgs/msg/LaserScan",
    "tb3_1/odom": "nav_msgs/msg/Odometry",
    "tb3_1/goal_pose": "geometry_msgs/msg/PoseStamped",
    "clock": "rosgraph_msgs/msg/Clock",
    "tb3_1/cmd_vel": "geometry_msgs/msg/TwistStamped",
    "tb3_2/cmd_vel": "geometry_msgs/msg/TwistStamped",
}

pytestmark = pytest.mark.integration

ABSURD = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e30, -1e30, 1e-45, 3.4e38]), st.floats(width=32)
)
LENGTHS = st.sampled_from([0, 1, 359, 360, 361, 100_000])


class Wire:
    """What the world and the agents publish (not the fuzzer), and the newest clock."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.bad: list[str] = []
        self.answers: dict[str, int] = {}
        self.clock_ns = 0
        self.subs = [
            session.declare_subscriber(key, self._on) for key in ("*/cmd_vel", "*/odom", "*/ground_truth", "clock")
        ]

    def _on(self, sample) -> None:
        if sample.attachment is not None and sample.attachment.to_bytes() == FUZZ:
            return
        key = str(sample.key_expr)
        kind = key.split("/")[-1]
        typename = {
            "cmd_vel": TYPES["tb3_1/cmd_vel"],
            "odom": TYPES["tb3_1/odom"],
            "ground_truth": TYPES["tb3_1/odom"],
            "clock": TYPES["clock"],
        }[kind]
        msg = decode(sample.payload.to_bytes(), typename)
        if kind == "cmd_vel":
            values = (msg.twist.linear.x, msg.twist.angular.z)
        elif kind == "clock":
            values = (seconds_from_stamp(msg.clock),)
        else:
            p = msg.pose.pose
            values = (p.position.x, p.position.y, p.orientation.z, p.orientation.w, msg.twist.twist.linear.x)
        with self.lock:
            if not all(math.isfinite(v) for v in values):
                self.bad.append(f"{key}: {values}")
            if kind == "cmd_vel":
                self.answers[key] = self.answers.get(key, 0) + 1
            if kind == "clock":
                self.clock_ns = msg.clock.sec * 10**9 + msg.clock.nanosec

    def snapshot(self):
        with self.lock:
            return list(self.bad), dict(self.answers), self.clock_ns


def stamp_of(ns: int, choice: int, far: int):
    """The current step's stamp, or one far in the past or future (or out of range for nanosec)."""
    if choice == 0:
        return ns // 10**9, ns % 10**9
    if choice == 1:
        return far, 0
    return ns // 10**9, 2**32 - 1  # nanosec >= 1e9: not a valid time


@st.composite
def payloads(draw, wire: Wire):
    key = draw(st.sampled_from(sorted(TYPES)))
    if draw(st.integers(0, 4)) == 0:
        return key, draw(st.binary(max_size=4096))  # garbage, sometimes with a CDR header
    msg = random_message(TYPES[key], np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    sec, nanosec = stamp_of(wire.snapshot()[2], draw(st.integers(0, 2)), draw(st.integers(-(2**31), 2**31 - 1)))
    stamp = msg.clock if key == "clock" else msg.header.stamp
    stamp.sec, stamp.nanosec = sec, nanosec
    if key.endswith("/scan"):
        n = draw(LENGTHS)
        msg.ranges = np.full(n, draw(ABSURD), dtype=np.float32)
        if n and draw(st.booleans()):
            msg.ranges[draw(st.integers(0, n - 1))] = draw(ABSURD)
        msg.intensities = np.zeros(draw(LENGTHS), dtype=np.float32)
        for name in ("angle_min", "angle_max", "angle_increment", "range_min", "range_max"):
            if draw(st.booleans()):
                setattr(msg, name, draw(ABSURD))
    elif key.endswith("/odom"):
        for obj, name in [
            (msg.pose.pose.position, "x"),
            (msg.pose.pose.position, "y"),
            (msg.pose.pose.orientation, "z"),
            (msg.pose.pose.orientation, "w"),
            (msg.twist.twist.linear, "x"),
            (msg.twist.twist.angular, "z"),
        ]:
            if draw(st.booleans()):
                setattr(obj, name, draw(ABSURD))
    elif key.endswith("/goal_pose"):
        for obj, name in [(msg.pose.position, "x"), (msg.pose.position, "y"), (msg.pose.orientation, "w")]:
            setattr(obj, name, draw(ABSURD))
    elif key.endswith("/cmd_vel"):
        msg.twist.linear.x, msg.twist.angular.z = draw(ABSURD), draw(ABSURD)
    return key, encode(msg, TYPES[key])


def test_garbage_and_absurd_messages_on_every_key_crash_nothing_and_publish_no_nan(processes, router, tmp_path):
    from nmpc_log.mcap_io import iter_messages

    from nmpc_lbf.wire.limits import SizeLimit

    mcap = tmp_path / "fuzz.mcap"
    with open_session(router) as observer, open_session(router) as fuzzer:
        wire = Wire(observer)
        procs = {
            "recorder": processes.start(
                "recorder", "record", "--out", str(mcap), "--connect", router, ready="recorder ready"
            )
        }
        if importlib.util.find_spec("foxglove") is not None:
            procs["view"] = processes.start("view", "view", "--connect", router, "--port", "0", ready="view ready")
        procs |= {
            robot: processes.start(
                robot, "agent", "--robot", robot, "--goal", *goal, "--connect", router, ready="agent ready", timeout=180
            )
            for robot, goal in (("tb3_1", ("1.0", "0.5")), ("tb3_2", ("1.0", "-0.5")))
        }
        procs["world"] = processes.start(
            "world",
            "world",
            str(SCENARIO),
            "--connect",
            router,
            "--step-timeout",
            "0.3",
            "--duration",
            "600",
            ready="world ready",
        )
        wait_until(lambda: len(wire.snapshot()[1]) >= 2, timeout=60, what="the agents to answer", period=0.1)
        publishers = {key: fuzzer.declare_publisher(key) for key in TYPES}
        sent = {key: 0 for key in TYPES}

        @settings(max_examples=400, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(st.data())
        def publish(data):
            key, payload = data.draw(payloads(wire))
            publishers[key].put(payload, attachment=FUZZ)
            sent[key] += 1
            time.sleep(0.005)

        publish()
        time.sleep(1.0)
        _, answers_before, clock_before = wire.snapshot()
        time.sleep(3.0)  # still answering and stepping after the fuzz?
        bad, answers_after, clock_after = wire.snapshot()

    print(f"\nfuzzed: {sent}")
    dead = {name: proc.returncode for name, proc in procs.items() if proc.poll() is not None}
    assert dead == {}, f"died: {dead}\n" + "\n".join(processes.log(name)[-2000:] for name in dead)
    assert bad == [], f"non-finite values published: {bad[:10]}"
    assert clock_after > clock_before, "the world stopped stepping"
    for key in ("tb3_1/cmd_vel", "tb3_2/cmd_vel"):
        assert answers_after.get(key, 0) > answers_before.get(key, 0), f"{key}: the agent stopped answering"
    procs["recorder"].send_signal(signal.SIGINT)
    assert procs["recorder"].wait(30) == 0, processes.log("recorder")
    limit = SizeLimit()
    recorded = [(m.key, len(m.data)) for m in iter_messages(mcap)]
    assert sum(1 for key, _ in recorded if key in TYPES) > 100, "the recorder recorded the fuzz"
    assert all(size <= limit.limit(key) for key, size in recorded), "an oversized payload was recorded"
