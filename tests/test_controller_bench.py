"""`nmpc-lbf bench controller` end to end, tiny: the JSON holds the default and a --compare run
side by side, with the rows the issues ask for (CPU per step, the local planner and the tracker as
their own rows); speed itself is never asserted (shared machines)."""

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
