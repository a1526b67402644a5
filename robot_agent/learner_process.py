"""The barrier learner in a process of its own, so that a scan's update runs beside the solve.

An agent hands each new scan to its learner process when the control step that first sees it
starts (`submit`), solves with the barrier it already has, publishes the command, and then
collects the update (`result`, which waits if it is not done). The control step thus costs the
longer of the solve and the update, not their sum, on a computer with a core to spare (a
TurtleBot3's Raspberry Pi 4 has four). The learner, its seed and its inputs are the ones the
in-line learner would have, and the update is collected before the next step reads the barrier:
the barrier each step solves with, and its age, are the in-line learner's to the bit
(tests/test_learner_process.py). In-process evaluation and `bench controller` learn in line.

The child is `python -m robot_agent.learner_process FD`: started afresh (no fork of a process
holding Zenoh's and CasADi's threads), on one thread (the BLAS and OpenMP pools' variables set to 1 for it),
talking over a socket pair, and it ends when the socket closes: when the agent closes it, exits or
dies.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

from nmpc_lbf.process_tuning import THREAD_VARIABLES, freeze_heap
from robot_agent.barrier_export import BarrierSnapshot
from robot_agent.barrier_settings import BarrierSettings, TrainStats
from robot_agent.observation import Pose, Scan
from robot_agent.sampling import SamplingSettings, sample_scan

if TYPE_CHECKING:  # the agent passes settings and outcomes on; only its child (serve) imports torch
    from robot_agent.barrier import BarrierLearner

_START_TIMEOUT_S = 120.0
"""How long the child may take to import torch and build its learner (seconds on a loaded machine)."""


@dataclass(frozen=True)
class LearnOutcome:
    """One scan's update, as the learned barrier reports it."""

    stats: TrainStats | None
    """The update's statistics; None for a scan without one valid ray (nothing learned)."""
    sample_ms: float
    """Sampling and labelling, wall ms."""
    train_ms: float
    """Training (or the fit check) and judging, wall ms."""
    snapshot: BarrierSnapshot
    """The network after the update, for the NMPC and the wire."""
    trusted: bool
    ready: bool
    cpu_ms: float
    """CPU time the update took in the process that ran it, ms."""


def learn_scan(learner: BarrierLearner, sampling: SamplingSettings, scan: Scan, pose: Pose) -> LearnOutcome:
    """Sample the scan seen from `pose` and update the learner on it: the one update, wherever it runs."""
    c0, t0 = time.process_time(), time.perf_counter()
    samples = sample_scan(scan, pose, sampling)  # labelled as far as the learner asks
    t1 = time.perf_counter()
    # A scan without one valid ray teaches nothing: keep the previous barrier (it ages).
    stats = learner.update(samples, scan.stamp) if len(samples) else None
    t2 = time.perf_counter()
    label_ms = samples.label_ms  # labelling happens inside update: count it as sampling
    snapshot = learner.snapshot()
    return LearnOutcome(
        stats,
        1000 * (t1 - t0) + label_ms,
        1000 * (t2 - t1) - label_ms,
        snapshot,
        bool(learner.trusted),
        bool(learner.ready),
        1000 * (time.process_time() - c0),
    )


class LearnerProcess:
    """A BarrierLearner and the scan's sampling in a child process; one update in flight at a time."""

    def __init__(self, barrier: BarrierSettings, sampling: SamplingSettings):
        ours, theirs = socket.socketpair()
        command = [sys.executable, "-m", "robot_agent.learner_process", str(theirs.fileno())]
        # the child's only tie to this process is the socket: no multiprocessing machinery (a
        # spawned Process re-imports the agent's __main__ and adds a resource tracker process)
        one_thread = dict(os.environ, **{variable: "1" for variable in THREAD_VARIABLES})  # before numpy loads
        self._process = subprocess.Popen(command, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=one_thread)
        theirs.close()
        self._pipe = Connection(ours.detach())
        self._pipe.send((barrier, sampling))
        if not self._pipe.poll(_START_TIMEOUT_S):
            self.close()
            raise RuntimeError(f"the barrier learner process did not start within {_START_TIMEOUT_S:.0f} s")
        #: the untrained network, as the in-line learner's first snapshot
        self.snapshot: BarrierSnapshot = self._receive()
        self.in_flight = False

    @property
    def pid(self) -> int:
        return self._process.pid

    def submit(self, scan: Scan, pose: Pose) -> None:
        """Start the update on this scan (taken at `pose`); the previous one must be collected."""
        if self.in_flight:
            raise RuntimeError("the previous update was not collected")
        self._pipe.send((scan, pose))
        self.in_flight = True

    def done(self) -> bool:
        """Whether the submitted update's outcome is in (result() then returns at once)."""
        return self.in_flight and self._pipe.poll(0)

    def result(self) -> LearnOutcome:
        """The submitted update's outcome, waiting for it."""
        if not self.in_flight:
            raise RuntimeError("no update in flight")
        self.in_flight = False
        return self._receive()

    def _receive(self):
        try:
            message = self._pipe.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the barrier learner process ended (exit code {self._process.poll()})") from None
        if isinstance(message, BaseException):
            raise RuntimeError("the barrier learner process failed") from message
        return message

    def close(self) -> None:
        """End the child: close its socket, then kill it if it has not left within 2 s."""
        self._pipe.close()
        try:
            self._process.wait(2.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait(2.0)


def serve(pipe: Connection) -> None:
    """The child: build the learner from the settings sent first, send its first snapshot, then
    answer every scan until the socket closes. An exception is sent back (the agent logs it and
    carries on with its old barrier)."""
    import torch

    from robot_agent.barrier import BarrierLearner

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set: the pool exists
        pass
    barrier, sampling = pipe.recv()
    learner = BarrierLearner(barrier)
    freeze_heap()  # as the agent does: no collector pass over torch's heap between two scans
    pipe.send(learner.snapshot())
    while True:
        try:
            scan, pose = pipe.recv()
        except (EOFError, OSError):
            return
        try:
            pipe.send(learn_scan(learner, sampling, scan, pose))
        except Exception as exc:  # noqa: BLE001 - the agent decides; this process keeps serving
            pipe.send(exc)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the agent's to handle: it closes the socket
    # from the module by its name, so that what is sent back unpickles as robot_agent.learner_process's
    from robot_agent.learner_process import serve as serve_by_name

    serve_by_name(Connection(int(sys.argv[1])))
