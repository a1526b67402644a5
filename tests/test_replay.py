"""Replay: every message of a recording comes back on its key, with the recorded spacing."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from nmpc_log.mcap_io import RunWriter
from nmpc_log.replay import key_filter
from nmpc_log.synthetic import laser_scan, odometry
from polling import wait_until

from nmpc_lbf.processes import wait_for_line
from nmpc_lbf.wire import encode, open_session
from nmpc_lbf.wire.keys import RobotKeys

pytestmark = pytest.mark.integration

ROBOT = RobotKeys("tb3_1")


def write_recording(path, seconds: float = 3.0, seed: int = 0) -> list[tuple[int, str, bytes]]:
    """Scans at irregular intervals (5-40 ms apart), odometry, and a key outside the contract."""
    rng = np.random.default_rng(seed)
    messages = []
    t = 0.0
    wall0 = time.time_ns()
    while t < seconds:
        t += float(rng.uniform(0.005, 0.040))
        k = len(messages)
        ranges = rng.uniform(0.2, 3.0, size=360)
        if k % 3 == 2:
            key, data = ROBOT.odom, encode(odometry(t, 0.1 * t, 0.0, 0.0), "nav_msgs/msg/Odometry")
        elif k % 7 == 6:
            key, data = "probe/raw", b"raw %d" % k
        else:
            key, data = ROBOT.scan, encode(laser_scan(t, ranges), "sensor_msgs/msg/LaserScan")
        messages.append((wall0 + int(t * 1e9), key, data))
    with RunWriter(path) as writer:
        for log_time, key, data in messages:
            writer.write(key, data, log_time)
    return messages


class Arrivals:
    def __init__(self):
        self.lock = threading.Lock()
        self.samples = []

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        with self.lock:
            self.samples.append((now, str(sample.key_expr), sample.payload.to_bytes()))


def replay_and_receive(router, processes, path, *args, name="replay"):
    arrivals = Arrivals()
    with open_session(router) as session:
        subscriber = session.declare_subscriber("**", arrivals)
        time.sleep(0.3)
        proc = processes.start(name, "replay", str(path), "--connect", router, *args, ready="replay ready")
        assert wait_for_line(processes.log_dir / f"{name}.log", "replay: sent", 30, proc), processes.log(name)
        proc.wait(10)
        assert proc.returncode == 0, processes.log(name)
        time.sleep(0.3)
        subscriber.undeclare()
    return arrivals.samples


def test_replay_at_1x_delivers_every_message_with_the_recorded_spacing(router, processes, tmp_path):
    path = tmp_path / "run.mcap"
    recorded = write_recording(path)
    received = replay_and_receive(router, processes, path)
    assert [(k, d) for _, k, d in received] == [(k, d) for _, k, d in recorded]
    recorded_gaps = np.diff([t for t, _, _ in recorded]) * 1e-6
    received_gaps = np.diff([t for t, _, _ in received]) * 1e-6
    error = np.abs(received_gaps - recorded_gaps)
    p50, p95 = np.percentile(error, [50, 95])
    print(
        f"replay inter-arrival error over {len(error)} gaps: p50 {p50:.3f} ms, p95 {p95:.3f} ms, "
        f"max {error.max():.3f} ms"
    )
    # The spacing, not the machine's timing: the gaps (5-40 ms, irregular) follow the recorded
    # ones and the whole span is kept. A burst or a fixed rate correlates near 0; a loaded shared
    # machine (load 3-4 on 2 cores) measured p95 errors of 4.6-5.7 ms, correlation 0.97-0.98.
    correlation = np.corrcoef(recorded_gaps, received_gaps)[0, 1]
    print(f"gap correlation {correlation:.4f}")
    assert correlation >= 0.9, (p50, p95)
    assert sum(received_gaps) == pytest.approx(sum(recorded_gaps), rel=0.1)


def test_keys_filter_and_speed(router, processes, tmp_path):
    path = tmp_path / "run.mcap"
    recorded = write_recording(path, seconds=1.0, seed=1)
    received = replay_and_receive(router, processes, path, "--keys", "*/scan", "--keys", "probe/**", "--speed", "2")
    wanted = [(k, d) for _, k, d in recorded if k != ROBOT.odom]
    assert [(k, d) for _, k, d in received] == wanted
    span_recorded = (recorded[-1][0] - recorded[0][0]) * 1e-9
    span_received = (received[-1][0] - received[0][0]) * 1e-9
    assert span_received == pytest.approx(span_recorded / 2, abs=0.1)


def test_key_filter_uses_zenoh_semantics():
    scans = key_filter(("*/scan",))
    assert scans("tb3_1/scan") and not scans("tb3_1/odom") and not scans("a/b/scan")
    robot = key_filter(("tb3_2/**",))
    assert robot("tb3_2/nmpc/plan") and not robot("tb3_1/nmpc/plan")


def test_loop_replays_until_sigint_and_exits_cleanly(router, processes, tmp_path):
    import signal

    path = tmp_path / "run.mcap"
    recorded = write_recording(path, seconds=0.4, seed=2)
    arrivals = Arrivals()
    with open_session(router) as session:
        session.declare_subscriber(ROBOT.scan, arrivals)
        time.sleep(0.3)
        proc = processes.start("replay", "replay", str(path), "--connect", router, "--loop", ready="replay ready")
        scans = sum(1 for _, k, _ in recorded if k == ROBOT.scan)
        wait_until(lambda: len(arrivals.samples) > 2 * scans, timeout=20, what="the replay to go round more than twice")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0, processes.log("replay")
    assert len(arrivals.samples) > 2 * scans, "it went round more than twice"
