"""The barrier learner in a process of its own (robot_agent.learner_process): the same barrier at
every step as the in-line learner, bit for bit; errors come back; the child never outlives the agent."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import psutil
import pytest
import torch
from polling import wait_until

from benchmarks.controller import generate_sequence
from robot_agent.barrier import BarrierSettings
from robot_agent.barrier_source import LearnedBarrier
from robot_agent.controller import Controller
from robot_agent.learner_process import LearnerProcess
from robot_agent.observation import Pose, Scan
from robot_agent.sampling import SamplingSettings
from robot_agent.settings import ControllerSettings

torch.set_num_threads(1)


@pytest.mark.parametrize(("scan_period", "steps"), [(0.05, 90), (0.2, 200)])  # start-up is longer at 5 Hz
def test_every_step_solves_with_the_in_line_learners_barrier_and_sends_its_command(scan_period, steps):
    sequence = generate_sequence(steps, scan_period=scan_period)
    in_line = Controller(ControllerSettings(), sequence.goal)
    apart = Controller(ControllerSettings(), sequence.goal, learner_process=True)
    try:
        assert apart.learner is None and apart.barrier_source.process is not None
        moved = 0
        for scan, pose in zip(sequence.scans, sequence.poses):
            results = [c.step(scan, pose, t=pose.stamp) for c in (in_line, apart)]
            assert results[0].command == results[1].command
            a, b = results[0].diagnostics, results[1].diagnostics
            assert (a.phase, a.barrier_trusted, a.barrier_age_s, a.false_safe_rate) == (
                b.phase,
                b.barrier_trusted,
                b.barrier_age_s,
                b.false_safe_rate,
            )
            for c in (in_line, apart):
                c.learn()
            np.testing.assert_array_equal(apart.barrier_source.params, in_line.barrier_source.params)
            assert apart.barrier_snapshot().stamp == in_line.barrier_snapshot().stamp
            moved += results[0].command != (0.0, 0.0)
            assert apart.barrier_source.take_process_cpu_ms() >= 0.0
        assert in_line.updates == apart.updates > 10
        assert moved > 20, "the sequence never left start-up: nothing compared but holds"
    finally:
        in_line.close()
        apart.close()


def test_without_waiting_a_late_update_is_taken_at_a_later_call_and_a_newer_scan_is_learned_after_it():
    """learner_waits off (realtime): learn() does not block on the learner; the barrier is the one of
    every update taken, in order, as the in-line learner's after the same scans."""
    sequence = generate_sequence(40, scan_period=0.2)
    scans = [(scan, pose) for scan, pose in zip(sequence.scans, sequence.poses)][::4][:3]
    settings = ControllerSettings()
    in_line, apart = LearnedBarrier(settings), LearnedBarrier(settings, learner_process=True)
    try:
        (s1, p1), (s2, p2), (s3, p3) = scans
        assert not apart.learn(s1, p1, wait=False), "an update of tens of ms was in at once"
        wait_until(apart.process.done, timeout=30.0)
        assert apart.learn(s1, p1, wait=False)
        in_line.learn(s1, p1)
        np.testing.assert_array_equal(apart.params, in_line.params)
        apart.begin(s2, p2)  # s2 still in the learner when s3 comes: s3 waits for it, then runs
        assert apart.learn(s3, p3, wait=True)
        for scan, pose in ((s2, p2), (s3, p3)):
            in_line.learn(scan, pose)
        np.testing.assert_array_equal(apart.params, in_line.params)
        assert apart.snapshot.stamp == s3.stamp and apart.updates == in_line.updates == 3
    finally:
        apart.close()


def test_without_waiting_a_step_whose_barrier_would_be_too_old_waits_for_the_update_instead_of_braking():
    """learner_waits off, steps back to back (the learner always late, as on a loaded CPU): a step
    solves with the older barrier while it is young enough; learn() after a command waits for the
    update when the next step's barrier would be too old, so that no step brakes on a stale one."""
    sequence = generate_sequence(200, scan_period=0.2)
    settings = dataclasses.replace(ControllerSettings(), learner_waits=False)
    controller = Controller(settings, sequence.goal, learner_process=True)
    try:
        ages, moved = [], 0
        for scan, pose in zip(sequence.scans, sequence.poses):
            result = controller.step(scan, pose, t=pose.stamp)
            controller.learn()
            if result.diagnostics.phase == "navigating":
                ages.append(result.diagnostics.barrier_age_s)
                moved += result.command != (0.0, 0.0)
        assert moved > 20, "the sequence never left start-up"
        assert controller.stale_brakes == 0
        assert max(ages) <= 0.25 + 1e-6, "a barrier older than one scan period plus Ts was used"
        assert any(age > 0.2 + 1e-6 for age in ages), "every update was waited for at once"
    finally:
        controller.close()


def test_a_failed_update_comes_back_as_an_error_and_the_process_serves_on():
    learner = LearnerProcess(BarrierSettings(), SamplingSettings())
    try:
        learner.submit("not a scan", Pose(0.0, 0.0, 0.0))
        with pytest.raises(RuntimeError, match="failed"):
            learner.result()
        rays = 360
        scan = Scan(np.full(rays, 1.0), -np.pi, 2 * np.pi / rays, 0.12, 3.5, stamp=1.0)
        learner.submit(scan, Pose(0.0, 0.0, 0.0, 1.0))
        outcome = learner.result()
        assert outcome.stats is not None and outcome.snapshot.stamp == 1.0 and outcome.cpu_ms > 0.0
        with pytest.raises(RuntimeError, match="not collected"):
            learner.submit(scan, Pose(0.0, 0.0, 0.0, 1.0))
            learner.submit(scan, Pose(0.0, 0.0, 0.0, 1.0))
    finally:
        learner.close()
    assert learner._process.poll() is not None


def test_the_learner_process_ends_when_the_agent_is_killed():
    script = textwrap.dedent(
        """
        import sys, time
        from robot_agent.barrier import BarrierSettings
        from robot_agent.learner_process import LearnerProcess
        from robot_agent.sampling import SamplingSettings
        learner = LearnerProcess(BarrierSettings(), SamplingSettings())
        print(learner.pid, flush=True)
        time.sleep(600)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    child = None
    try:
        child = psutil.Process(int(parent.stdout.readline()))
        assert child.is_running()
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        wait_until(
            lambda: not child.is_running() or child.status() == psutil.STATUS_ZOMBIE,
            timeout=10,
            what="the learner to end",
        )
    finally:
        parent.kill()
        parent.wait(10)
        if child is not None and child.is_running():
            child.kill()


def test_an_agent_with_its_learner_in_a_process_never_imports_torch():
    """The agent passes settings, scans and snapshots on; only its learner process needs torch
    (200 MB of the agent's memory and 2 s of its start-up). A fresh interpreter, as the agent is:
    the controller is built, steps on a scan, collects its update, and torch is still not loaded."""
    script = textwrap.dedent(
        """
        import sys
        import numpy as np
        from robot_agent.agent_cli import build_parser
        from robot_agent.methods import build_controller
        from robot_agent.observation import Pose, Scan

        build_parser()
        controller = build_controller("nmpc_lbf", {}, goal=(2.0, 0.0), learner_process=True)
        try:
            scan = Scan(np.full(360, 1.0), -np.pi, 2 * np.pi / 360, 0.12, 3.5, 0.0)
            controller.step(scan, Pose(0.0, 0.0, 0.0, 0.0), t=0.0)
            controller.learn()
            assert controller.barrier_snapshot() is not None
        finally:
            controller.close()
        assert "torch" not in sys.modules, "the agent imported torch"
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
