"""`nmpc-lbf bench headroom` end to end, tiny: one agent process in realtime over Zenoh at F = 1 and
(if that passes) F = 2, 4 s each; the table and the JSON hold each factor tried with its missed-tick
rate and the agent's CPU per step, and every process the launcher started is stopped when it
returns. No missed-tick rate and no F is asserted (shared machines)."""

from __future__ import annotations

import json
import math

import psutil
import pytest

from benchmarks import headroom

pytestmark = pytest.mark.integration

FACTOR_FIELDS = {
    "factor",
    "tick_ms",
    "trials",
    "steps",
    "missed",
    "missed_fraction",
    "cpu_ms_per_step_p50",
    "cpu_ms_per_step_p95",
    "latency_ms_p95",
    "passed",
    "stale_brakes",
    "barrier_age_ms_p95",
}


def test_bench_headroom_reports_every_factor_tried_and_stops_every_process(tmp_path, capsys, monkeypatch):
    import nmpc_lbf_deploy.launch as launch

    started = []
    spawn = launch.spawn

    def recording_spawn(*args, **kwargs):
        proc = spawn(*args, **kwargs)
        started.append(proc)
        return proc

    monkeypatch.setattr(launch, "spawn", recording_spawn)
    out = tmp_path / "headroom.json"
    argv = ["--low", "1", "--high", "2", "--tolerance", "1", "--duration", "4", "--repeats", "1", "--json", str(out)]
    assert headroom.main(argv) == 0
    printed = capsys.readouterr().out
    assert "machine:" in printed and "cpu p95 ms" in printed and "headroom:" in printed
    assert "F = 1 run 1/1:" in printed

    report = json.loads(out.read_text())
    assert report["completed"] and report["settings"]["realism"] == "tb3_burger"
    assert report["settings"]["scene"] == "scenario1_static" and report["machine"]["cpu_count"] >= 1
    factors = report["factors"]
    assert 1 <= len(factors) <= 2 and factors[0]["factor"] == 1.0
    for row in factors:
        assert set(row) == FACTOR_FIELDS, row
        assert row["trials"] == 1 and 30 <= row["steps"] <= 42, row  # 2 counted s at 20 Hz
        assert 0 <= row["missed_fraction"] <= 1 and 0 < row["cpu_ms_per_step_p50"] <= row["cpu_ms_per_step_p95"]
        age = row["barrier_age_ms_p95"]  # NaN if it never navigated; over the bar only when it braked on it
        assert row["stale_brakes"] >= 0 and (math.isnan(age) or age <= 250.0 or row["stale_brakes"] > 0), row
    passed = [row["factor"] for row in factors if row["passed"]]
    assert report["headroom"] == (max(passed) if passed else None)
    assert [t["factor"] for t in report["trials"]] == [row["factor"] for row in factors]
    assert sorted(f for f, _ in report["tried"]) == [row["factor"] for row in factors]
    assert {f: ok for f, ok in report["tried"]} == {row["factor"]: row["passed"] for row in factors}
    assert all(t["robots_moving"] in (0, 1) for t in report["trials"])  # in 2 s after start-up: timing

    # router, recorder, agent and world of every trial, each stopped by PID before main returned
    assert len(started) == 4 * len(factors)
    assert all(proc.poll() is not None for proc in started)
    alive = {p.pid for p in psutil.Process().children(recursive=True)}
    assert not alive & {proc.pid for proc in started}
