"""`nmpc-lbf SUB --help` for every subcommand, in-process: it exits 0, each option's help is one
short line (what, unit, default), and every controller setting's help names its default.

The parsers are the ones each subcommand's `main` builds: `argparse.ArgumentParser.parse_args`
is wrapped to keep the parser it is called on, and `main([..., "--help"])` runs as the command
line would run it (argparse prints the help and exits 0 before anything else happens).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
from pathlib import Path

import pytest

from nmpc_lbf.cli import SUBCOMMANDS
from robot_agent.settings_cli import _default, _leaf_fields, default_text, first_sentence

#: Longest help of one option after formatting ("%(default)s" expanded): about two lines at 80 columns.
MAX_HELP_CHARS = 160
#: Longest description of a subcommand, in lines: what it does, what it writes, its exit codes.
MAX_DESCRIPTION_LINES = 16

BENCHMARKS = importlib.import_module(SUBCOMMANDS["bench"][0]).BENCHMARKS
COMMANDS = {
    **{(name,): module for name, (module, _) in SUBCOMMANDS.items() if name != "bench"},
    **{("bench", name): module for name, (module, _) in BENCHMARKS.items()},
    ("secure", "init"): SUBCOMMANDS["secure"][0],
}


def run_help(module_name: str, argv: list[str], monkeypatch) -> tuple[argparse.ArgumentParser, str]:
    """The parser `module.main(argv + ["--help"])` builds, and what it printed; asserts exit 0."""
    parsers: list[argparse.ArgumentParser] = []
    parse_args = argparse.ArgumentParser.parse_args

    def keep(self, *args, **kwargs):
        parsers.append(self)
        return parse_args(self, *args, **kwargs)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", keep)
    monkeypatch.setenv("COLUMNS", "80")
    module = importlib.import_module(module_name)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exited:
        module.main([*argv, "--help"])
    assert exited.value.code == 0, f"{module_name} {argv} --help exited {exited.value.code}"
    assert parsers, f"{module_name}.main did not parse its arguments with argparse"
    return parsers[0], out.getvalue()


def all_parsers(parser: argparse.ArgumentParser):
    """The parser and, recursively, its subcommands' parsers."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from all_parsers(sub)


def helps(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each action's help as `--help` prints it (before wrapping), by its first option string or dest."""
    formatter = parser._get_formatter()
    return {
        (action.option_strings[0] if action.option_strings else action.dest): formatter._expand_help(action)
        for action in parser._actions
        if action.help not in (None, argparse.SUPPRESS)
    }


@pytest.mark.parametrize("words", sorted(COMMANDS), ids=" ".join)
def test_help_exits_0_with_one_line_per_option(words, monkeypatch):
    module_name = COMMANDS[words]
    top, printed = run_help(module_name, list(words[1:]), monkeypatch)
    assert printed.startswith("usage: nmpc-lbf ")
    module = importlib.import_module(module_name)
    for parser in all_parsers(top):
        description = parser.description or ""
        assert description != module.__doc__, f"{parser.prog}: describe the command, not the module's docstring"
        assert len(description.strip().splitlines()) <= MAX_DESCRIPTION_LINES, f"{parser.prog}: description too long"
        for option, text in helps(parser).items():
            assert "\n" not in text.strip(), f"{parser.prog} {option}: help of more than one line"
            assert len(text) <= MAX_HELP_CHARS, f"{parser.prog} {option}: help of {len(text)} chars: {text}"


@pytest.mark.parametrize("words", [("agent",), ("bench", "controller")], ids=" ".join)
def test_every_controller_setting_names_its_default(words, monkeypatch):
    parser, printed = run_help(COMMANDS[words], list(words[1:]), monkeypatch)
    by_dest = {action.dest: action for action in parser._actions}
    texts = helps(parser)
    leaves = _leaf_fields()
    assert leaves
    for name, (_group, field, _kind) in leaves.items():
        action = by_dest[f"setting_{name}"]
        text = texts[action.option_strings[0]]
        assert text.endswith(f"(default: {default_text(_default(field))})"), f"--{name}: {text}"
        assert len(text) > len(f"(default: {default_text(_default(field))})") + 10, f"--{name}: no description"
    assert "docs/settings.md" in printed


def test_docs_settings_lists_every_setting_with_its_default():
    """docs/settings.md, where --help sends the reader for the reasons: a row per setting, its default."""
    rows = {}
    for line in (Path(__file__).resolve().parents[1] / "docs" / "settings.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells
    for name, (_group, field, _kind) in _leaf_fields().items():
        assert name in rows, f"docs/settings.md has no row for {name}"
        assert rows[name][1].split(" (")[0] == default_text(_default(field)), f"docs/settings.md: default of {name}"
        assert rows[name][4], f"docs/settings.md: no reason for {name}'s default"
    assert set(rows) <= set(_leaf_fields()), f"docs/settings.md: unknown settings {set(rows) - set(_leaf_fields())}"


@pytest.mark.parametrize(
    "text, sentence",
    [
        ("Prediction horizon Np, steps. Np = 10 stalled.", "Prediction horizon Np, steps."),
        ("Thinning, e.g. 0.05 m per cell. More.", "Thinning, e.g. 0.05 m per cell."),
        ("A cap, i.e. the most. More.", "A cap, i.e. the most."),
        ("Weight (Fox et al. 1997; not DWB).\n    Because.", "Weight (Fox et al. 1997; not DWB)."),
        ("Only one sentence, 0.5 m", "Only one sentence, 0.5 m"),
        ('A "quoted." Then more.', 'A "quoted."'),
        ("At most this ... and more. Next.", "At most this ... and more."),
    ],
)
def test_first_sentence(text, sentence):
    assert first_sentence(text) == sentence
