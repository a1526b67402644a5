"""ROS 2 interop: cmd_vel as geometry_msgs/msg/Twist (a TurtleBot3 base on Humble) end to end, and
the run's rosbag2 folder read back by rosbags' bag reader, every topic, every message."""

from __future__ import annotations

import subprocess

import pytest
import yaml
from nmpc_log.mcap_io import iter_messages, list_channels

from nmpc_lbf.processes import free_port, nmpc_lbf_command
from nmpc_lbf.wire.codec import decode, encode, header, msg_class
from world_server.server import parse_command

TWIST, TWIST_STAMPED = "geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"

ONE_ROBOT = """
[world]
name = "twist_base"
bounds = [-1.5, -1.5, 1.5, 1.5]
dt = 0.05
duration = 40.0
mode = "lockstep"

[[robots]]
name = "tb3_1"
start = [-0.4, 0.0, 0.0]
goal = [0.4, 0.0]
"""


def twist(v: float, w: float):
    vec = msg_class("geometry_msgs/msg/Vector3")
    return msg_class(TWIST)(linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w))


def test_the_world_takes_the_configured_cmd_vel_type_and_only_that():
    plain = encode(twist(0.1, -0.5), TWIST)
    stamped = encode(
        msg_class(TWIST_STAMPED)(header=header(1.25, "tb3_1/base_footprint"), twist=twist(0.1, -0.5)), TWIST_STAMPED
    )
    command = parse_command(plain, TWIST)
    assert (command.v, command.w, command.stamp) == (0.1, -0.5, None), "a Twist has no stamp"
    assert parse_command(stamped, TWIST_STAMPED).stamp == 1_250_000_000
    for payload, typename in ((stamped, TWIST), (plain, TWIST_STAMPED)):
        with pytest.raises(Exception):  # noqa: B017 - whatever the CDR decoder raises on the wrong type
            parse_command(payload, typename)
    with pytest.raises(ValueError):
        parse_command(encode(twist(float("nan"), 0.0), TWIST), TWIST)


@pytest.mark.integration
def test_a_lockstep_run_with_twist_reaches_its_goal_and_its_rosbag2_folder_reads_back(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    scenario = tmp_path / "twist_base.toml"
    scenario.write_text(ONE_ROBOT)
    out = tmp_path / "out"
    args = ["--out", str(out), "--quiet", "--cmd-vel-type", "twist", "--view", "--view-port", str(free_port())]
    done = subprocess.run(nmpc_lbf_command("run", str(scenario), *args), capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "view ready" in (out / "logs" / "view.log").read_text(), "run --view started the viewer"

    mcap = out / "run.mcap"
    assert list_channels(mcap)["tb3_1/cmd_vel"] == TWIST
    commands = [decode(m.data, m.typename) for m in iter_messages(mcap, keys=["tb3_1/cmd_vel"])]
    assert len(commands) > 10 and max(c.linear.x for c in commands) > 0.05, "the robot was driven by Twists"

    bag = out / "rosbag2"
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == "mcap"
    assert all((bag / f).is_file() and f.endswith(".mcap") for f in metadata["relative_file_paths"])
    expected = {t["topic_metadata"]["name"]: t["message_count"] for t in metadata["topics_with_message_count"]}
    assert {"/tb3_1/scan", "/tb3_1/odom", "/tb3_1/cmd_vel", "/tb3_1/nmpc/diagnostics", "/tf", "/clock"} <= set(expected)

    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types["/tb3_1/cmd_vel"] == TWIST
    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for connection, _t, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    assert counts == expected, "every message of every topic decodes from the bag folder"


# ---- a key prefix (a zenoh-bridge-ros2dds namespace) ------------------------------------------------


def test_keys_under_a_prefix_split_back_to_the_contract():
    from nmpc_lbf.wire.keys import GlobalKeys, RobotKeys, key_prefix, robot_of_key, split_key, type_of_key

    keys = RobotKeys("tb3_1", "fleet")
    assert keys.scan == "fleet/tb3_1/scan" and keys.plan == "fleet/tb3_1/nmpc/plan"
    assert keys.agent_token == "fleet/tb3_1/agent"
    wire = GlobalKeys("fleet/site_a")
    assert (wire.clock, wire.world_server_token, wire.robots("cmd_vel")) == (
        "fleet/site_a/clock",
        "fleet/site_a/world/server",
        "fleet/site_a/*/cmd_vel",
    )
    assert RobotKeys("tb3_1").scan == "tb3_1/scan" and GlobalKeys().clock == "clock", "no prefix: the contract's keys"
    assert split_key("fleet/site_a/tb3_1/nmpc/plan") == ("fleet/site_a", "tb3_1/nmpc/plan")
    assert split_key("tb3_1/scan") == ("", "tb3_1/scan")
    assert split_key("fleet/world/events") == ("fleet", "world/events")
    assert type_of_key("fleet/tb3_1/odom") == "nav_msgs/msg/Odometry" and robot_of_key("fleet/tb3_1/odom") == "tb3_1"
    assert type_of_key("fleet/world/scan") is None and type_of_key("fleet/tb3_1/unknown") is None
    assert key_prefix("/fleet/") == "fleet" and key_prefix(None) == ""
    for bad in ("9fleet", "a//b", "a b", "a/*"):
        with pytest.raises(ValueError):
            key_prefix(bad)


def test_access_rules_under_a_prefix_name_only_keys_under_it():
    from nmpc_lbf.secure import identities, rules_for

    for name in identities(["tb3_1"]):
        for r in rules_for(name, "fleet"):
            if not r["id"].endswith("/learn_subscriptions"):  # routing: which subscriptions exist
                assert all(k.startswith("fleet/") for k in r["key_exprs"]), r
        assert rules_for(name) == rules_for(name, ""), "no prefix: the rules as before"
    robot = {r["id"]: r["key_exprs"] for r in rules_for("tb3_1", "fleet")}
    read = {f"fleet/tb3_1/{k}" for k in ("scan", "odom", "goal_pose")} | {"fleet/clock"}
    assert set(robot["tb3_1/subscribe"]) == read
    assert robot["tb3_1/publish"] == ["fleet/tb3_1/cmd_vel", "fleet/tb3_1/nmpc/**"]


@pytest.mark.integration
def test_a_run_under_a_key_prefix_passes_access_control_and_records_prefixed_topics_and_rep105_frames(tmp_path):
    scenario = tmp_path / "prefixed.toml"
    scenario.write_text(ONE_ROBOT)
    out = tmp_path / "out"
    args = ["--out", str(out), "--quiet", "--key-prefix", "fleet", "--view", "--view-port", str(free_port())]
    args += ["--size-limit", "nmpc/barrier=1024"]  # every process gets it: the recorder drops the barrier
    done = subprocess.run(nmpc_lbf_command("run", str(scenario), *args), capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr  # with access control: the rules name prefixed keys
    assert "SUCCESS" in done.stdout, "the report read the prefixed recording"

    mcap = out / "run.mcap"
    channels = list_channels(mcap)
    assert all(key.startswith("fleet/") for key in channels), sorted(channels)
    robot = "fleet/tb3_1/"
    wanted = {robot + s for s in ("scan", "odom", "cmd_vel", "ground_truth", "nmpc/plan", "nmpc/diagnostics")}
    assert wanted | {"fleet/clock", "fleet/tf", "fleet/world/events", "fleet/world/markers"} <= set(channels)

    frames: dict[str, set] = {}
    for m in iter_messages(mcap, keys=[k for k in channels if k.startswith(robot)]):
        msg = decode(m.data, m.typename)
        ids = {msg.header.frame_id} | {p.header.frame_id for p in getattr(msg, "poses", [])}
        frames.setdefault(m.key[len(robot) :], set()).update(ids)
    agent_keys = [k for k in frames if k.startswith("nmpc/")]
    assert {"nmpc/plan", "nmpc/diagnostics"} <= set(agent_keys) and "nmpc/barrier" not in agent_keys
    recorder_log = (out / "logs" / "recorder.log").read_text()
    assert "nmpc/barrier: dropped" in recorder_log and "1024-byte size limit" in recorder_log, recorder_log[-2000:]
    for key in agent_keys:
        assert frames[key] == {"tb3_1/odom"}, f"{key}: {frames[key]} (REP 105 with the robot's prefix)"
    assert frames["odom"] == {"tb3_1/odom"} and frames["scan"] == {"tb3_1/base_scan"}
    assert frames["cmd_vel"] == {"tb3_1/base_footprint"}
    events = [decode(m.data, m.typename) for m in iter_messages(mcap, keys=["fleet/world/events"])]
    assert {"agent_up", "run_finished"} <= {e.kind for e in events}, "the recorder's own agent_up is prefixed too"
    view_log = (out / "logs" / "view.log").read_text()
    forwarded = int(view_log.rsplit("after forwarding ", 1)[1].split()[0])
    assert forwarded > 100, view_log[-2000:]
