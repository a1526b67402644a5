"""A recording cut short (SIGKILL, or bytes lost at the end) is rebuilt into a valid file."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from nmpc_log.mcap_io import WriterSettings, iter_messages
from nmpc_log.recovery import recover
from nmpc_log.synthetic import write_straight_past_circle
from rosbags.highlevel import AnyReader

from nmpc_lbf.processes import stop
from nmpc_lbf.wire import encode, open_session
from nmpc_lbf.wire.codec import header, msg_class

CLOCK = "rosgraph_msgs/msg/Clock"


def clock_bytes(i: int) -> bytes:
    return encode(msg_class(CLOCK)(clock=header(i * 0.01).stamp), CLOCK)


@pytest.mark.integration
def test_sigkill_loses_at_most_about_the_last_second(router, processes, tmp_path):
    out = tmp_path / "killed.mcap"
    recorder = processes.start("recorder", "record", "--out", str(out), "--connect", router, ready="recorder ready")
    rate, seconds = 200, 3.0
    sent_at = []
    with open_session(router) as session:
        publisher = session.declare_publisher("clock")
        time.sleep(0.3)
        start = time.monotonic()
        for i in range(int(rate * seconds)):
            time.sleep(max(0.0, start + i / rate - time.monotonic()))
            publisher.put(clock_bytes(i))
            sent_at.append(time.monotonic())
        recorder.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
    recorder.wait(5)
    stop(recorder)

    fixed = tmp_path / "recovered.mcap"
    result = recover(out, fixed)
    assert not result.source_complete
    stamps = [m.publish_time for m in iter_messages(fixed)]
    assert stamps == sorted(stamps) and len(stamps) == result.messages
    indices = [round(s / 1e7) for s in stamps]
    assert indices == list(range(len(indices))), "recovered messages are a prefix, none missing"
    older_than_a_second = sum(1 for t in sent_at if t < killed_at - 1.0)
    assert len(indices) >= older_than_a_second, (len(indices), older_than_a_second)

    with AnyReader([fixed]) as reader:  # the rebuilt file is a valid MCAP for an independent reader
        assert sum(1 for _ in reader.messages()) == result.messages
    # the reader of the report and replay copes with the cut file itself, up to the same chunk
    assert [m.publish_time for m in iter_messages(out)] == stamps

    cli = subprocess.run(
        [sys.executable, "-m", "nmpc_lbf.cli", "record", "--recover", str(out), str(tmp_path / "cli.mcap")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0, cli.stderr
    assert f"recovered {result.messages} messages" in cli.stdout


def test_a_file_cut_at_any_byte_recovers_a_prefix_of_its_messages(tmp_path):
    full = tmp_path / "full.mcap"
    write_straight_past_circle(full, settings=WriterSettings(chunk_size=4096))
    expected = [(m.key, m.log_time, m.data) for m in iter_messages(full, log_time_order=False)]
    data = full.read_bytes()
    previous = -1
    for cut in range(0, len(data), max(1, len(data) // 97)):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        result = recover(part, tmp_path / "fixed.mcap")
        got = [(m.key, m.log_time, m.data) for m in iter_messages(tmp_path / "fixed.mcap", log_time_order=False)]
        assert got == expected[: len(got)], f"cut at {cut}: not a prefix"
        assert len(got) >= previous, "a longer file never recovers fewer messages"
        previous = len(got)
        assert result.messages == len(got)
        direct = [(m.key, m.log_time, m.data) for m in iter_messages(part, log_time_order=False)]
        assert direct == got, f"cut at {cut}: the tolerant reader differs from recovery"
    assert recover(full, tmp_path / "again.mcap").messages == len(expected)


def test_recover_refuses_to_overwrite_its_input(tmp_path):
    path = tmp_path / "x.mcap"
    write_straight_past_circle(path)
    with pytest.raises(ValueError):
        recover(path, path)
