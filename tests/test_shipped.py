"""Shipped scenario and suite files are found by name, so a plain `pip install .` can run them."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from conftest import REPO

from nmpc_lbf.shipped import SCENARIOS, SUITES, argument_type, resolve, shipped_files
from world_server.scenario import load_scenario


def test_every_file_in_deploy_is_shipped_under_its_name():
    assert set(shipped_files(SCENARIOS)) == {p.stem for p in (REPO / "deploy" / "scenarios").glob("*.toml")}
    assert set(shipped_files(SUITES)) == {p.stem for p in (REPO / "deploy" / "suites").glob("*.toml")}


@pytest.mark.parametrize("name", ["doorway", "doorway.toml"])
def test_a_bare_name_resolves_to_the_shipped_scenario(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # as after `pip install .`, away from any clone
    path = resolve(name, SCENARIOS)
    assert path.name == "doorway.toml"
    assert load_scenario(path).world.name


def test_an_existing_path_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("doorway.toml").write_text((REPO / "deploy" / "scenarios" / "scenario1_static.toml").read_text())
    assert resolve("doorway.toml", SCENARIOS) == Path("doorway.toml")


def test_an_unknown_name_is_an_error_listing_the_shipped_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(argparse.ArgumentTypeError, match=r"suite file nosuch does not exist \(shipped suites: .*quick"):
        argument_type(SUITES)("nosuch")
    with pytest.raises(FileNotFoundError, match="scenario file sub/doorway does not exist"):
        resolve("sub/doorway", SCENARIOS)  # a path with a folder is never a shipped name


def test_a_shipped_suite_resolves_its_relative_scenario_paths(tmp_path, monkeypatch):
    from evaluation.suite import load_suite

    monkeypatch.chdir(tmp_path)
    suite = load_suite(resolve("paper", SUITES))
    assert suite.episodes(), "the paper suite's file families load from the shipped scenarios"
