"""Seeded perturbations (evaluation.perturbation): what they change, that they are reproducible,
how a suite and `nmpc-lbf eval --perturb K` run them, and how the table counts them."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO

from evaluation.perturbation import JITTER_M, JITTER_RAD, perturbed
from evaluation.results import summarize, table_markdown
from evaluation.suite import SuiteError, load_suite
from world_server.scenario import load_scenario

SUITE = """
[suite]
name = "jitter"
seed = 3
methods = ["no_barrier:safety_monitor=true"]
{head}

[[family]]
kind = "swap"
name = "pair"
episodes = 2
robots = 2
radius = 0.8
duration = 6.0
"""


def suite_file(tmp_path, head: str = ""):
    path = tmp_path / "jitter.toml"
    path.write_text(SUITE.format(head=head))
    return path


def test_a_perturbation_jitters_the_starts_within_2_cm_and_2_degrees_and_changes_the_seed(tmp_path):
    episode = load_suite(suite_file(tmp_path)).episodes()[0]
    moved = perturbed(episode, 0)
    assert moved.id == f"{episode.id}/p0" and moved.perturbation == 0
    assert moved.scenario["world"]["seed"] != episode.scenario["world"]["seed"]
    for before, after in zip(episode.scenario["robots"], moved.scenario["robots"]):
        shift = math.dist(before["start"][:2], after["start"][:2])
        turn = abs(after["start"][2] - before["start"][2])
        assert 0 < shift <= JITTER_M and 0 < turn <= JITTER_RAD
        assert after["goal"] == before["goal"]
    assert moved.scenario["obstacles"] == episode.scenario["obstacles"]
    moved.load()  # a valid scenario


def test_perturbations_are_reproducible_and_differ_from_each_other(tmp_path):
    episode = load_suite(suite_file(tmp_path)).episodes()[0]
    assert perturbed(episode, 1).scenario == perturbed(episode, 1).scenario
    starts = {tuple(perturbed(episode, k).scenario["robots"][0]["start"]) for k in range(5)}
    assert len(starts) == 5


def test_jitter_never_starts_a_robot_inside_an_obstacle(tmp_path):
    # a robot 1 cm from an obstacle: many jittered draws would overlap it, and are drawn again
    path = tmp_path / "tight.toml"
    one_robot = (REPO / "tests" / "data" / "one_robot.toml").read_text()
    path.write_text(one_robot.replace("[-0.8, 0.0, 0.0]", "[-0.315, 0.0, 0.0]"))  # the circle: radius 0.2 at 0
    suite = tmp_path / "tight_suite.toml"
    suite.write_text(f'[suite]\nname = "tight"\n\n[[family]]\nkind = "file"\npaths = ["{path}"]\n')
    episode = load_suite(suite).episodes()[0]
    starts = [perturbed(episode, k).scenario["robots"][0]["start"] for k in range(20)]
    clearances = [math.hypot(x, y) - 0.2 - 0.105 for x, y, _ in starts]
    assert min(clearances) >= 0 and min(clearances) < 0.01  # some moved closer, none into it


def test_a_suite_with_perturbations_runs_each_episode_k_times(tmp_path):
    suite = load_suite(suite_file(tmp_path, "perturbations = 3"))
    episodes = suite.episodes()
    assert [e.id for e in episodes] == [f"pair/{i:03d}/p{k}" for i in range(2) for k in range(3)]
    assert [e.id for e in suite.episodes(0)] == ["pair/000", "pair/001"]
    for bad in ("perturbations = -1", "perturbations = true", "perturbations = 1.5"):
        with pytest.raises(SuiteError, match="suite.perturbations"):
            load_suite(suite_file(tmp_path, bad))


def _row(index: int, k: int, outcome: str) -> dict:
    return {
        "suite": "s", "family": "f", "kind": "swap", "episode": f"f/{index:03d}/p{k}", "index": index, "seed": 1,
        "perturbation": k, "method": "m", "outcome": outcome, "robots": 1, "reached": int(outcome == "success"),
    }  # fmt: skip


def test_the_table_counts_episodes_that_succeed_under_every_perturbation():
    rows = [_row(0, 0, "success"), _row(0, 1, "success"), _row(1, 0, "success"), _row(1, 1, "collision")]
    summary = summarize(rows, "s", ("m",))
    cell = summary["results"]["m"]["f"]
    assert summary["episodes"] == 2 and summary["perturbations"] == 2
    assert cell["episodes"] == 4 and cell["success_rate"] == 0.75 and cell["collision_rate"] == 0.25
    assert cell["base_episodes"] == 2 and cell["all_perturbations_success_rate"] == 0.5
    table = table_markdown(summary)
    assert "2 episodes x 2 perturbations" in table
    assert "every one of their 2 perturbations" in table and "| m | 50 % (of 2) | 50 % (of 2) |" in table


@pytest.mark.integration
def test_eval_perturb_runs_every_perturbation_end_to_end(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(suite_file(tmp_path)), "--out", str(out)]
        + ["--perturb", "2", "--quiet", "--rerun-failures", "0", "--workers", "1"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted((r["episode"], r["perturbation"]) for r in rows) == [
        (f"pair/{i:03d}/p{k}", k) for i in range(2) for k in range(2)
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["perturbations"] == 2
    assert "every one of their 2 perturbations" in (out / "table.md").read_text()
    # the rows ran the perturbed scenarios: each failed row's first pose is its jittered start (the
    # monitored no_barrier pair stops nose to nose, so the rows fail and keep their trajectories)
    failed = [row for row in rows if row["outcome"] != "success"]
    assert failed, rows
    for row in failed:
        scenario = load_scenario(out / "failures" / row["episode"] / "scenario.toml")
        for robot in scenario.robots:
            first = row["trajectories"][robot.name][0]
            np.testing.assert_allclose(first, robot.start[:2], atol=1e-3)


def test_resume_refuses_rows_made_with_another_number_of_perturbations(tmp_path):
    from evaluation.cli import resumable

    (tmp_path / "eval.json").write_text(json.dumps({"perturbations": 2}))
    resumable(tmp_path, 2)
    with pytest.raises(ValueError, match="2 perturbations, this sweep has 3"):
        resumable(tmp_path, 3)
    resumable(tmp_path / "fresh", 3)  # nothing there yet
    with pytest.raises(ValueError, match="realism ideal, this sweep is tb3_burger"):
        resumable(tmp_path, 2, "tb3_burger")


def test_a_suite_realism_applies_where_an_episode_sets_none_and_a_bad_one_is_an_error(tmp_path):
    suite = load_suite(suite_file(tmp_path, 'realism = "tb3_burger"'))
    assert {e.scenario["world"]["realism"] for e in suite.episodes()} == {"tb3_burger"}
    assert {e.scenario["world"]["realism"] for e in suite.episodes(realism="ideal")} == {"ideal"}
    with pytest.raises(SuiteError, match="suite.realism"):
        load_suite(suite_file(tmp_path, 'realism = "tb3_waffle"'))


def test_eval_realism_runs_the_perturbed_episodes_under_the_profile_end_to_end(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "nmpc_lbf.cli", "eval", str(suite_file(tmp_path)), "--out", str(out)]
        + ["--perturb", "2", "--realism", "tb3_burger", "--quiet", "--rerun-failures", "0", "--workers", "1"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and {r["realism"] for r in rows} == {"tb3_burger"}
    assert json.loads((out / "eval.json").read_text())["realism"] == "tb3_burger"
    for row in rows:
        if row["outcome"] != "success":  # its scenario file runs under the same profile
            assert load_scenario(out / "failures" / row["episode"] / "scenario.toml").realism.profile == "tb3_burger"
    # two sweeps' rows side by side, the profile in the method's name (scripts/merge_sweeps.py)
    ideal = tmp_path / "ideal"
    ideal.mkdir()
    (ideal / "results.jsonl").write_text("".join(json.dumps({**r, "realism": "ideal"}) + "\n" for r in rows))
    merged = subprocess.run(
        [sys.executable, "scripts/merge_sweeps.py", "--out", str(tmp_path / "both"), str(ideal), str(out)],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )  # fmt: skip
    assert merged.returncode == 0, merged.stderr
    summary = json.loads((tmp_path / "both" / "summary.json").read_text())
    assert summary["methods"] == ["no_barrier:safety_monitor=true", "no_barrier:safety_monitor=true @tb3_burger"]
