"""Stopping: stop_event_on_signals sets its Event whatever the main thread is doing, and a SIGTERM
to pytest stops what the running test started."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

PROGRAM = textwrap.dedent(
    """
    import os, random, signal, threading, time
    from nmpc_lbf.stop_signals import stop_event_on_signals

    for round in range(60):
        stop = stop_event_on_signals()
        delay = random.Random(round).uniform(0.0, 0.004)
        threading.Timer(delay, os.kill, (os.getpid(), signal.SIGINT)).start()
        while not stop.wait(0):  # the main thread is in and out of the Event's lock all the time
            pass
    print("all rounds stopped", flush=True)
    """
)


def test_a_signal_sets_the_event_while_the_main_thread_waits_on_it():
    # Setting the Event inside the handler deadlocked in about half of such rounds.
    done = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert "all rounds stopped" in done.stdout


def test_sigterm_to_pytest_stops_what_the_running_test_started(tmp_path):
    """A SIGTERM to pytest (a cancelled CI job) unwinds the running test's fixtures, so the router
    it started is stopped; before conftest turned SIGTERM into Ctrl-C it kept running."""
    tests = Path(__file__).resolve().parent
    argv = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(tests / "sigterm_probe.py")]
    probe = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=tests.parent)
    router_pid = None
    try:
        for line in probe.stdout:
            if line.startswith("router pid"):
                router_pid = int(line.split()[-1])
                break
        assert router_pid is not None, "the probe never started its router"
        probe.send_signal(signal.SIGTERM)
        probe.wait(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and _alive(router_pid):
            time.sleep(0.1)
        assert not _alive(router_pid), "the router outlived pytest's SIGTERM"
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait()
        if router_pid is not None and _alive(router_pid):
            os.kill(router_pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """Whether a process with this PID exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False
