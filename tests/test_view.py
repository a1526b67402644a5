"""`nmpc-lbf view`: a Foxglove WebSocket protocol client subscribes to every channel the viewer
advertises during a live run (router, world, one agent, viewer: real processes) and decodes a
message of each with a typestore built from the advertised schema alone; and the barrier heat
map's colours and costs say which side of h = 0 a cell is on."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest
from conftest import SCENARIOS

from nmpc_lbf.processes import free_port

websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("foxglove")

# foxglove-sdk 0.30 serves "foxglove.sdk.v1" (the same framing as the older "foxglove.websocket.v1"
# that earlier servers speak): offer both, as the Foxglove app does
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
ROBOT = "tb3_1"
EXPECTED = {
    f"/{ROBOT}/{s}"
    for s in (
        "scan",
        "odom",
        "ground_truth",
        "cmd_vel",
        "nmpc/plan",
        "nmpc/diagnostics",
        "nmpc/barrier",
        "nmpc/barrier_map",
        "nmpc/barrier_image",
    )
}
EXPECTED |= {"/tf", "/clock", "/world/markers", "/world/events"}


def schema_decoder(channel: dict):
    """A deserializer built only from what the viewer advertised (as a generic Foxglove client would)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    assert channel["encoding"] == "cdr" and channel["schemaEncoding"] == "ros2msg", channel
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(channel["schema"], channel["schemaName"]))
    return lambda data: store.deserialize_cdr(data, channel["schemaName"])


class FoxgloveClient:
    """Just enough of the protocol: advertise -> subscribe -> binary message data (opcode 1)."""

    def __init__(self, ws):
        self.ws = ws
        assert ws.subprotocol in SUBPROTOCOLS
        self.channels: dict[int, dict] = {}
        self.subscription_of: dict[int, int] = {}  # subscription id -> channel id
        self.decoded: dict[str, object] = {}  # topic -> first decoded message
        self.server_info = None
        self.times: list[int] = []

    def pump(self, timeout: float) -> None:
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return
        if isinstance(frame, str):
            message = json.loads(frame)
            if message["op"] == "serverInfo":
                self.server_info = message
            elif message["op"] == "advertise":
                subscriptions = []
                for channel in message["channels"]:
                    self.channels[channel["id"]] = dict(channel, decode=schema_decoder(channel))
                    sub_id = len(self.subscription_of) + 1
                    self.subscription_of[sub_id] = channel["id"]
                    subscriptions.append({"id": sub_id, "channelId": channel["id"]})
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            return
        if frame[0] == 0x01:  # message data: sub id u32, log time u64, payload
            sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
            channel = self.channels[self.subscription_of[sub_id]]
            if channel["topic"] not in self.decoded:
                self.decoded[channel["topic"]] = channel["decode"](bytes(frame[13:]))
        elif frame[0] == 0x02:  # time
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])

    def missing(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()} - set(self.decoded)


@pytest.mark.integration
def test_a_foxglove_client_decodes_every_channel_of_a_live_run(router, processes):
    port = free_port()
    processes.start("view", "view", "--connect", router, "--port", str(port), ready="view ready")
    with websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        client = FoxgloveClient(ws)
        processes.start(
            "agent",
            "agent",
            "--robot",
            ROBOT,
            "--goal",
            "0",
            "0",
            "--connect",
            router,
            ready="agent ready",
            timeout=120,
        )
        processes.start(
            "world",
            "world",
            str(SCENARIOS / "scenario1_static.toml"),
            "--connect",
            router,
            "--wait-agents",
            "60",
            "--duration",
            "8",
            ready="world ready",
        )
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and (not EXPECTED <= set(client.decoded) or client.missing()):
            client.pump(0.5)
    assert client.server_info is not None and "time" in client.server_info["capabilities"]
    topics = {c["topic"] for c in client.channels.values()}
    assert EXPECTED <= topics, f"not advertised: {EXPECTED - topics}\n{processes.log('view')}"
    assert not client.missing(), f"advertised but nothing decoded: {client.missing()}"

    d = client.decoded
    assert len(d[f"/{ROBOT}/scan"].ranges) == 360 and d[f"/{ROBOT}/scan"].header.frame_id == f"{ROBOT}/base_scan"
    assert d[f"/{ROBOT}/odom"].header.frame_id == f"{ROBOT}/odom"
    assert d[f"/{ROBOT}/nmpc/plan"].header.frame_id == f"{ROBOT}/odom", "the plan is re-framed with the prefix"
    assert np.isfinite(d[f"/{ROBOT}/nmpc/diagnostics"].solve_ms)
    frames = {(t.header.frame_id, t.child_frame_id) for t in d["/tf"].transforms}
    assert {
        ("map", f"{ROBOT}/odom"),
        (f"{ROBOT}/odom", f"{ROBOT}/base_footprint"),
        (f"{ROBOT}/base_footprint", f"{ROBOT}/base_scan"),
    } <= frames
    grid, image = d[f"/{ROBOT}/nmpc/barrier_map"], d[f"/{ROBOT}/nmpc/barrier_image"]
    assert grid.info.width * grid.info.height == len(grid.data) and grid.header.frame_id == f"{ROBOT}/odom"
    assert image.encoding == "rgb8" and len(image.data) == image.step * image.height
    assert {m.ns for m in d["/world/markers"].markers} >= {"obstacles", "goals"}
    assert client.times and max(client.times) > 0, "the server's time follows the simulation clock"


def test_barrier_costs_and_colours_follow_the_sign_of_h():
    from nmpc_lbf.view import heat_rgb, occupancy_from_h

    h = np.array([[-2.0, -0.5, 0.0, 0.5, 2.0]])
    assert occupancy_from_h(h, 1.0).tolist() == [[100, 75, 50, 25, 0]]
    rgb = heat_rgb(h, 1.0)[0].astype(int)
    assert rgb[0].tolist() == [255, 0, 0] and rgb[2].tolist() == [255, 255, 255] and rgb[4].tolist() == [0, 255, 0]
    assert rgb[1][0] == 255 and rgb[1][1] < 255 and rgb[3][1] == 255 and rgb[3][0] < 255


def test_barrier_grid_is_centred_on_the_robot_and_laid_out_like_an_occupancy_grid():
    from nmpc_lbf.view import barrier_grid
    from nmpc_lbf.wire.codec import header, msg_class

    # a linear "network" h = x - cx (one layer 2 -> 1: weights [1, 0], bias 0), offset = robot
    msg = msg_class("nmpc_lbf_msgs/msg/BarrierWeights")(
        header=header(1.0, "odom"),
        layer_sizes=np.array([2, 1], np.uint32),
        weights=np.array([1, 0, 0], np.float32),
        input_offset=np.array([0.5, -0.25]),
        input_scale=1.0,
        activation="tanh",
    )
    h, x0, y0, res = barrier_grid(msg, half_width=1.0, pixels=20)
    assert (x0, y0, res) == pytest.approx((-0.5, -1.25, 0.1))
    assert h[0, 0] == pytest.approx(-0.95) and h[0, -1] == pytest.approx(0.95)  # columns go along +x
    assert np.allclose(h[0], h[-1]), "rows differ in y only"


def test_the_shipped_layout_shows_what_the_viewer_serves():
    from conftest import REPO

    from nmpc_lbf.wire.codec import TYPESTORE
    from nmpc_lbf.wire.keys import type_of_key

    layout = json.loads((REPO / "deploy" / "foxglove" / "nmpc_lbf.json").read_text())
    panels = layout["configById"]
    assert any(k.startswith("3D!") for k in panels) and sum(k.startswith("Plot!") for k in panels) >= 2
    derived = ("nmpc/barrier_map", "nmpc/barrier_image")
    served = lambda topic: type_of_key(topic[1:]) is not None or topic.endswith(derived)  # noqa: E731
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert all(served(t) for t in three_d["topics"]) and "/world/markers" in three_d["topics"]
    for shown in ("nmpc/plan", "nmpc/local_path", "nmpc/subgoal", "nmpc/tracks"):
        assert f"/tb3_1/{shown}" in three_d["topics"], shown
    fields = {name for name, _ in TYPESTORE.fielddefs["nmpc_lbf_msgs/msg/NmpcDiagnostics"][1]}
    plotted = {p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]}
    assert {p.rpartition(".")[2] for p in plotted} == {"goal_distance_m", "solve_ms"} <= fields
    assert all(served(p.partition(".")[0]) for p in plotted)


@pytest.mark.integration
def test_a_replayed_recording_reaches_a_foxglove_client_through_the_viewer(router, processes, tmp_path):
    """`nmpc-lbf replay` republishes onto Zenoh, so the viewer needs nothing to show a recording."""
    from nmpc_log.synthetic import write_straight_past_circle

    path = tmp_path / "run.mcap"
    write_straight_past_circle(path)
    port = free_port()
    processes.start("view", "view", "--connect", router, "--port", str(port), ready="view ready")
    with websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        client = FoxgloveClient(ws)
        client.pump(1.0)
        processes.start("replay", "replay", str(path), "--connect", router, "--speed", "4", ready="replay ready")
        wanted = {f"/{ROBOT}/{s}" for s in ("odom", "ground_truth", "cmd_vel", "nmpc/diagnostics")} | {"/clock"}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not wanted <= set(client.decoded):
            client.pump(0.5)
    assert wanted <= set(client.decoded), f"decoded {sorted(client.decoded)}\n{processes.log('view')}"


def test_the_viewer_forwards_the_contract_and_a_bridged_robots_tf():
    from nmpc_lbf.view import Viewer, ViewSettings

    viewer = Viewer(ViewSettings(port=0, cmd_vel_type="twist"))
    try:
        assert viewer.type_of("tb3_1/scan") == "sensor_msgs/msg/LaserScan"
        assert viewer.type_of("tb3_1/cmd_vel") == "geometry_msgs/msg/Twist", "as configured"
        assert viewer.type_of("tb3_1/tf") == viewer.type_of("tb3_1/tf_static") == "tf2_msgs/msg/TFMessage"
        assert viewer.type_of("tb3_1/rosout") is None and viewer.type_of("@/admin") is None
    finally:
        viewer.close()


def test_the_viewer_serves_keys_under_its_prefix_by_the_contracts_topic_names():
    from types import SimpleNamespace

    import zenoh
    from nmpc_log import synthetic

    from nmpc_lbf.view import Viewer, ViewSettings
    from nmpc_lbf.wire.codec import encode

    class Payload(bytes):
        def to_bytes(self) -> bytes:
            return bytes(self)

    viewer = Viewer(ViewSettings(port=0, key_prefix="fleet"))
    try:
        scan = Payload(encode(synthetic.laser_scan(1.0, np.full(360, 2.0)), "sensor_msgs/msg/LaserScan"))
        viewer.on_sample(SimpleNamespace(kind=zenoh.SampleKind.PUT, key_expr="fleet/tb3_1/scan", payload=scan))
        assert set(viewer.channels) == {"/tb3_1/scan"} and viewer.forwarded == 1, "the layout's topic names"
    finally:
        viewer.close()
