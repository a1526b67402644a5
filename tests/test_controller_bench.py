"""`nmpc-lbf bench controller` end to end, tiny: the JSON holds the default and a --compare run
side by side, with the rows docs/decisions.md's cost comparisons read (CPU per step, the local
planner and the tracker as their own rows); speed itself is never asserted (shared machines)."""

from __future__ import annotations

import json
import math

from benchmarks import controller as bench


def test_bench_controller_compares_two_configurations_with_planner_and_tracker_rows(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--steps", "50", "--json", str(out), "--compare", "track_slots=0"]) == 0
    printed = capsys.readouterr().out
    assert "tracker mean ms" in printed and "local planner mean ms" in printed and "track_slots=0" in printed
    results = json.loads(out.read_text())
    for run in (results, results["track_slots=0"]):
        assert run["navigating_steps"] > 0 and run["steps"] == 50
        assert all(math.isfinite(run["cpu_ms_per_step"][k]) and run["cpu_ms_per_step"][k] > 0 for k in ("p50", "p95"))
        assert run["planner_ms"]["mean"] > 0  # the planner ran
        assert 0 <= run["moving_track_steps"] <= run["navigating_steps"]
    assert results["tracker_ms"]["mean"] > 0 and results["track_slots=0"]["tracker_ms"]["mean"] == 0.0
    assert results["track_slots=0"]["moving_track_steps"] == 0  # no tracker, no tracks


def test_the_safety_monitor_has_its_own_rows(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--steps", "30", "--json", str(out)]) == 0
    assert "safety monitor mean ms" in capsys.readouterr().out
    results = json.loads(out.read_text())
    assert results["monitor_ms"]["mean"] > 0 and results["monitor_interventions"] >= 0


def test_this_tree_arguments_drop_the_comparisons_own_options():
    argv = ["--baseline", "dcbfd53", "--rounds=3", "--solver", "rti", "--json", "x.json", "--scan-period", "0.2"]
    assert bench._this_tree_arguments(argv) == ["--solver", "rti"]


def test_both_trees_get_the_sequence_and_a_default_scan_period_is_not_passed_on():
    """--scan-period shapes the sequence, so the baseline runs it too; at its default it is left
    out, so a baseline older than the option (dcbfd53) still runs."""
    import argparse

    args = argparse.Namespace(steps=30, scene_seed=2, scan_period=0.2)
    assert bench._sequence_arguments(args) == ["--steps", "30", "--scene-seed", "2", "--scan-period", "0.2"]
    args.scan_period = bench.DT
    assert bench._sequence_arguments(args) == ["--steps", "30", "--scene-seed", "2"]


def test_baseline_runs_another_commits_benchmark_beside_this_trees(tmp_path, capsys):
    import subprocess

    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    out = tmp_path / "both.json"
    argv = ["--baseline", "HEAD", "--steps", "20", "--scan-period", "0.2", "--json", str(out), "--solver", "ipopt"]
    assert bench.main(argv) == 0
    assert "ratio 1" in capsys.readouterr().out
    results = json.loads(out.read_text())
    assert results["baseline"] == head
    baseline, this_tree = results[f"baseline {head[:7]}"], results["this tree --solver ipopt"]
    for run in (baseline, this_tree):
        assert run["steps"] == 20 and run["rss_mb"] > 0  # 20 steps at 5 Hz: all in start-up
        assert run["scan_period_s"] == 0.2  # the sequence is both trees': the same scans
    # the settings flags go to this tree's run only: the baseline keeps its own defaults
    assert this_tree["config"]["solver"] == "ipopt" and baseline["config"]["solver"] == "rti"
    assert bench.main(["--baseline", "no-such-ref", "--steps", "20"]) == 2
    assert "no-such-ref" in capsys.readouterr().err


def test_the_learner_cost_script_times_each_part_of_an_update():
    """scripts/learner_cost.py (docs/decisions.md's learner figures): every part is called, and each
    Levenberg-Marquardt update makes at least one step (its lm_step wrapper is the one called)."""
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run(
        [sys.executable, "scripts/learner_cost.py", "--steps", "90", "--skip", "40"],
        capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = {line[:24].strip(): line[24:].split() for line in done.stdout.splitlines()[2:]}
    calls = {part: int(values[0]) for part, values in rows.items()}
    parts = {"update", "labelling (_remember)", "fit check", "LM steps (_train_lm)", "one LM step", "judging"}
    assert set(calls) == parts
    assert calls["update"] == 50 and calls["labelling (_remember)"] == 50  # a scan every tick, each learned
    assert calls["LM steps (_train_lm)"] > 0 and calls["one LM step"] >= calls["LM steps (_train_lm)"]
    assert all(float(p50) > 0 for _, p50, _, _ in rows.values())


def test_the_learner_trust_script_counts_untrusted_steps_with_the_overrides():
    """scripts/learner_trust.py (docs/decisions.md's trust tables): one line a scan period with the
    untrusted count of each seed, trained updates timed; an unknown setting is a usage error."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    command = [sys.executable, "scripts/learner_trust.py", "--seeds", "2", "--steps", "90", "--scan-period", "0.05"]
    done = subprocess.run(command + ["--set", "ray_stride=1"], capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr
    assert "settings ray_stride=1, seeds 0..1, 90 steps" in done.stdout
    (line,) = [line for line in done.stdout.splitlines() if line.startswith("a scan every 0.05 s")]
    found = re.search(r"untrusted (\d+) \[(\d+), (\d+)\].*trained updates (\d+)", line)
    assert found, line
    total, first, second, trained = map(int, found.groups())
    assert total == first + second and trained > 0
    bad = subprocess.run(command + ["--set", "no_such_setting=1"], capture_output=True, text=True, cwd=root)
    assert bad.returncode == 2 and "no_such_setting" in bad.stderr
