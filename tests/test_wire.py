"""The wire contract: keys, CDR round trips for every type, and an independent decoder agrees."""

import math

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from msg_factory import assert_messages_equal, random_message

from nmpc_lbf.wire import (
    RobotKeys,
    decode,
    encode,
    msgdef,
    seconds_from_stamp,
    stamp_from_seconds,
    type_of_key,
)
from nmpc_lbf.wire.codec import TYPESTORE, stamp_key
from nmpc_lbf.wire.keys import GLOBAL_TOPIC_TYPES, ROBOT_TOPIC_TYPES

ALL_TYPES = sorted(set(ROBOT_TOPIC_TYPES.values()) | set(GLOBAL_TOPIC_TYPES.values()))


def test_robot_keys_follow_the_ros2dds_bridge_mapping():
    keys = RobotKeys("tb3_1")
    assert keys.scan == "tb3_1/scan"
    assert keys.cmd_vel == "tb3_1/cmd_vel"
    assert keys.plan == "tb3_1/nmpc/plan"
    assert keys.agent_token == "tb3_1/agent"
    assert type_of_key("tb3_1/scan") == "sensor_msgs/msg/LaserScan"
    assert type_of_key("tb3_1/cmd_vel") == "geometry_msgs/msg/TwistStamped"
    assert type_of_key("clock") == "rosgraph_msgs/msg/Clock"
    assert type_of_key("world/events") == "nmpc_lbf_msgs/msg/WorldEvent"
    assert type_of_key("tb3_1/unknown") is None
    assert type_of_key("world/scan") is None


@pytest.mark.parametrize("bad", ["", "1robot", "tb3/1", "tb 3", "tb3-1"])
def test_invalid_robot_names_are_rejected(bad):
    with pytest.raises(ValueError, match="robot name"):
        RobotKeys(bad)


@pytest.mark.parametrize("typename", ALL_TYPES)
def test_every_contract_type_round_trips(typename):
    rng = np.random.default_rng(abs(hash(typename)) % 2**32)
    for _ in range(5):
        msg = random_message(typename, rng)
        data = encode(msg, typename)
        assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
        assert_messages_equal(msg, decode(data, typename))


def _plain(value):
    if hasattr(value, "__msgtype__"):
        return {k: _plain(getattr(value, k)) for k, _ in TYPESTORE.fielddefs[value.__msgtype__][1]}
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, bytes):
        return list(value)
    return value


def _plain_mcap(value):
    if hasattr(value, "__slots__") and not isinstance(value, (int, float, str, bytes)):
        return {k: _plain_mcap(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, (list, tuple)):
        return [_plain_mcap(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    return value


def _close(a, b):
    if isinstance(a, dict):
        return a.keys() <= b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6) or (math.isnan(a) and math.isnan(b))
    return a == b


@pytest.mark.parametrize("typename", ALL_TYPES)
def test_bytes_we_write_decode_with_mcap_ros2s_independent_decoder(typename):
    schema = Schema(id=1, name=typename, encoding="ros2msg", data=msgdef(typename).encode())
    decoder = DecoderFactory().decoder_for("cdr", schema)
    rng = np.random.default_rng(7)
    msg = random_message(typename, rng)
    theirs = _plain_mcap(decoder(encode(msg, typename)))
    ours = _plain(msg)
    assert _close(ours, theirs), f"{typename}: ours {str(ours)[:500]}\n theirs {str(theirs)[:500]}"


def test_a_laserscan_keeps_rep117_infinities():
    from nmpc_lbf.wire.codec import header, msg_class

    scan = msg_class("sensor_msgs/msg/LaserScan")(
        header=header(1.25, "tb3_1/base_scan"),
        angle_min=0.0,
        angle_max=6.2657,
        angle_increment=0.01745,
        time_increment=0.0,
        scan_time=0.05,
        range_min=0.12,
        range_max=3.5,
        ranges=np.array([1.0, np.inf, -np.inf], np.float32),
        intensities=np.array([], np.float32),
    )
    back = decode(encode(scan, "sensor_msgs/msg/LaserScan"), "sensor_msgs/msg/LaserScan")
    assert back.ranges[0] == 1.0 and back.ranges[1] == np.inf and back.ranges[2] == -np.inf
    assert seconds_from_stamp(back.header.stamp) == pytest.approx(1.25)


def test_stamps_are_exact_for_every_step_of_a_long_run():
    dt = 0.05
    keys = [stamp_key(stamp_from_seconds(k * dt)) for k in range(200_000)]
    assert keys == sorted(set(keys))  # distinct and increasing: commands match their step exactly
    assert stamp_key(stamp_from_seconds(3 * dt)) == 150_000_000
    with pytest.raises(ValueError):
        stamp_from_seconds(float("nan"))


def test_garbage_bytes_raise_instead_of_decoding():
    with pytest.raises(Exception):  # noqa: B017 - rosbags raises different types for different garbage
        decode(b"\x00\x01\x00\x00\xff", "geometry_msgs/msg/TwistStamped")


def test_warm_up_writes_every_agent_types_serializer_before_the_first_tick():
    """rosbags writes a type's serializer at its first encode (MarkerArray's took 47 ms, inside a
    control tick); the agent warms every type it sends or reads up front. A fresh interpreter, so
    that no other test has encoded them already."""
    import subprocess
    import sys

    script = (
        "from nmpc_lbf.wire.codec import TYPESTORE, warm_up\n"
        "from robot_agent.node import WIRE_TYPES\n"
        "assert not set(WIRE_TYPES) & set(TYPESTORE.cache), 'already built at import'\n"
        "warm_up(WIRE_TYPES)\n"
        "missing = set(WIRE_TYPES) - set(TYPESTORE.cache)\n"
        "assert not missing, missing\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
