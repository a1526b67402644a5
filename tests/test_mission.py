"""The mission end to end, real processes over 127.0.0.1, every result read back from the MCAP.

1. `nmpc-lbf run` on a 2-robot lockstep scenario: every robot ends within e_ref of its goal, no
   collision, no NaN command (from the recording, not from the launcher's table).
2. One agent killed with SIGKILL mid-run: its robot stops (its ground truth stops moving) while
   the other still reaches its goal; the agent restarted then resumes and reaches its goal.
"""

from __future__ import annotations

import math
import queue
import signal
import subprocess
import time
import tomllib

import numpy as np
import pytest
import tomli_w
from conftest import REPO
from mcap.reader import make_reader
from polling import wait_until

from nmpc_lbf.processes import nmpc_lbf_command
from nmpc_lbf.wire.codec import decode, seconds_from_stamp
from nmpc_lbf.wire.session import open_session

SCENARIO = REPO / "tests" / "data" / "two_robots.toml"
E_REF = 0.1
ODOMETRY, TWIST, EVENT = "nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped", "nmpc_lbf_msgs/msg/WorldEvent"

pytestmark = pytest.mark.integration


def goals() -> dict[str, tuple[float, float]]:
    data = tomllib.loads(SCENARIO.read_text())
    return {r["name"]: tuple(r["goal"][:2]) for r in data["robots"]}


def read_mcap(path, topics: dict[str, str]) -> dict[str, list]:
    """key -> decoded messages in log-time order, for the keys given with their types."""
    out = {key: [] for key in topics}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None, f"{path} has no summary: the recorder did not finish it"
        for _, channel, message in reader.iter_messages(topics=["/" + k for k in topics], log_time_order=True):
            key = channel.topic[1:]
            out[key].append(decode(message.data, topics[key]))
    return out


def pose(msg) -> tuple[float, float]:
    return msg.pose.pose.position.x, msg.pose.pose.position.y


def assert_commands_finite(commands) -> None:
    assert commands, "no command was recorded"
    for cmd in commands:
        values = (cmd.twist.linear.x, cmd.twist.linear.y, cmd.twist.angular.z)
        assert all(math.isfinite(v) for v in values), f"NaN command at {seconds_from_stamp(cmd.header.stamp)}"


def test_run_reaches_every_goal_without_collision_checked_from_the_mcap(tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(
        [*nmpc_lbf_command("run", str(SCENARIO), "--out", str(out), "--quiet")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, f"run exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    assert (out / "summary.json").is_file() and list((out / "plots").glob("*.png"))
    for name in ("router", "recorder", "world", "tb3_1", "tb3_2"):
        assert (out / "logs" / f"{name}.log").is_file()

    topics = {"world/events": EVENT}
    for robot in goals():
        topics[f"{robot}/ground_truth"] = ODOMETRY
        topics[f"{robot}/cmd_vel"] = TWIST
    run = read_mcap(out / "run.mcap", topics)
    kinds = [e.kind for e in run["world/events"]]
    assert "collision" not in kinds
    assert [e.detail for e in run["world/events"] if e.kind == "run_finished"] == ["all_reached"]
    for robot, goal in goals().items():
        x, y = pose(run[f"{robot}/ground_truth"][-1])
        assert math.hypot(x - goal[0], y - goal[1]) <= E_REF, f"{robot} ended at ({x:.3f}, {y:.3f}), goal {goal}"
        assert_commands_finite(run[f"{robot}/cmd_vel"])
        assert_nothing_lost(run[f"{robot}/ground_truth"], run[f"{robot}/cmd_vel"], robot)
    assert "step timeout" not in (out / "logs" / "world.log").read_text()


def assert_nothing_lost(ground_truth, commands, robot: str, dt: float = 0.05) -> None:
    """Every simulation step is in the recording, and every step but the final one has its command."""
    steps = [round(seconds_from_stamp(m.header.stamp) / dt) for m in ground_truth]
    assert steps == list(range(steps[0], steps[-1] + 1)), f"{robot}: steps missing from the recording"
    answered = {round(seconds_from_stamp(c.header.stamp) / dt) for c in commands}
    unanswered = sorted(set(steps) - answered - {steps[-1]})
    assert not unanswered, f"{robot}: no command recorded for steps {unanswered[:10]}"


class GroundTruth:
    """The latest ground-truth pose and events, watched live (only to time the kill and restart)."""

    def __init__(self, session):
        self.x = {}
        self.events = queue.Queue()
        self.subs = [
            session.declare_subscriber("*/ground_truth", self._on_pose),
            session.declare_subscriber("world/events", lambda s: self.events.put(decode(s.payload.to_bytes(), EVENT))),
        ]

    def _on_pose(self, sample):
        self.x[str(sample.key_expr).split("/")[0]] = pose(decode(sample.payload.to_bytes(), ODOMETRY))

    def wait_moved(self, robot, start_x, distance, timeout=180.0):
        wait_until(
            lambda: self.x.get(robot, (start_x, 0))[0] >= start_x + distance, timeout, f"{robot} to move {distance} m"
        )

    def wait_event(self, kind, robot="", timeout=240.0):
        deadline = time.monotonic() + timeout
        while True:
            event = self.events.get(timeout=max(0.01, deadline - time.monotonic()))
            if event.kind == kind and (not robot or event.robot == robot):
                return event


def test_killed_agent_stops_its_robot_the_other_reaches_and_a_restarted_agent_resumes(processes, router, tmp_path):
    mcap = tmp_path / "run.mcap"
    g = goals()
    # Lockstep waits only for live agents: once tb3_2 has reached and answers at once, simulated time
    # runs far ahead of the wall clock while tb3_1's agent restarts (a few seconds: torch, two NLPs,
    # the start-up hold). A long duration leaves the restarted robot its drive to the goal.
    scenario = tmp_path / "two_robots_long.toml"
    data = tomllib.loads(SCENARIO.read_text())
    data["world"]["duration"] = 400.0
    scenario.write_text(tomli_w.dumps(data))
    agent = lambda robot: ("agent", "--robot", robot, "--goal", *map(str, g[robot]), "--connect", router)
    with open_session(router) as session:
        watch = GroundTruth(session)
        recorder = processes.start(
            "recorder", "record", "--out", str(mcap), "--connect", router, ready="recorder ready"
        )
        victim = processes.start("tb3_1", *agent("tb3_1"), ready="agent ready", timeout=120)
        processes.start("tb3_2", *agent("tb3_2"), ready="agent ready", timeout=120)
        world = processes.start(
            "world", "world", str(scenario), "--connect", router, "--wait-agents", "60", ready="world ready"
        )
        watch.wait_moved("tb3_1", -1.0, 0.4)
        victim.send_signal(signal.SIGKILL)
        victim.wait(5)
        watch.wait_event("agent_down", "tb3_1", timeout=30)
        watch.wait_event("goal_reached", "tb3_2")
        processes.start("tb3_1_restarted", *agent("tb3_1"), ready="agent ready", timeout=120)
        finished = watch.wait_event("run_finished")
        assert finished.detail == "all_reached"
        assert world.wait(15) == 0  # after run_finished it publishes the final state, then exits
    recorder.send_signal(signal.SIGINT)
    recorder.wait(15)

    run = read_mcap(
        mcap,
        {
            "world/events": EVENT,
            "tb3_1/ground_truth": ODOMETRY,
            "tb3_2/ground_truth": ODOMETRY,
            "tb3_1/cmd_vel": TWIST,
            "tb3_2/cmd_vel": TWIST,
        },
    )
    events = run["world/events"]
    assert "collision" not in [e.kind for e in events]
    t_down = min(seconds_from_stamp(e.header.stamp) for e in events if e.kind == "agent_down" and e.robot == "tb3_1")
    t_up_again = max(seconds_from_stamp(e.header.stamp) for e in events if e.kind == "agent_up" and e.robot == "tb3_1")
    t_reached_2 = [
        seconds_from_stamp(e.header.stamp) for e in events if e.kind == "goal_reached" and e.robot == "tb3_2"
    ]
    t_reached_1 = [
        seconds_from_stamp(e.header.stamp) for e in events if e.kind == "goal_reached" and e.robot == "tb3_1"
    ]
    assert t_reached_2 and t_reached_2[0] < t_up_again, "tb3_2 reached its goal while tb3_1 had no agent"
    assert t_reached_1 and t_reached_1[0] > t_up_again, "tb3_1 reached its goal after its agent came back"

    # while its agent was down (one step of grace for the command in flight), tb3_1 did not move
    track = [(seconds_from_stamp(m.header.stamp), *pose(m)) for m in run["tb3_1/ground_truth"]]
    held = np.array([(x, y) for t, x, y in track if t_down + 0.1 <= t <= t_up_again])
    assert len(held) > 20, "too few ground-truth samples while the agent was down"
    assert np.ptp(held, axis=0).max() < 1e-6, f"tb3_1 moved {np.ptp(held, axis=0)} m without its agent"
    # the robot was really on its way when killed, and really at its goal at the end
    assert held[0][0] > -1.0 + 0.3
    x, y = track[-1][1:]
    assert math.hypot(x - g["tb3_1"][0], y - g["tb3_1"][1]) <= E_REF
    for robot in g:
        assert_commands_finite(run[f"{robot}/cmd_vel"])
