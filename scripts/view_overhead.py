"""Dev tool: what `nmpc-lbf run --view` costs a lockstep run (docs/decisions.md, "Live view").

python scripts/view_overhead.py deploy/scenarios/scenario2_four_robots.toml --runs 3 --out /tmp/view_overhead

Runs the scenario `--runs` times without and with `--view`, interleaved (plain, view, view, plain,
...) so that a change in the machine's load hits both alike. During a --view run a Foxglove
WebSocket client (tests/test_view.py's, the protocol only) subscribes to every channel the viewer
advertises, so the viewer does all its work (every channel forwarded, barrier maps rendered).
Prints one JSON line per run: the run's wall time (summary.json), the launcher's whole wall time,
the CPU seconds of the run's processes (all children, reaped), the viewer's own CPU seconds; then
the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_view import SUBPROTOCOLS, FoxgloveClient  # noqa: E402

from nmpc_lbf.processes import free_port, nmpc_lbf_command  # noqa: E402


def subscribe_everything(port: int, stop: threading.Event, stats: dict) -> None:
    """Connect to the viewer, subscribe to each channel as it is advertised, drain the frames."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + 300
    while not stop.is_set():
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=2)
            break
        except OSError:
            if time.monotonic() > deadline:
                return
            time.sleep(0.2)
    else:
        return
    with ws:
        client = FoxgloveClient(ws)
        frames = 0
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the viewer stopped
                break
            frames += 1
            if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                subscriptions = []
                for channel in json.loads(frame)["channels"]:
                    client.channels[channel["id"]] = channel
                    sub_id = len(client.subscription_of) + 1
                    client.subscription_of[sub_id] = channel["id"]
                    subscriptions.append({"id": sub_id, "channelId": channel["id"]})
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        stats["frames"] = frames
        stats["channels"] = len(client.channels)


def viewer_cpu(port: int, stop: threading.Event, stats: dict) -> None:
    """The viewer process's CPU seconds, sampled until it exits."""
    import psutil

    proc = None
    while not stop.is_set():
        if proc is None:
            proc = next(
                (p for p in psutil.process_iter(["cmdline"]) if {"view", str(port)} <= set(p.info["cmdline"] or [])),
                None,
            )
        else:
            try:
                t = proc.cpu_times()
            except psutil.Error:
                return
            stats["viewer_cpu_s"] = round(t.user + t.system, 2)
        time.sleep(0.5)


def one_run(scenario: str, out: Path, view: bool) -> dict:
    cmd = nmpc_lbf_command("run", scenario, "--out", str(out), "--quiet")
    stop, stats, threads = threading.Event(), {}, []
    if view:
        port = free_port()
        cmd += ["--view", "--view-port", str(port)]
        threads = [
            threading.Thread(target=target, args=(port, stop, stats), daemon=True)
            for target in (subscribe_everything, viewer_cpu)
        ]
    for thread in threads:
        thread.start()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    code = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
    total = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    stop.set()
    for thread in threads:
        thread.join(5)
    summary = json.loads((out / "summary.json").read_text())
    return dict(
        view=view,
        exit=code,
        wall_s=summary["wall_time_s"],
        total_s=round(total, 2),
        run_cpu_s=round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 1),
        sim_s=summary["sim_time_s"],
        **stats,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario")
    parser.add_argument("--runs", type=int, default=3, help="runs with and without --view (default %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/view_overhead"))
    args = parser.parse_args()
    rows = []
    print(json.dumps({"load": os.getloadavg()}), flush=True)
    for i in range(args.runs):
        for view in (False, True) if i % 2 == 0 else (True, False):
            row = one_run(args.scenario, args.out / f"{'view' if view else 'plain'}{i}", view)
            rows.append(row)
            print(json.dumps(dict(row, load=os.getloadavg()[0])), flush=True)
    for view in (False, True):
        mine = [r for r in rows if r["view"] == view]
        medians = {k: statistics.median(r[k] for r in mine) for k in ("wall_s", "total_s", "run_cpu_s")}
        print(json.dumps({"view": view, "median": medians}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
