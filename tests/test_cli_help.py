"""`nmpc-lbf SUB --help` for every subcommand, in-process: it exits 0, each option's help is one
short line (what, unit, default), and every controller setting takes one line of `nmpc-lbf agent
--help` at 100 columns (its type or choices, its default, its meaning), booleans as flags.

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
from robot_agent.settings_cli import (
    SettingAction,
    SettingFlagAction,
    _default,
    _leaf_fields,
    add_settings_arguments,
    default_text,
    first_sentence,
    overrides_from_args,
    settings_flags,
    settings_from_args,
    settings_from_overrides,
)
from robot_agent.settings_error import SettingsError

#: Longest help of one option after formatting ("%(default)s" expanded): about two lines at 80 columns.
MAX_HELP_CHARS = 160
#: Longest description of a subcommand, in lines: what it does, what it writes, its exit codes.
MAX_DESCRIPTION_LINES = 16
#: Most lines of `nmpc-lbf agent --help` at 100 columns: one a setting and one a node option, the
#: usage, the description and the two headings. A new setting needs a line found elsewhere.
MAX_AGENT_HELP_LINES = 142  # 141 until ray_stride, which --method paper sets to 1

BENCHMARKS = importlib.import_module(SUBCOMMANDS["bench"][0]).BENCHMARKS
COMMANDS = {
    **{(name,): module for name, (module, _) in SUBCOMMANDS.items() if name != "bench"},
    **{("bench", name): module for name, (module, _) in BENCHMARKS.items()},
    ("secure", "init"): SUBCOMMANDS["secure"][0],
}


def run_help(module_name: str, argv: list[str], monkeypatch, columns: int = 80) -> tuple[argparse.ArgumentParser, str]:
    """The parser `module.main(argv + ["--help"])` builds, and what it printed at `columns`; asserts exit 0."""
    parsers: list[argparse.ArgumentParser] = []
    parse_args = argparse.ArgumentParser.parse_args

    def keep(self, *args, **kwargs):
        parsers.append(self)
        return parse_args(self, *args, **kwargs)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", keep)
    monkeypatch.setenv("COLUMNS", str(columns))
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
def test_every_controller_setting_is_one_line_with_its_type_default_and_meaning(words, monkeypatch):
    parser, printed = run_help(COMMANDS[words], list(words[1:]), monkeypatch, columns=100)
    by_dest = {action.dest: action for action in parser._actions}
    lines = printed.splitlines()
    leaves = _leaf_fields()
    assert leaves
    for name, (_group, field, kind) in leaves.items():
        action = by_dest[f"setting_{name}"]
        option = "--" + name.replace("_", "-")
        default = default_text(_default(field))
        assert action.setting_default == default, f"{option}: default shown {action.setting_default}"
        if kind is bool:
            assert isinstance(action, SettingFlagAction) and f"--no-{option[2:]}" in action.option_strings
            invocation = f"--[no-]{option[2:]}"
        else:
            assert isinstance(action, SettingAction) and action.metavar, option
            invocation = f"{option} {action.metavar}"
        mine = [line for line in lines if line.split()[:1] == [invocation.split()[0]]]
        assert len(mine) == 1, f"{option}: {len(mine)} lines start with it"
        line = mine[0]
        assert line.strip().startswith(invocation), f"{option}: {line}"
        assert line.split()[len(invocation.split())] == default, f"{option}: no default {default}: {line}"
        meaning = line.split(default, 1)[1].strip()
        assert len(meaning) > 10, f"{option}: no meaning: {line}"
        assert lines.index(line) + 1 == len(lines) or not lines[lines.index(line) + 1].startswith("   "), (
            f"{option}: its help goes on past one line at 100 columns"
        )
    assert "docs/settings.md" in printed


def test_agent_help_fits_in_100_columns_and_max_lines(monkeypatch):
    """`COLUMNS=100 nmpc-lbf agent --help` shows all of it on one screenful's worth of short lines."""
    _parser, printed = run_help(COMMANDS[("agent",)], [], monkeypatch, columns=100)
    lines = printed.rstrip("\n").splitlines()
    assert len(lines) <= MAX_AGENT_HELP_LINES, f"{len(lines)} lines"
    assert max(map(len, lines)) <= 100, max(lines, key=len)
    assert printed.startswith("usage: nmpc-lbf agent --robot ROBOT [--goal X Y [THETA]] [--OPTION ...]\n")


def test_placeholders_say_the_type_and_literals_list_their_choices():
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser)
    by_option = {a.option_strings[0]: a for a in parser._actions if a.option_strings}
    assert by_option["--horizon"].metavar == "INT" and by_option["--gamma"].metavar == "FLOAT"
    assert by_option["--q-weights"].metavar == "FLOAT,FLOAT,FLOAT"
    assert by_option["--layer-sizes"].metavar == "INT,..."
    assert by_option["--solver"].choices == ("ipopt", "rti")
    assert by_option["--solver"].metavar == "{ipopt,rti}"
    assert by_option["--barrier-source"].choices == ("learned", "scan", "none")
    with pytest.raises(SystemExit):
        parser.parse_args(["--solver", "fast"])


@pytest.mark.parametrize(
    "argv, value",
    [
        (["--allow-reverse"], True),
        (["--no-allow-reverse"], False),
        (["--allow-reverse", "false"], False),  # the old form, still accepted
        (["--allow-reverse=true"], True),
        ([], None),
    ],
)
def test_a_boolean_setting_is_a_flag_and_takes_the_old_form_too(argv, value):
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser)
    assert overrides_from_args(parser.parse_args(argv)).get("allow_reverse") is value
    for bad in (["--no-allow-reverse", "true"], ["--allow-reverse", "maybe"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_settings_flags_parse_back_to_the_same_settings():
    """The launcher's way of passing an [agent] table on: booleans become --name / --no-name."""
    overrides = {
        "allow_reverse": False,
        "safety_monitor": "true",  # text as well as TOML booleans
        "fit_check": False,
        "q_weights": [5.0, 5.0, 0.1],
        "state_bounds": None,
        "labeling": "paper",
        "horizon": 15,
        "lidar_offset": -1e-05,  # "-" first: argparse would take "-1e-05" for an option
        "planner_window": 6.0,
    }
    flags = settings_flags(overrides)
    assert "--lidar-offset=-1e-05" in flags
    assert "--no-allow-reverse" in flags and "--safety-monitor" in flags and "--no-fit-check" in flags
    assert "true" not in flags and "false" not in flags
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser)
    assert settings_from_args(parser.parse_args(flags)) == settings_from_overrides(overrides)
    bounds = settings_flags({"solver": "ipopt", "state_bounds": [-2, -1.5, 2, 1.5]})
    assert settings_from_args(parser.parse_args(bounds)).nmpc.state_bounds == (-2.0, -1.5, 2.0, 1.5)
    with pytest.raises(SettingsError, match="horizn"):
        settings_flags({"horizn": 3})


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
