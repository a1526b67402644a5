"""Shared fixtures: a real Zenoh router on a free loopback port, and processes that are always stopped."""

from __future__ import annotations

import signal
from pathlib import Path

from nmpc_lbf.process_tuning import single_threaded
from nmpc_lbf.processes import endpoint, free_port, nmpc_lbf_command, spawn, stop_all, wait_for_line

single_threaded()  # before any test loads numpy or torch: in-process episodes run as the agents do

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "deploy" / "scenarios"


def _interrupt(signum, frame) -> None:
    """SIGTERM as Ctrl-C: pytest then tears the running test's fixtures down, so the processes they
    started are stopped. Without it a SIGTERM to pytest (a CI job cancelled, `kill` of `.ci/run`'s
    pytest) left the test's router, recorder and agents running."""
    raise KeyboardInterrupt


def pytest_configure(config) -> None:
    signal.signal(signal.SIGTERM, _interrupt)


class Processes:
    """Spawns `nmpc-lbf` subcommands with logs under a folder; stops them all by PID at teardown."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs = []

    def start(self, name: str, *args: str, ready: str | None = None, timeout: float = 30.0):
        log = self.log_dir / f"{name}.log"
        proc = spawn(nmpc_lbf_command(*args), log)
        self.procs.append(proc)
        if ready is not None and not wait_for_line(log, ready, timeout, proc):
            raise RuntimeError(f"{name} did not say {ready!r} in {timeout} s:\n{self.log(name)}")
        return proc

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop_all(self) -> None:
        stop_all(self.procs)


@pytest.fixture
def processes(tmp_path):
    procs = Processes(tmp_path / "logs")
    try:
        yield procs
    finally:
        procs.stop_all()


@pytest.fixture
def router(processes) -> str:
    """Endpoint of a fresh `nmpc-lbf router` on a free 127.0.0.1 port."""
    ep = endpoint(free_port())
    processes.start("router", "router", "--listen", ep, ready="router ready")
    return ep


@pytest.fixture
def sdk(router, tmp_path, monkeypatch):
    """zenoh-ros2-sdk's session on the test's router: a client on 127.0.0.1, no scouting."""
    from zenoh_ros2_sdk.session import ZenohSession

    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", 'mode="client";scouting/multicast/enabled=false;listen/endpoints=[]')
    from rmw_oracles import sdk_registry

    sdk_registry(tmp_path / "msgs")
    ZenohSession._instance = None
    port = int(router.rsplit(":", 1)[1])
    session = ZenohSession.get_instance("127.0.0.1", port)
    try:
        yield session, port
    finally:
        session.close()
        ZenohSession._instance = None
