"""Run by tests/test_processes.py in a pytest of its own (not collected: no test_ prefix): starts
a router through the `router` fixture, prints its PID and waits to be sent SIGTERM."""

from __future__ import annotations

import time


def test_wait_with_a_router(processes, router):
    print(f"router pid {processes.procs[0].pid}", flush=True)
    time.sleep(120)
