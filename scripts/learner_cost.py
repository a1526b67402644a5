"""Where a barrier update's time goes: the learner's parts on bench controller's sequence.

    python scripts/learner_cost.py [--scan-period 0.2] [--steps 300] [--seeds 0 1]

Feeds `nmpc-lbf bench controller`'s seeded sequence through a Controller with its learner in line
(as the benchmark does) and times, in thread CPU, each call of the learner's parts: a whole update,
labelling the scan into the replay (_remember), the fit check, the Levenberg-Marquardt steps, one
Levenberg-Marquardt step, and judging the fit. Prints calls, p50, p95 and the sum per part, over the
steps after start-up. Run it in two trees (PYTHONPATH=TREE) to compare them on one machine; the
figures are this machine's now (docs/decisions.md, "The learner's numerics").
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np

from nmpc_lbf.process_tuning import single_threaded

single_threaded()  # one BLAS thread, as the agent's learner runs

from benchmarks.controller import DT, generate_sequence  # noqa: E402
from robot_agent import barrier, barrier_lm  # noqa: E402
from robot_agent.controller import Controller  # noqa: E402
from robot_agent.settings import ControllerSettings  # noqa: E402

#: (label, owner, attribute): the parts timed, outermost first.
PARTS = (
    ("update", barrier.BarrierLearner, "update"),
    ("labelling (_remember)", barrier.BarrierLearner, "_remember"),
    ("fit check", barrier.BarrierLearner, "_check_fit"),
    ("LM steps (_train_lm)", barrier.BarrierLearner, "_train_lm"),
    ("one LM step", barrier, "lm_step"),
    ("judging", barrier.BarrierLearner, "_judge"),
)


def timed(function: Callable, into: list[float], counting: list[bool]) -> Callable:
    """`function`, appending each call's thread CPU (ms) to `into` while counting[0] is set."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        start = time.thread_time()
        try:
            return function(*args, **kwargs)
        finally:
            if counting[0]:
                into.append(1000 * (time.thread_time() - start))

    return wrapper


def measure(steps: int, seed: int, scan_period: float, skip: int) -> dict[str, list[float]]:
    """Thread CPU (ms) of each part's calls after the first `skip` steps of one sequence."""
    calls: dict[str, list[float]] = defaultdict(list)
    counting = [False]
    saved = [(owner, name, getattr(owner, name)) for _, owner, name in PARTS]
    for label, owner, name in PARTS:
        setattr(owner, name, timed(getattr(owner, name), calls[label], counting))
    try:
        sequence = generate_sequence(steps, seed, scan_period)
        controller = Controller(ControllerSettings(), sequence.goal, False)
        try:
            for k, (scan, pose) in enumerate(zip(sequence.scans, sequence.poses)):
                counting[0] = k >= skip
                controller.step(scan, pose, t=pose.stamp)
                controller.learn()
        finally:
            controller.close()
    finally:
        for owner, name, function in saved:
            setattr(owner, name, function)
    return calls


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scan-period", type=float, default=DT, help="s between scans (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=300, help="control steps a sequence (default: %(default)s)")
    parser.add_argument("--skip", type=int, default=60, help="start-up steps not counted (default: %(default)s)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="scene seeds (default: 0)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    assert barrier.lm_step is barrier_lm.lm_step, "robot_agent.barrier calls lm_step by its own name"
    total: dict[str, list[float]] = defaultdict(list)
    for seed in args.seeds:
        for label, values in measure(args.steps, seed, args.scan_period, args.skip).items():
            total[label].extend(values)
    print(f"a scan every {args.scan_period:g} s, seeds {args.seeds}, thread CPU ms")
    print(f"{'part':<24} {'calls':>6} {'p50':>7} {'p95':>7} {'sum':>8}")
    for label, _, _ in PARTS:
        a = np.asarray(total[label]) if total[label] else np.zeros(1)
        print(f"{label:<24} {len(total[label]):>6} {np.median(a):>7.2f} {np.percentile(a, 95):>7.2f} {a.sum():>8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
