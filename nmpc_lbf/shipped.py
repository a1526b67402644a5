"""Scenario and suite files shipped inside the package, found by name.

A command-line SCENARIO or SUITE argument is a path; when no such file exists and the argument is a
bare name (`doorway`, `doorway.toml`), it names a file shipped in the package's deploy/scenarios or
deploy/suites. So `nmpc-lbf run doorway --out runs/doorway` works after a plain `pip install .`,
with no clone to point into.
"""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

SCENARIOS = "scenarios"
SUITES = "suites"


def shipped_files(folder: str) -> dict[str, Path]:
    """Name (file stem) -> path of every TOML file shipped in deploy/<folder>."""
    root = resources.files("nmpc_lbf_deploy") / folder
    return {
        entry.name.removesuffix(".toml"): Path(str(entry)) for entry in root.iterdir() if entry.name.endswith(".toml")
    }


def resolve(argument: str | Path, folder: str) -> Path:
    """The file `argument` names: an existing path, else a shipped file of that name.

    Raises FileNotFoundError naming the shipped files when it is neither."""
    path = Path(argument)
    if path.is_file():
        return path
    files = shipped_files(folder)
    name = path.name.removesuffix(".toml")
    if path.parent == Path(".") and name in files:
        return files[name]
    kind = "scenario" if folder == SCENARIOS else "suite"
    raise FileNotFoundError(f"{kind} file {argument} does not exist (shipped {kind}s: {', '.join(sorted(files))})")


def argument_type(folder: str):
    """An argparse `type=` that resolves a path or a shipped name, or fails with the shipped names."""

    def convert(text: str) -> Path:
        try:
            return resolve(text, folder)
        except FileNotFoundError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = "scenario" if folder == SCENARIOS else "suite"
    return convert
