"""Three hosts in network namespaces, over mTLS with access control (deploy/zenoh/MULTI_HOST.md).

The router in one namespace, the world and the recorder in a second, the agents in a third; each
of the two links is a veth pair to the router's namespace, and each process connects with its
own certificate from `nmpc-lbf secure init`. Mid-run the link to the agents' namespace is cut for
3 s: their robots stop (the lockstep world steps past the missing commands with (0, 0)), then
resume, and the run completes. Every process is stopped by PID and every namespace deleted in
finally, even when the test fails. Needs root (ip netns); skipped otherwise.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time

import numpy as np
import pytest
from conftest import REPO
from nmpc_log.mcap_io import iter_messages
from test_mission import EVENT, ODOMETRY, TWIST, read_mcap

from nmpc_lbf.processes import free_port, nmpc_lbf_command, spawn, wait_for_line
from nmpc_lbf.secure import secure_init

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"
ROBOTS = {"tb3_1": ("1.0", "0.5"), "tb3_2": ("1.0", "-0.5")}
CUT = 3.0  # s the agents' link is down
CUT_MARGIN = 0.3  # s after the last command before the cut: the step it answered may still move the robot

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2"),
]


def receive_times(path, key: str) -> list[int]:
    """Receive times (ns, wall clock) of the messages on `key`, in log-time order."""
    return [m.log_time for m in iter_messages(path, keys=[key])]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


class Hosts:
    """Namespaces router, sim and agents; sim and agents each linked to router by a veth pair."""

    def __init__(self):
        tag = f"{os.getpid() % 10000:04d}"
        self.ns = {name: f"nmpc{tag}{name[0]}" for name in ("router", "sim", "agents")}
        octet = 20 + os.getpid() % 200
        self.router_addr = {"sim": f"10.{octet}.1.1", "agents": f"10.{octet}.2.1"}
        self.links = {}  # host -> the veth end inside the router's namespace
        self.created: list[str] = []

    def up(self) -> None:
        for ns in self.ns.values():
            ip("netns", "add", ns)
            self.created.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for host in ("sim", "agents"):
            near, far = f"{self.ns['router']}{host[0]}", f"{self.ns[host]}r"
            ip(
                "link",
                "add",
                near,
                "netns",
                self.ns["router"],
                "type",
                "veth",
                "peer",
                "name",
                far,
                "netns",
                self.ns[host],
            )
            subnet = self.router_addr[host].rsplit(".", 1)[0]
            ip("-n", self.ns["router"], "addr", "add", f"{subnet}.1/24", "dev", near)
            ip("-n", self.ns[host], "addr", "add", f"{subnet}.2/24", "dev", far)
            ip("-n", self.ns["router"], "link", "set", near, "up")
            ip("-n", self.ns[host], "link", "set", far, "up")
            self.links[host] = near

    def set_link(self, host: str, state: str) -> None:
        ip("-n", self.ns["router"], "link", "set", self.links[host], state)

    def down(self) -> None:
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self.created.clear()


@pytest.fixture
def hosts():
    h = Hosts()
    try:
        h.up()
        yield h
    finally:
        h.down()
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert not any(ns in left for ns in h.ns.values()), f"namespaces left behind: {left}"


def test_three_hosts_over_mtls_survive_a_cut_link_to_the_agents(processes, hosts, tmp_path):
    port = free_port()
    deployment = secure_init(
        list(ROBOTS),
        tmp_path / "secrets",
        endpoint=f"tls/{hosts.router_addr['sim']}:{port}",
        router_hosts=[hosts.router_addr["agents"]],
    )
    agents_endpoint = f"tls/{hosts.router_addr['agents']}:{port}"

    def start(host: str, name: str, *args: str, ready: str, timeout: float = 60.0):
        log = processes.log_dir / f"{name}.log"
        proc = spawn(["ip", "netns", "exec", hosts.ns[host], *nmpc_lbf_command(*args)], log)
        processes.procs.append(proc)
        assert wait_for_line(log, ready, timeout, proc), f"{name} did not say {ready!r}:\n{processes.log(name)}"
        return proc

    identity = lambda name: ("--config", str(deployment.clients[name]))
    start(
        "router",
        "router",
        "router",
        "--config",
        str(deployment.router),
        "--listen",
        f"tls/0.0.0.0:{port}",
        ready="router ready",
    )
    assert "mTLS" in processes.log("router")
    mcap = tmp_path / "run.mcap"
    recorder = start("sim", "recorder", "record", "--out", str(mcap), *identity("recorder"), ready="recorder ready")
    for robot, goal in ROBOTS.items():
        start(
            "agents",
            robot,
            "agent",
            "--robot",
            robot,
            "--goal",
            *goal,
            *identity(robot),
            "--connect",
            agents_endpoint,
            ready="agent ready",
            timeout=180,
        )
    world = start(
        "sim", "world", "world", str(SCENARIO), *identity("world"), "--step-timeout", "0.5", ready="world ready"
    )
    wait_for_line(processes.log_dir / "world.log", "t=5.0 s", 120, world)
    cut_from = time.time_ns()
    hosts.set_link("agents", "down")
    try:
        time.sleep(CUT)
    finally:
        hosts.set_link("agents", "up")
        cut_to = time.time_ns()
    assert world.wait(240) == 0, processes.log("world")
    recorder.send_signal(2)
    recorder.wait(30)

    topics = {
        "world/events": EVENT,
        **{f"{r}/ground_truth": ODOMETRY for r in ROBOTS},
        **{f"{r}/cmd_vel": TWIST for r in ROBOTS},
    }
    run = read_mcap(mcap, topics)
    assert [e.detail for e in run["world/events"] if e.kind == "run_finished"] == ["all_reached"]
    assert "collision" not in [e.kind for e in run["world/events"]]
    # Judged by receive time (wall clock) at the recorder, on the sim host: commands the agents
    # send for scans that reach them late, after the link is up again, carry the old stamps, so
    # stamps cannot tell which steps the world stepped without them. The cut is the longest gap
    # between two commands received (a command already in the router when the link went down may
    # still arrive a little later on a loaded machine).
    for robot in ROBOTS:
        commands = np.array(receive_times(mcap, f"{robot}/cmd_vel"))
        gaps = np.diff(commands)
        longest = int(np.argmax(gaps))
        start, end = commands[longest], commands[longest + 1]
        assert gaps[longest] >= (CUT - 1.0) * 1e9, f"{robot}: no gap of commands as long as the cut"
        assert start <= cut_to and end >= cut_from, f"{robot}: the longest gap of commands is not the cut"
        during = [
            (m.pose.pose.position.x, m.pose.pose.position.y)
            for m, t in zip(run[f"{robot}/ground_truth"], receive_times(mcap, f"{robot}/ground_truth"))
            if start + int(CUT_MARGIN * 1e9) <= t <= end
        ]
        assert len(during) >= 3, f"{robot}: the world stepped {len(during)} times without its commands"
        moved = math.dist(during[0], during[-1])
        print(f"\n{robot}: link cut {CUT:.0f} s wall -> {len(during)} steps without its commands, moved {moved:.4f} m")
        assert moved < 0.02, f"{robot} moved {moved:.3f} m while its agent was cut off"
