"""`nmpc-lbf bench world` runs and writes its figures (the figures themselves are not asserted)."""

from __future__ import annotations

import json

from benchmarks import world as bench
from world_server.scenario import load_scenario
from world_server.sim import World


def test_bench_writes_json_for_1_8_and_64_robots(tmp_path, capsys):
    out = tmp_path / "world.json"
    assert bench.main(["--steps", "3", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data["robots"]) == {"1", "8", "64"}
    assert all(r["p50_ms"] > 0 and r["p95_ms"] >= r["p50_ms"] for r in data["robots"].values())
    assert data["machine"]["cpu_count"] >= 1 and "platform" in data["machine"]
    assert "p50 ms" in capsys.readouterr().out


def test_the_64_robot_fleet_starts_clear_of_everything():
    world = World(bench.fleet(load_scenario(bench.swap8_path()), 64))
    assert len(world.names) == 64
    clearances = world.clearances().values()
    assert min(c.obstacle for c in clearances) > 0 and min(c.robot for c in clearances) > 0


def test_bench_leaves_the_cpu_affinity_as_it_found_it(tmp_path):
    import os

    before = os.sched_getaffinity(0)
    bench.main(["--steps", "1"])
    assert os.sched_getaffinity(0) == before
