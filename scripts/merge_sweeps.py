"""Put the rows of several `nmpc-lbf eval` sweeps side by side in one table.

    python scripts/merge_sweeps.py --out runs/robust_both runs/robust_ideal runs/robust_tb3

Each sweep's rows keep their episodes; their method is labelled with the sweep's realism
profile ("nmpc_lbf @tb3_burger"; rows of the ideal world keep their name), so two sweeps of the
same suite under two profiles become two methods of one table. Writes OUT/results.jsonl and
OUT/eval.json, then the report (OUT/table.md, summary.json, results.csv, plots/) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evaluation.cli import report
from evaluation.runner import read_rows


def labelled(row: dict) -> dict:
    realism = row.get("realism") or "ideal"
    return row if realism == "ideal" else {**row, "method": f"{row['method']} @{realism}"}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="+", type=Path, help="eval output folders (each with results.jsonl)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the merged rows and their report")
    args = parser.parse_args(argv)
    rows, methods, families, suite = [], [], [], None
    for sweep in args.sweeps:
        found = [labelled(row) for row in read_rows(sweep / "results.jsonl")]
        if not found:
            parser.error(f"{sweep / 'results.jsonl'} has no rows")
        rows += found
        methods += [m for m in dict.fromkeys(r["method"] for r in found) if m not in methods]
        families += [f for f in dict.fromkeys(r["family"] for r in found) if f not in families]
        suite = suite or found[0]["suite"]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    manifest = {"suite": suite, "methods": methods, "families": families, "merged": [str(s) for s in args.sweeps]}
    (args.out / "eval.json").write_text(json.dumps(manifest, indent=2) + "\n")
    report(args.out)
    print((args.out / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
