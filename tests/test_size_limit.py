"""Oversized payloads are dropped before decoding, by one shared check (nmpc_lbf.wire.limits).

Unit: the limit per key, the rate-limited log line with its count, the `KEY=BYTES` parser.
Integration, real Zenoh: 10 MB LaserScans on tb3_1/scan and 10 MB payloads on tb3_1/cmd_vel
while a lockstep world, tb3_1's agent and the recorder run: the agent keeps driving, its RSS
stays bounded, the agent, recorder and world each log one line (with the count), not one per
message, and the recording holds none of them.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from types import SimpleNamespace

import numpy as np
import psutil
import pytest
import zenoh
from conftest import REPO
from nmpc_log.mcap_io import iter_messages
from polling import wait_until

from nmpc_lbf.wire.codec import decode, encode, msg_class
from nmpc_lbf.wire.limits import DEFAULT_LIMITS, SizeLimit, SizeLimitError, limit_name, parse_size_limits
from nmpc_lbf.wire.session import open_session

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_keys_are_limited_by_their_suffix_or_global_name():
    assert limit_name("tb3_1/scan") == "scan"
    assert limit_name("robot_7/nmpc/plan") == "nmpc/plan"
    assert limit_name("clock") == "clock"
    assert limit_name("world/markers") == "world/markers"
    assert limit_name("fleet/tb3_1/scan") == "scan" and limit_name("fleet/clock") == "clock"
    assert limit_name("tb3_1/something_else") == limit_name("a/b/c") == "*"
    limit = SizeLimit({"scan": 100})
    assert limit.limit("tb3_1/scan") == 100 and limit.limit("tb3_1/odom") == DEFAULT_LIMITS["odom"]


def test_the_defaults_hold_every_legitimate_message_with_room():
    """A 360-ray scan is 1.5 KB; 16384 rays with intensities still pass; a 10 MB scan does not."""

    def scan(rays: int) -> bytes:
        msg = msg_class(LASER_SCAN)(
            header=msg_class("std_msgs/msg/Header")(
                stamp=msg_class("builtin_interfaces/msg/Time")(sec=1, nanosec=0), frame_id="tb3_1/base_scan"
            ),
            angle_min=0.0,
            angle_max=2 * np.pi,
            angle_increment=2 * np.pi / rays,
            time_increment=0.0,
            scan_time=0.05,
            range_min=0.12,
            range_max=3.5,
            ranges=np.ones(rays, np.float32),
            intensities=np.ones(rays, np.float32),
        )
        return encode(msg, LASER_SCAN)

    limit = SizeLimit()
    assert limit.admit("tb3_1/scan", len(scan(360)))
    assert limit.admit("tb3_1/scan", len(scan(16_384)))
    assert not limit.admit("tb3_1/scan", len(scan(2_500_000 // 2)))


def test_drops_are_counted_and_logged_once_per_key_per_period(caplog):
    clock = FakeClock()
    limit = SizeLimit({"scan": 1000}, log_period_s=10.0, logger=logging.getLogger("test_size"), clock=clock)
    with caplog.at_level(logging.WARNING, logger="test_size"):
        assert limit.admit("tb3_1/scan", 1000)
        for _ in range(50):
            assert not limit.admit("tb3_1/scan", 10**7)
            clock.now += 0.1  # 5 s in all
        assert not limit.admit("tb3_2/scan", 2000)  # another key: its own line
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 2, lines
        assert lines[0].startswith("tb3_1/scan: dropped 1 payload(s) over its 1000-byte size limit")
        assert lines[1].startswith("tb3_2/scan: dropped 1 ")
        clock.now = 10.5  # a period after the first line: the next drop says how many came meanwhile
        assert not limit.admit("tb3_1/scan", 10**7)
        assert caplog.records[-1].getMessage().startswith("tb3_1/scan: dropped 50 payload(s)")
        assert "51 dropped in all" in caplog.records[-1].getMessage()
    assert limit.dropped == {"tb3_1/scan": 51, "tb3_2/scan": 1}


def test_an_oversized_sample_is_never_copied():
    class Payload:
        def __len__(self):
            return 10**7

        def to_bytes(self):
            raise AssertionError("copied an oversized payload")

    sample = SimpleNamespace(key_expr="tb3_1/scan", payload=Payload())
    assert SizeLimit().payload(sample) is None
    small = SimpleNamespace(key_expr="tb3_1/scan", payload=zenoh.ZBytes(b"abc"))
    assert SizeLimit().payload(small) == b"abc"


@pytest.mark.parametrize(
    "items, message",
    [
        (["scan"], "KEY=BYTES"),
        (["lidar=10"], "'lidar=10'"),
        (["scan=ten"], "scan: BYTES must be a whole number"),
        (["scan=0"], "scan: BYTES must be > 0"),
        (["odom=-5"], "odom: BYTES must be > 0"),
    ],
)
def test_bad_size_limit_arguments_name_the_key(items, message):
    with pytest.raises(SizeLimitError, match=message):
        parse_size_limits(items)
    assert parse_size_limits(["scan=2048", "*=10", "nmpc/plan=5"]) == {"scan": 2048, "*": 10, "nmpc/plan": 5}


def huge_scan(stamp_sec: int, size_bytes: int = 10 * 1024 * 1024) -> bytes:
    """A well-formed LaserScan of about `size_bytes` whose geometry matches its ray count: without
    a size limit the agent would decode it, accept it and try to control on 2.6 million rays."""
    rays = size_bytes // 4
    msg = msg_class(LASER_SCAN)(
        header=msg_class("std_msgs/msg/Header")(
            stamp=msg_class("builtin_interfaces/msg/Time")(sec=stamp_sec, nanosec=0), frame_id="tb3_1/base_scan"
        ),
        angle_min=0.0,
        angle_max=float(2 * np.pi * (rays - 1) / rays),
        angle_increment=float(2 * np.pi / rays),
        time_increment=0.0,
        scan_time=0.05,
        range_min=0.12,
        range_max=3.5,
        ranges=np.full(rays, 2.0, np.float32),
        intensities=np.zeros(0, np.float32),
    )
    return encode(msg, LASER_SCAN)


class Answers:
    def __init__(self, session):
        self.lock = threading.Lock()
        self.count = 0
        self.x = None
        self.subs = [
            session.declare_subscriber("tb3_1/cmd_vel", self._on_cmd),
            session.declare_subscriber("tb3_1/ground_truth", self._on_pose),
        ]

    def _on_cmd(self, sample) -> None:
        if len(sample.payload) < 1000:  # not the flood's
            with self.lock:
                self.count += 1

    def _on_pose(self, sample) -> None:
        x = decode(sample.payload.to_bytes(), ODOMETRY).pose.pose.position.x
        with self.lock:
            self.x = x

    def snapshot(self) -> tuple[int, float | None]:
        with self.lock:
            return self.count, self.x


def drop_lines(processes, name: str, key: str) -> list[str]:
    return [line for line in processes.log(name).splitlines() if f"{key}: dropped" in line]


@pytest.mark.integration
def test_ten_megabyte_payloads_are_dropped_and_the_agent_keeps_driving(processes, router, tmp_path):
    mcap = tmp_path / "run.mcap"
    with open_session(router) as session:
        answers = Answers(session)
        recorder = processes.start(
            "recorder", "record", "--out", str(mcap), "--connect", router, ready="recorder ready"
        )
        agent = processes.start(
            "tb3_1", "agent", "--robot", "tb3_1", "--goal", "1.0", "0.5", "--connect", router, ready="agent ready",
            timeout=180,
        )  # fmt: skip
        processes.start(
            "world", "world", str(SCENARIO), "--connect", router, "--step-timeout", "0.3", "--duration", "600",
            ready="world ready",
        )  # fmt: skip
        wait_until(lambda: answers.snapshot()[0] >= 20, timeout=60, what="the agent to answer", period=0.1)
        rss = psutil.Process(agent.pid)
        before = rss.memory_info().rss
        count0, x0 = answers.snapshot()
        # BLOCK: the default (drop when the queue is full) may drop every 10 MB put on a loaded
        # machine, and then no process has anything to drop
        scan_pub = session.declare_publisher("tb3_1/scan", congestion_control=zenoh.CongestionControl.BLOCK)
        cmd_pub = session.declare_publisher("tb3_1/cmd_vel", congestion_control=zenoh.CongestionControl.BLOCK)
        payload = huge_scan(stamp_sec=1)
        peak, sent = before, 0
        start = time.monotonic()
        for i in range(20):  # 20 x 10 MB in about 4 s
            scan_pub.put(payload)
            if i % 5 == 0:
                cmd_pub.put(payload)  # garbage for the world too
            sent += 1
            time.sleep(0.2)
            peak = max(peak, rss.memory_info().rss)
        flood_s = time.monotonic() - start
        time.sleep(2.0)
        peak = max(peak, rss.memory_info().rss)
        count1, x1 = answers.snapshot()
        after = rss.memory_info().rss
    recorder.send_signal(signal.SIGINT)
    recorder.wait(30)

    growth_mb = (peak - before) / 2**20
    print(
        f"\n{sent} x {len(payload) / 2**20:.1f} MB on tb3_1/scan in {flood_s:.1f} s: agent RSS {before / 2**20:.0f} MB "
        f"before, peak +{growth_mb:.1f} MB, after {after / 2**20:.0f} MB; {count1 - count0} commands meanwhile, "
        f"tb3_1 moved {x1 - x0:.3f} m"
    )
    assert agent.poll() is None, processes.log("tb3_1")
    assert count1 - count0 >= 20, "the agent stopped answering"
    assert x1 - x0 > 0.02, "the agent stopped driving"
    assert growth_mb < 60, f"agent RSS grew {growth_mb:.0f} MB"
    for name, key in (("tb3_1", "tb3_1/scan"), ("recorder", "tb3_1/scan"), ("world", "tb3_1/cmd_vel")):
        wait_until(lambda n=name, k=key: drop_lines(processes, n, k), timeout=30, what=f"{name}'s drop of {key}")
        lines = drop_lines(processes, name, key)
        assert len(lines) == 1, f"{name}: {lines or processes.log(name)[-3000:]}"
        assert f"over its {DEFAULT_LIMITS[key.partition('/')[2]]}-byte size limit" in lines[0]
    assert max(len(m.data) for m in iter_messages(mcap)) < DEFAULT_LIMITS["*"], "an oversized payload was recorded"


def test_the_viewer_drops_an_oversized_payload_and_forwards_the_rest(caplog):
    pytest.importorskip("foxglove")
    from nmpc_log import synthetic

    from nmpc_lbf.view import Viewer, ViewSettings

    class Payload(bytes):
        def to_bytes(self) -> bytes:
            return bytes(self)

    scan = Payload(encode(synthetic.laser_scan(1.0, np.full(360, 2.0)), LASER_SCAN))
    huge = Payload(huge_scan(stamp_sec=1, size_bytes=2 * 1024 * 1024))
    sample = lambda payload: SimpleNamespace(kind=zenoh.SampleKind.PUT, key_expr="tb3_1/scan", payload=payload)
    viewer = Viewer(ViewSettings(port=0))
    try:
        with caplog.at_level(logging.WARNING, logger="view"):
            for _ in range(5):
                viewer.on_sample(sample(huge))
            viewer.on_sample(sample(scan))
        assert viewer.forwarded == 1, "the 360-ray scan only"
        assert [r.getMessage()[:33] for r in caplog.records] == ["tb3_1/scan: dropped 1 payload(s) "]
        assert viewer.size_limit.dropped == {"tb3_1/scan": 5}
    finally:
        viewer.close()


def test_zenoh_drops_a_message_over_16_mib_on_receipt_in_every_project_config(tmp_path):
    """Beneath the per-key limits: the router and clients of deploy/zenoh/ and every identity of
    `nmpc-lbf run` drop a message over MAX_MESSAGE_SIZE before buffering it, and go on."""
    import json

    from nmpc_lbf.processes import endpoint, free_port
    from nmpc_lbf.secure import write_run_secrets
    from nmpc_lbf.wire.limits import MAX_MESSAGE_SIZE
    from nmpc_lbf.wire.session import session_config

    ep = endpoint(free_port())
    secrets = write_run_secrets(tmp_path / "secrets", ["tb3_1"], ep)
    for path in (secrets.router, secrets.client("tb3_1"), secrets.client("recorder")):
        limit = json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/rx/max_message_size"))
        assert limit == MAX_MESSAGE_SIZE, path
    got: list[int] = []
    with (
        zenoh.open(session_config(mode="router", listen=ep, connect=None)),
        zenoh.open(session_config(ep)) as subscriber_session,
        zenoh.open(session_config(ep)) as publisher_session,
    ):
        sub = subscriber_session.declare_subscriber("big", lambda s: got.append(len(s.payload)))
        time.sleep(0.5)
        # BLOCK: the default (drop when the queue is full) may drop the 16 MiB one on a loaded machine
        publisher = publisher_session.declare_publisher("big", congestion_control=zenoh.CongestionControl.BLOCK)
        publisher.put(b"a" * 100)
        for size in (MAX_MESSAGE_SIZE - 1024, MAX_MESSAGE_SIZE + 1024 * 1024, 10 * MAX_MESSAGE_SIZE // 8):
            publisher.put(b"b" * size)
        time.sleep(1.5)
        publisher.put(b"c" * 100)
        wait_until(
            lambda: got[-1:] == [100] and len(got) >= 3, timeout=10, what=lambda: f"the last 100-byte put; got {got}"
        )
        sub.undeclare()
    assert got == [100, MAX_MESSAGE_SIZE - 1024, 100]
