"""Dev tool: the safety monitor, open loop, on a recording's scans and the commands that answered them.

python scripts/monitor_on_recording.py RUN.mcap ROBOT [--from S] [--to S] [--set monitor_margin=0.03 ...]

Prints, per answered scan in the window, the recorded command, the body's clearance and what the
monitor (robot_agent.safety_monitor) would have done. The robot did not feel that answer, so
this says where the monitor would have first acted, not what would have followed.
"""

from __future__ import annotations

import argparse
import sys

from nmpc_log.mcap_io import iter_messages

from nmpc_lbf.wire.codec import decode_recorded, stamp_key
from robot_agent.methods import method_settings
from robot_agent.ros_messages import scan_from_msg
from robot_agent.safety_monitor import SafetyMonitor


def answered_scans(path: str, robot: str, start: float, end: float) -> list[tuple[float, object, tuple]]:
    """(t, Scan, recorded command) for every scan of `robot` in [start, end] that a command answered."""
    scans, commands = {}, {}
    for m in iter_messages(path, keys=[f"{robot}/scan", f"{robot}/cmd_vel"]):
        msg = decode_recorded(m.data, m.typename, m.schema)
        if not hasattr(msg, "header"):
            continue  # a stampless Twist cannot be paired with its scan
        key = stamp_key(msg.header.stamp)
        if start <= key * 1e-9 <= end:
            if m.key.endswith("/scan"):
                scans[key] = scan_from_msg(msg)
            else:
                commands[key] = (msg.twist.linear.x, msg.twist.angular.z)
    return [(k * 1e-9, scans[k], commands[k]) for k in sorted(scans.keys() & commands.keys())]


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap")
    parser.add_argument("robot")
    parser.add_argument("--from", dest="start", type=float, default=0.0, help="first stamp, s (default: 0)")
    parser.add_argument("--to", dest="end", type=float, default=float("inf"), help="last stamp, s (default: the end)")
    parser.add_argument("--dt", type=float, default=0.05, help="the control period, s (default: 0.05)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="monitor settings")
    args = parser.parse_args(argv)
    overrides = dict(pair.split("=", 1) for pair in args.set)
    monitor = SafetyMonitor(method_settings("nmpc_lbf", overrides).monitor, args.dt)
    for t, scan, (v, w) in answered_scans(args.mcap, args.robot, args.start, args.end):
        verdict = monitor.check(scan, (v, w))
        print(
            f"{t:8.2f} s  command ({v:+.3f}, {w:+.3f})  clearance {verdict.clearance_m:.3f} m  "
            f"{verdict.action or '-':4}  scale {verdict.scale:.2f}"
        )
    print(f"{monitor.interventions} commands slowed or stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
