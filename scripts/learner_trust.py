"""How many updates a learner configuration trusts: the gate for a cheaper learner.

    python scripts/learner_trust.py [--set KEY=VALUE ...] [--seeds 16] [--scan-period 0.05 0.2]

Feeds `nmpc-lbf bench controller`'s seeded sequences through a Controller with its learner in line
(the default settings with the --set overrides, as the agent's flags take them) and prints, per scan
period, the untrusted navigating steps per seed and in all, the false-safe rate p50 / p95 of the
navigating steps, and the thread CPU of the trained updates (learn() on a scan that trained) p50 /
p95. The counts are deterministic; the times are this machine's now. A learner that is cheaper but
trusts fewer updates over many seeds is not a candidate (docs/decisions.md, "Half the rays sampled":
one seed's count moves by 2x with any change, so judge the sum over 16).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nmpc_lbf.process_tuning import single_threaded

single_threaded()  # one BLAS thread, as the agent's learner runs

from benchmarks.controller import generate_sequence  # noqa: E402
from robot_agent.controller import Controller  # noqa: E402
from robot_agent.settings import ControllerSettings  # noqa: E402
from robot_agent.settings_cli import settings_from_overrides  # noqa: E402
from robot_agent.settings_error import SettingsError  # noqa: E402


def measure(settings: ControllerSettings, seed: int, scan_period: float, steps: int) -> tuple[int, list, list]:
    """(untrusted navigating steps, their false-safe rates, trained updates' thread CPU ms) of one sequence."""
    sequence = generate_sequence(steps, seed, scan_period)
    controller = Controller(settings, sequence.goal, False)
    untrusted, false_safe, trained = 0, [], []
    try:
        for scan, pose in zip(sequence.scans, sequence.poses):
            result = controller.step(scan, pose, t=pose.stamp)
            updates, start = controller.updates, time.thread_time()
            controller.learn()
            spent = 1000 * (time.thread_time() - start)
            if result.diagnostics.phase != "navigating":
                continue
            untrusted += not result.diagnostics.barrier_trusted
            false_safe.append(result.diagnostics.false_safe_rate)
            stats = controller.barrier_source.last_update[0]
            if controller.updates > updates and stats is not None and not stats.skipped:
                trained.append(spent)
    finally:
        controller.close()
    return untrusted, false_safe, trained


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="controller setting overrides")
    parser.add_argument("--seeds", type=int, default=16, help="scene seeds 0 .. N-1 (default: %(default)s)")
    parser.add_argument("--scan-period", type=float, nargs="+", default=[0.05, 0.2], help="s between scans")
    parser.add_argument("--steps", type=int, default=300, help="control steps a sequence (default: %(default)s)")
    args = parser.parse_args()
    if any("=" not in item for item in args.set):
        parser.error("--set takes KEY=VALUE ...")
    try:
        settings = settings_from_overrides(dict(item.split("=", 1) for item in args.set))
    except SettingsError as exc:
        parser.error(str(exc))
    import torch

    torch.set_num_threads(1)
    print(f"settings {' '.join(args.set) or '(defaults)'}, seeds 0..{args.seeds - 1}, {args.steps} steps")
    for period in args.scan_period:
        counts, false_safe, trained = [], [], []
        for seed in range(args.seeds):
            n, rates, spent = measure(settings, seed, period, args.steps)
            counts.append(n)
            false_safe += rates
            trained += spent
        rates, spent = 100 * np.asarray(false_safe or [0.0]), np.asarray(trained or [0.0])
        print(
            f"a scan every {period:g} s: untrusted {sum(counts)} {counts}, false-safe p50 {np.median(rates):.2f} % "
            f"p95 {np.percentile(rates, 95):.2f} %, trained updates {len(trained)} thread CPU p50 "
            f"{np.median(spent):.2f} p95 {np.percentile(spent, 95):.2f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
