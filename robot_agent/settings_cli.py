"""The command line and the scenario's [agent] table, derived from the settings dataclasses
(robot_agent.settings): flat keys, --help, argparse options and TOML overrides.

- `add_settings_arguments(parser)` adds one `--name` option per leaf field (one line of help each:
  the first sentence of the field's docstring and its default; docs/settings.md has the reasons);
- `settings_from_args(args)` builds `ControllerSettings` back from the parsed namespace;
- `settings_from_overrides({"horizon": 20, ...})` applies a flat table of overrides and raises
  `SettingsError` naming any unknown key or bad value.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import math
import re
import textwrap
import typing
from typing import Any, Mapping

from robot_agent.settings import GROUPS, ControllerSettings
from robot_agent.settings_error import SettingsError


def _leaf_fields() -> dict[str, tuple[str | None, dataclasses.Field, Any]]:
    """Flat name -> (group or None, field, resolved type) for every leaf setting."""
    leaves: dict[str, tuple[str | None, dataclasses.Field, Any]] = {}
    top_hints = typing.get_type_hints(ControllerSettings)
    for f in dataclasses.fields(ControllerSettings):
        if f.name in GROUPS:
            cls = top_hints[f.name]
            hints = typing.get_type_hints(cls)
            for sub in dataclasses.fields(cls):
                if sub.name in leaves:
                    raise RuntimeError(f"setting name {sub.name!r} is not unique")
                leaves[sub.name] = (f.name, sub, hints[sub.name])
        else:
            leaves[f.name] = (None, f, top_hints[f.name])
    return leaves


#: Words that end in a full stop without ending the sentence ("e.g. 0.05", "Fox et al. 1997").
_ABBREVIATIONS = frozenset({"e.g", "i.e", "cf", "vs", "al", "approx", "eq", "eqs", "fig", "resp", "viz"})
#: A full stop (or ! or ?), closing quotes or brackets after it, then white space or the end.
_SENTENCE_END = re.compile(r"(?<!\.)[.!?](?!\.)[\"')\]]*(?=\s|$)")


def first_sentence(text: str) -> str:
    """The first sentence of `text`, white space collapsed: up to the first full stop that is
    followed by white space (so decimals such as 0.05 never end it) and does not close an
    abbreviation such as "e.g." or "i.e."; an ellipsis does not end it either."""
    text = " ".join(text.split())
    for match in _SENTENCE_END.finditer(text):
        word = text[: match.start()].rsplit(" ", 1)[-1].lstrip("(\"'[").lower()
        if word not in _ABBREVIATIONS:
            return text[: match.end()]
    return text


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The first sentence of the docstring written under each field of a dataclass (for --help)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = first_sentence(after.value.value)
    return docs


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


#: Upper bounds of the settings whose size sets an agent's memory or time: a scenario's [agent]
#: table or a command line must not make it allocate without end (horizon = 1e9 builds no NMPC).
MAXIMA = {
    "horizon": 1000,
    "samples_per_ray": 10_000,
    "epochs": 100_000,
    "startup_epochs_per_call": 100_000,
    "batch_size": 1 << 20,
    "replay_scans": 10_000,
    "eval_samples": 1 << 20,
    "fit_check_samples": 1 << 20,
    "max_iterations": 1_000_000,
    "track_slots": 256,
    "scan_max_returns": 16_384,
    "dwa_vx_samples": 1000,
    "dwa_vtheta_samples": 1000,
    "layer_sizes": 4096,  # neurons a layer
}
MAX_INTEGER = 10**9  # any other integer setting


def _checked_number(name: str, value: float | int) -> float | int:
    """value if finite and within MAXIMA (or MAX_INTEGER), else ValueError."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("expected a finite number")
    limit = MAXIMA.get(name, MAX_INTEGER if isinstance(value, int) else None)
    if limit is not None and value > limit:
        raise ValueError(f"expected at most {limit}")
    return value


def _coerce(name: str, kind: Any, value: Any) -> Any:
    """value converted to the field's type, or SettingsError naming the key."""
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            return None
        kind = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(kind), typing.get_args(kind)
    try:
        if origin is tuple:
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            items = list(value)
            item_types = args if (args and args[-1] is not Ellipsis) else (args[0],) * len(items)
            if len(items) != len(item_types):
                raise ValueError(f"expected {len(item_types)} values")
            return tuple(_coerce(name, t, v) for t, v in zip(item_types, items))
        if kind is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
                return value.lower() in ("true", "1", "yes", "on")
            raise ValueError("expected true or false")
        if kind is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError("expected an integer")
            return _checked_number(name, int(value))
        if kind is float:
            if isinstance(value, bool):
                raise ValueError("expected a number")
            return _checked_number(name, float(value))
        if kind is str:
            if not isinstance(value, str):
                raise ValueError("expected a string")
            return value
        if typing.get_origin(kind) is typing.Literal:
            if value not in typing.get_args(kind):
                raise ValueError(f"expected one of {typing.get_args(kind)}")
            return value
    except (TypeError, ValueError) as exc:
        raise SettingsError(f"setting {name!r}: bad value {value!r} ({exc})") from None
    return value


def _known_hint(key: str, leaves: Mapping[str, Any]) -> str:
    """The closest known setting names (one line: there are over a hundred), and where all are."""
    close = difflib.get_close_matches(str(key), list(leaves), n=3, cutoff=0.6)
    where = f"`nmpc-lbf agent --help` lists all {len(leaves)}"
    return f"did you mean {', '.join(close)}? ({where})" if close else where


def settings_from_overrides(overrides: Mapping[str, Any], base: ControllerSettings | None = None) -> ControllerSettings:
    """`base` (default: the defaults) with flat overrides {field name: value} applied.

    Raises SettingsError naming an unknown key or a value that is not of the field's type or
    fails the dataclass's own checks.
    """
    base = base or ControllerSettings()
    leaves = _leaf_fields()
    changes: dict[str | None, dict[str, Any]] = {}
    for key, value in overrides.items():
        if key not in leaves:
            raise SettingsError(f"unknown controller setting {key!r}; {_known_hint(key, leaves)}")
        group, f, kind = leaves[key]
        changes.setdefault(group, {})[key] = _coerce(key, kind, value)
    try:
        groups = {g: dataclasses.replace(getattr(base, g), **changes[g]) for g in GROUPS if g in changes}
        return dataclasses.replace(base, **groups, **changes.get(None, {}))
    except (TypeError, ValueError) as exc:
        names = ", ".join(sorted(k for c in changes.values() for k in c))
        raise SettingsError(f"controller settings {names}: {exc}") from None


def default_text(value: Any) -> str:
    """A setting's default as it would be written on the command line (true, 5.0,5.0,0.05, none)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return ",".join(default_text(v) for v in value)
    return value if isinstance(value, str) else repr(value)


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One `--field-name` option per leaf setting; unset options keep the dataclass default.

    Each option's help is one line: the first sentence of the field's docstring (what it is, its
    unit) and its default. The reasons for the defaults are in docs/settings.md.
    """
    group = parser.add_argument_group(
        "controller settings (the reasons for the defaults: docs/settings.md)",
        "each is also a key of a scenario's [agent] table",
    )
    top = typing.get_type_hints(ControllerSettings)
    for name, (owner, f, _kind) in _leaf_fields().items():
        doc = field_docs(top[owner] if owner else ControllerSettings).get(name, "").removesuffix(".")
        group.add_argument(
            "--" + name.replace("_", "-"),
            dest="setting_" + name,
            default=None,
            metavar="VALUE",
            help=f"{doc} (default: {default_text(_default(f))})".strip().replace("%", "%%"),
        )


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The flat overrides {name: text} given on a command line built with `add_settings_arguments`."""
    return {
        key[len("setting_") :]: value
        for key, value in vars(args).items()
        if key.startswith("setting_") and value is not None
    }


def settings_from_args(args: argparse.Namespace, base: ControllerSettings | None = None) -> ControllerSettings:
    """ControllerSettings from a namespace parsed with `add_settings_arguments` (over `base`)."""
    return settings_from_overrides(overrides_from_args(args), base)
