"""Dev tool: run scenarios in the in-process closed loop (tests/closed_loop.py) and print results.

python scripts/tune_closed_loop.py deploy/scenarios/swap8.toml [--set side_bias=0.5 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import torch  # noqa: E402
from closed_loop import run_closed_loop  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("scenarios", nargs="+")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="controller override")
    parser.add_argument("--max-time", type=float, default=None, help="stop after this many s of sim time")
    parser.add_argument("--progress", type=float, default=5.0, help="print robot states every this many s")
    parser.add_argument("--json", help="append one JSON line per scenario to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = {}
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key] = value
    every = max(1, round(args.progress / 0.05))

    def on_step(world, name, result):
        if world.step_index % every == 0:
            d = result.diagnostics
            x, y, _ = world.pose(name)
            print(
                f"  t={world.t:6.1f} {name} {d.phase[:5]} goal {d.goal_distance_m:5.2f} m at ({x:+.2f},{y:+.2f}) "
                f"cmd ({result.command[0]:+.2f},{result.command[1]:+.2f}) h {d.min_predicted_h:+.3f} "
                f"fb {d.fallbacks_total}",
                flush=True,
            )

    ok = True
    for path in args.scenarios:
        outcome = run_closed_loop(path, overrides, max_time_s=args.max_time, on_step=on_step if args.progress else None)
        print(f"{path}: success={outcome.success}\n{outcome.table()}", flush=True)
        ok &= outcome.success
        if args.json:
            with open(args.json, "a") as f:
                robots = {
                    n: {k: v for k, v in vars(r).items() if k not in ("solve_ms", "step_ms")}
                    for n, r in outcome.robots.items()
                }
                f.write(
                    json.dumps(
                        {
                            "scenario": path,
                            "success": outcome.success,
                            "sim_time_s": outcome.sim_time_s,
                            "wall_time_s": outcome.wall_time_s,
                            "robots": robots,
                        }
                    )
                    + "\n"
                )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
