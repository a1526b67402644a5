"""The recorder: a live burst of every wire type through a real router, read back by two independent readers."""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from nmpc_log.mcap_io import OFFERED_QOS_PROFILES, RAW_ENCODING, header_stamp_ns, iter_messages
from nmpc_log.synthetic import default_message
from rosbags.highlevel import AnyReader

from nmpc_lbf.processes import stop
from nmpc_lbf.wire import encode, open_session
from nmpc_lbf.wire.codec import header
from nmpc_lbf.wire.keys import GLOBAL_TOPIC_TYPES, ROBOT_TOPIC_TYPES, RobotKeys, type_of_key

pytestmark = pytest.mark.integration

ROBOTS = ("tb3_1", "tb3_2")
OUTSIDE_KEY = "probe/not/in/the/contract"
JUNK_KEY, JUNK = "tb3_2/goal_pose", b"\xffnot CDR at all"
PER_KEY = 12


def contract_keys() -> dict[str, str]:
    keys = dict(GLOBAL_TOPIC_TYPES)
    for robot in ROBOTS:
        for suffix, typename in ROBOT_TOPIC_TYPES.items():
            keys[f"{robot}/{suffix}"] = typename
    return keys


def stamped(typename: str, t: float):
    """A default message of `typename` whose header (or clock) stamp is t."""
    msg = default_message(typename)
    if hasattr(msg, "header"):
        msg.header = header(t, "map")
    elif hasattr(msg, "clock"):
        msg.clock = header(t).stamp
    return msg


def publish_burst(endpoint: str) -> Counter:
    """PER_KEY messages on every contract key of two robots, raw bytes on a key outside it, and an
    agent liveliness token that appears and goes. Returns the counts published per key."""
    sent = Counter()
    with open_session(endpoint) as session:
        token = session.liveliness().declare_token(RobotKeys("tb3_1").agent_token)
        publishers = {key: session.declare_publisher(key) for key in contract_keys()}
        raw = session.declare_publisher(OUTSIDE_KEY)
        time.sleep(0.3)
        for i in range(PER_KEY):
            for key, typename in contract_keys().items():
                publishers[key].put(encode(stamped(typename, 1.0 + 0.05 * i), typename))
                sent[key] += 1
            raw.put(b"\x00raw bytes %d" % i)
            sent[OUTSIDE_KEY] += 1
            time.sleep(0.01)
        publishers[JUNK_KEY].put(JUNK)  # bytes on a contract key that are not CDR: kept, apart
        sent[JUNK_KEY] += 1
        time.sleep(0.3)
        token.undeclare()
        time.sleep(0.5)
    return sent


@pytest.fixture
def recording(router, processes, tmp_path) -> tuple[Path, Counter, str]:
    out = tmp_path / "run.mcap"
    proc = processes.start("recorder", "record", "--out", str(out), "--connect", router, ready="recorder ready")
    sent = publish_burst(router)
    assert stop(proc) == 0, processes.log("recorder")
    return out, sent, processes.log("recorder")


def test_every_message_deserializes_with_rosbags_and_counts_match(recording):
    path, sent, log = recording
    got = Counter()
    with AnyReader([path]) as reader:
        for connection in reader.connections:
            if connection.msgtype != "__schemaless__":
                assert connection.ext.offered_qos_profiles, connection.topic
        for connection, _t, raw in reader.messages():
            key = connection.topic[1:]
            got[key] += 1
            if key == OUTSIDE_KEY:
                assert raw.startswith(b"\x00raw bytes") and connection.msgtype == "__schemaless__"
            elif connection.msgtype == "__schemaless__":
                assert (key, raw) == (JUNK_KEY, JUNK)
            else:
                assert connection.msgtype == type_of_key(key)
                msg = reader.deserialize(raw, connection.msgtype)
                assert msg.__msgtype__ == connection.msgtype
    events = got.pop("world/events")
    assert events == sent["world/events"] + 2  # + agent_up and agent_down of tb3_1
    sent.pop("world/events")
    assert got == sent
    assert "total" in log and "tb3_1/scan" in log


def test_mcap_ros2_decodes_every_typed_message_and_the_outside_key_is_schemaless(recording):
    path, sent, _log = recording
    decoded = Counter()
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        channels = {ch.topic: ch for ch in summary.channels.values() if ch.schema_id or ch.topic != "/" + JUNK_KEY}
        junk = [ch for ch in summary.channels.values() if ch.topic == "/" + JUNK_KEY and not ch.schema_id]
        assert len(junk) == 1 and junk[0].message_encoding == RAW_ENCODING
        outside = channels["/" + OUTSIDE_KEY]
        assert outside.schema_id == 0 and outside.message_encoding == RAW_ENCODING
        for topic, channel in channels.items():
            if channel.schema_id:
                schema = summary.schemas[channel.schema_id]
                assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
                assert schema.name == type_of_key(topic[1:])
                assert channel.metadata["offered_qos_profiles"] == OFFERED_QOS_PROFILES
        assert len({s.name for s in summary.schemas.values()}) == len(summary.schemas)  # one schema per type
        factory, decoders = DecoderFactory(), {}
        for schema, channel, message in reader.iter_messages():
            if not channel.schema_id:
                continue
            if channel.id not in decoders:
                decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
            ros_msg = decoders[channel.id](message.data)
            decoded[channel.topic[1:]] += 1
            stamp = header_stamp_ns(message.data, type_of_key(channel.topic[1:]))
            if stamp is not None:
                assert message.publish_time == stamp
            if channel.topic == "/world/events" and ros_msg.kind in ("agent_up", "agent_down"):
                assert ros_msg.robot == "tb3_1"
    assert decoded["tb3_1/scan"] == sent["tb3_1/scan"] == PER_KEY
    assert decoded[JUNK_KEY] == PER_KEY  # the junk message is not on the typed channel
    assert sum(decoded.values()) == sum(sent.values()) - sent[OUTSIDE_KEY] - 1 + 2


def test_own_reader_sees_the_same_messages_in_log_time_order(recording):
    path, sent, _log = recording
    messages = list(iter_messages(path))
    assert [m.log_time for m in messages] == sorted(m.log_time for m in messages)
    counts = Counter(m.key for m in messages)
    assert counts[OUTSIDE_KEY] == sent[OUTSIDE_KEY]
    assert counts["tb3_2/nmpc/barrier"] == sent["tb3_2/nmpc/barrier"]
    kinds = [m for m in messages if m.key == "world/events"]
    assert len(kinds) == sent["world/events"] + 2


def test_logging_is_still_the_standard_library():
    import nmpc_log.recorder  # noqa: F401

    assert callable(logging.getLogger)
    assert "site-packages" not in logging.__file__ and "nmpc_log" not in logging.__file__


def test_sigint_finishes_the_file_and_tokens_already_up_are_recorded(router, processes, tmp_path):
    import signal

    out = tmp_path / "early.mcap"
    with open_session(router) as session:
        token = session.liveliness().declare_token(RobotKeys("tb3_9").agent_token)
        time.sleep(0.3)
        proc = processes.start("recorder", "record", "--out", str(out), "--connect", router, ready="recorder ready")
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0, processes.log("recorder")
        token.undeclare()
    with open(out, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None  # finished: summary and index written
        events = [m.kind + " " + m.robot for _, _, _, m in reader.iter_decoded_messages(topics=["/world/events"])]
    assert events == ["agent_up tb3_9"]
