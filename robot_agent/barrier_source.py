"""Where a controller's barrier comes from, behind one interface: learned, from the scan, or none.

`read(t, scan, scan_pose)` gives the barrier the NMPC solves with at time t (the newest scan and
the LiDAR's pose when it was taken); `begin(scan, pose)` hands a new scan to a learner process as
its step starts; `learn(scan, pose)` runs after
the command is out (the learned source trains there, off the latency path, or collects the
process's update; the others do nothing);
`current_params(scan, scan_pose)` is the parameter vector as it stands, for diagnostics.
- "learned" (nmpc_lbf, paper): the tanh network trained online on this robot's scans. Until the
  learner first trusts it the barrier is not ready and the robot is held still.
- "scan" (scan_cbf): h computed from this very scan's returns; age 0, nothing to wait for.
- "none" (no_barrier): no barrier at all; the NMPC is built without the condition.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from robot_agent import barrier_export
from robot_agent.barrier_settings import BarrierSettings
from robot_agent.learner_process import LearnerProcess, LearnOutcome, learn_scan
from robot_agent.nmpc_model import BarrierModel, NetworkBarrier
from robot_agent.observation import Pose, Scan
from robot_agent.scan_barrier import ScanBarrier
from robot_agent.settings import ControllerSettings

if TYPE_CHECKING:
    from robot_agent.barrier import BarrierLearner


@dataclass(frozen=True)
class BarrierReading:
    """The barrier one control step uses, and what is known of it."""

    params: np.ndarray | None  # the model's parameter vector; None: solve without a barrier
    trusted: bool  # the learner's verdict on its last update (always True for the scan barrier)
    ready: bool  # start-up is over: the robot may move
    age_s: float  # scan time since the scan the barrier was built from (inf before the first)
    stats: object | None  # the learner's statistics of the update reported now (each reported once)
    sample_ms: float  # sampling (and labelling) time of that update
    train_ms: float  # its training time


class LearnedBarrier:
    """The paper's barrier: a network trained online on this robot's scans (robot_agent.barrier),
    in line, or in a process of its own (robot_agent.learner_process) with the same updates."""

    kind = "learned"

    def __init__(self, settings: ControllerSettings, learner_process: bool = False):
        self.sampling = settings.sampling
        #: the in-line learner; None when it runs in `process`
        self.learner = None if learner_process else _inline_learner(settings.barrier)
        self.process = LearnerProcess(settings.barrier, settings.sampling) if learner_process else None
        self.model: BarrierModel = NetworkBarrier(tuple(settings.barrier.layer_sizes))
        self.snapshot = self.process.snapshot if self.process else self.learner.snapshot()
        self.params = barrier_export.barrier_parameters(self.snapshot)
        self.trusted = self.ready = False  # the last update's verdict; ready: start-up is over
        self.updates = 0  # updates run (trained, or skipped by the fit check)
        #: (stats, sample ms, train ms) of the last update; read() reports it once
        self.last_update: tuple[object, float, float] = (None, 0.0, 0.0)
        self.process_cpu_ms = 0.0  # the learner process's CPU time not yet taken (take_process_cpu_ms)
        self._submitted = math.nan  # the stamp of the scan in the learner process

    def read(self, t: float, scan: Scan, scan_pose: Pose) -> BarrierReading:
        stats, sample_ms, train_ms = self.last_update
        self.last_update = (stats, 0.0, 0.0)  # each update's times are reported once
        stamp = self.snapshot.stamp
        age = t - stamp if math.isfinite(stamp) else math.inf
        return BarrierReading(
            self.params if self.ready else None, self.trusted, self.ready, age, stats, sample_ms, train_ms
        )

    def current_params(self, scan: Scan, scan_pose: Pose) -> np.ndarray:
        """The last exported weights, trusted or not (before learn(): those the last step solved with)."""
        return self.params

    def begin(self, scan: Scan, pose: Pose) -> None:
        """With a learner process: start the update on this new scan now, beside the solve."""
        if self.process is not None and not self.process.in_flight:
            self.process.submit(scan, pose)
            self._submitted = scan.stamp

    def learn(self, scan: Scan, pose: Pose, wait: bool = True) -> bool:
        """Sample this scan and train on it (or collect the process's update of it, begun or not);
        the new weights are exported for the next solve. Without `wait` a learner process's update
        not yet in is left for a later call: False until this scan's update has been taken."""
        if self.process is None:
            self._take(learn_scan(self.learner, self.sampling, scan, pose))
            return True
        while True:
            self.begin(scan, pose)
            if not (wait or self.process.done()):
                return False
            submitted = self._submitted
            outcome = self.process.result()
            self.process_cpu_ms += outcome.cpu_ms
            self._take(outcome)
            if submitted == scan.stamp:
                return True  # else it was an older scan's, still running when this one came

    def take_process_cpu_ms(self) -> float:
        """The learner process's CPU time since the last call, ms (0 in line: the caller's own)."""
        taken, self.process_cpu_ms = self.process_cpu_ms, 0.0
        return taken

    def _take(self, outcome: LearnOutcome) -> None:
        self.updates += outcome.stats is not None
        self.last_update = (outcome.stats, outcome.sample_ms, outcome.train_ms)
        self.trusted, self.ready = outcome.trusted, outcome.ready
        snapshot = outcome.snapshot  # exported by the learner, off the latency path
        if not (
            np.array_equal(snapshot.weights, self.snapshot.weights)
            and np.array_equal(snapshot.input_offset, self.snapshot.input_offset)
        ):
            self.params = barrier_export.barrier_parameters(snapshot)  # a skip keeps the weights
        self.snapshot = snapshot

    def close(self) -> None:
        if self.process is not None:
            self.process.close()


class _NothingToLearn:
    """A source whose barrier comes from the scan at hand (or nowhere): no learner, no snapshot."""

    learner = None
    snapshot = None
    updates = 0
    last_update = (None, 0.0, 0.0)

    def begin(self, scan: Scan, pose: Pose) -> None:
        pass

    def learn(self, scan: Scan, pose: Pose, wait: bool = True) -> bool:
        return True

    def take_process_cpu_ms(self) -> float:
        return 0.0

    def close(self) -> None:
        pass


class ScanBarrierSource(_NothingToLearn):
    """scan_cbf's barrier: robot_agent.scan_barrier's h from this scan's returns."""

    kind = "scan"

    def __init__(self, settings: ControllerSettings):
        self.model: BarrierModel = ScanBarrier(settings.scan_barrier, settings.sampling.delta)

    def read(self, t: float, scan: Scan, scan_pose: Pose) -> BarrierReading:
        t0 = time.perf_counter()
        params = self.model.parameters(scan, scan_pose)
        return BarrierReading(params, True, True, t - scan.stamp, None, 1000 * (time.perf_counter() - t0), 0.0)

    def current_params(self, scan: Scan, scan_pose: Pose) -> np.ndarray:
        """The h of this scan's returns seen from `scan_pose`."""
        return self.model.parameters(scan, scan_pose)


class NoBarrier(_NothingToLearn):
    """no_barrier: nothing to keep (the NMPC is built with barrier_condition false)."""

    kind = "none"

    def __init__(self, settings: ControllerSettings):
        # the NMPC still takes a model to build its (unused) parameters from
        self.model: BarrierModel = NetworkBarrier(tuple(settings.barrier.layer_sizes))

    def read(self, t: float, scan: Scan, scan_pose: Pose) -> BarrierReading:
        return BarrierReading(None, False, True, 0.0, None, 0.0, 0.0)

    def current_params(self, scan: Scan, scan_pose: Pose) -> None:
        """No barrier."""
        return None


SOURCES = {"learned": LearnedBarrier, "scan": ScanBarrierSource, "none": NoBarrier}


def barrier_source(
    settings: ControllerSettings, learner_process: bool = False
) -> LearnedBarrier | ScanBarrierSource | NoBarrier:
    """The source ControllerSettings.barrier_source names; a learned one learns in a process of
    its own with `learner_process`."""
    if settings.barrier_source == "learned":
        return LearnedBarrier(settings, learner_process)
    return SOURCES[settings.barrier_source](settings)


def _inline_learner(settings: BarrierSettings) -> BarrierLearner:
    """A BarrierLearner in this process (evaluation, bench controller): torch is imported only then;
    an agent learns in a process of its own and never loads it (robot_agent.learner_process)."""
    import torch

    from robot_agent.barrier import BarrierLearner

    torch.set_num_threads(1)  # as the learner process does (N agents share the cores)
    return BarrierLearner(settings)
