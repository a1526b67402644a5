"""Argument types of the command line: finite numbers in a range, checked where argparse parses them.

`type=number(above=0)` makes `--step-timeout nan` (or inf, -1, 0, "abc") an argparse error: exit 2
and "argument --step-timeout: expected a finite number > 0, got 'nan'", never a traceback and
never a NaN that reaches a deadline (`now >= nan` is never true) or a queue timeout.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def number(
    *,
    above: float | None = None,
    minimum: float | None = None,
    maximum: float | None = None,
    integer: bool = False,
) -> Callable[[str], float | int]:
    """An argparse type: a finite number (an integer if `integer`) > above, >= minimum, <= maximum."""
    bounds = [f"> {above:g}" if above is not None else "", f">= {minimum:g}" if minimum is not None else ""]
    bounds.append(f"<= {maximum:g}" if maximum is not None else "")
    what = ("an integer" if integer else "a finite number") + "".join(f" {b}" for b in bounds if b)

    def parse(text: str) -> float | int:
        try:
            value = int(text) if integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or (above is not None and not value > above):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse's fallback message names it
    return parse


positive = number(above=0)
nonnegative = number(minimum=0)
port = number(minimum=0, maximum=65535, integer=True)
