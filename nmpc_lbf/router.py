"""`nmpc-lbf router`: a Zenoh router as a Python session in router mode."""

from __future__ import annotations

import argparse
import logging

import zenoh

from nmpc_lbf.processes import stop_event_on_signals
from nmpc_lbf.wire.session import DEFAULT_ENDPOINT, config_file, session_config

log = logging.getLogger("router")


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="nmpc-lbf router", description=__doc__)
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint to listen on (default %(default)s)")
    parser.add_argument("--connect", default=None, help="another router to connect to (multi-host)")
    parser.add_argument(
        "--config", default=None,
        help=f"Zenoh config file (default {config_file('router.json5')}); --listen overrides its listen endpoints",
    )
    return parser.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    stop = stop_event_on_signals()
    conf = session_config(args.connect, mode="router", listen=args.listen, file=args.config)
    with zenoh.open(conf) as session:
        log.info("router %s listening on %s", session.zid(), args.listen)
        print(f"router ready on {args.listen}", flush=True)
        stop.wait()
    log.info("router stopped")
    return 0
