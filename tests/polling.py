"""The tests' one way to wait for something that happens in another process or thread."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(
    condition: Callable[[], object],
    timeout: float = 10.0,
    what: str | Callable[[], str] = "",
    period: float = 0.05,
) -> None:
    """Poll `condition` until it is true; fail the test naming `what` after `timeout` seconds.

    `what` may be a function giving the text, called only on failure (to show the state then).
    """
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, (
            f"timed out after {timeout:.0f} s waiting for {(what() if callable(what) else what) or condition}"
        )
        time.sleep(period)
