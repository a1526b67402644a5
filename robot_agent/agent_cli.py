"""`nmpc-lbf agent --robot NAME --goal X Y [THETA] [--method NAME]`: the agent's command line.

Flags become the node's settings (robot_agent.node.NodeSettings) and the controller's overrides
(robot_agent.settings_cli); then it builds the controller of `--method` (robot_agent.methods),
runs robot_agent.node.AgentNode around it until SIGINT/SIGTERM, brakes and exits 0. Bad
arguments exit 2.
"""

from __future__ import annotations

from nmpc_lbf.process_tuning import single_threaded

single_threaded()  # the entry point: before numpy or torch load their thread pools (N agents share the cores)

import argparse  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from nmpc_lbf.arguments import positive  # noqa: E402
from nmpc_lbf.process_tuning import freeze_heap  # noqa: E402
from nmpc_lbf.stop_signals import stop_event_on_signals  # noqa: E402
from nmpc_lbf.wire.forms import add_wire_arguments  # noqa: E402
from nmpc_lbf.wire.keys import RobotKeys, add_key_prefix_argument  # noqa: E402
from nmpc_lbf.wire.limits import SizeLimitError, add_size_limit_argument, parse_size_limits  # noqa: E402
from nmpc_lbf.wire.session import add_config_argument, add_connect_argument, endpoint_of, open_session  # noqa: E402
from robot_agent.node import AgentNode, NodeSettings  # noqa: E402
from robot_agent.ros_messages import CMD_VEL_TYPES  # noqa: E402

log = logging.getLogger("agent")


def parse_goal(values: list[str]) -> tuple[float, ...]:
    """--goal's 2 or 3 finite numbers X Y [THETA]; ArgumentTypeError naming what was given."""
    try:
        goal = tuple(float(v) for v in values)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--goal takes numbers X Y [THETA], got {' '.join(values)}") from None
    if len(goal) not in (2, 3) or not all(math.isfinite(v) for v in goal):
        raise argparse.ArgumentTypeError(f"--goal takes 2 or 3 finite numbers X Y [THETA], got {' '.join(values)}")
    return goal


#: `nmpc-lbf agent --help`'s description (docs/architecture.md has the details).
#: Each line is one paragraph, filled to the terminal's width (settings_cli.SettingsHelpFormatter).
HELP_DESCRIPTION = "One robot's controller: ROBOT/scan, odom, goal_pose, clock -> cmd_vel, nmpc/*. Exit 0, 2: usage."


def build_parser() -> argparse.ArgumentParser:
    from robot_agent.methods import DEFAULT_METHOD, METHODS
    from robot_agent.settings_cli import SettingsHelpFormatter, add_settings_arguments

    parser = argparse.ArgumentParser(
        prog="nmpc-lbf agent",
        usage="%(prog)s --robot ROBOT [--goal X Y [THETA]] [--OPTION ...]",
        description=HELP_DESCRIPTION,
        formatter_class=SettingsHelpFormatter,
    )
    parser.add_argument("--robot", required=True, help="robot name: the agent uses only the keys under ROBOT/")
    parser.add_argument(
        "--goal",
        nargs="+",
        metavar="X Y [THETA]",
        help="axle centre's goal (odometry frame, m, rad); or ROBOT/goal_pose",
    )
    add_connect_argument(parser)
    add_config_argument(parser)
    parser.add_argument(
        "--method",
        choices=METHODS,
        default=DEFAULT_METHOD,
        help="the controller (default: %(default)s)",
    )
    d = NodeSettings(robot="x")
    parser.add_argument(
        "--stale-after",
        type=positive,
        default=d.stale_after_s,
        metavar="S",
        help="skip observations older than this behind `clock`, s (default: %(default)s)",
    )
    parser.add_argument(
        "--cmd-vel-type",
        choices=sorted(CMD_VEL_TYPES),
        default=d.cmd_vel_type,
        help="twist for a Humble TurtleBot3 (default: %(default)s)",
    )
    parser.add_argument(
        "--pair-tolerance",
        type=float,
        default=d.pair_tolerance_s,
        metavar="S",
        help="skip a scan without odometry within S s of it (default: %(default)s)",
    )
    parser.add_argument(
        "--input-wait",
        type=positive,
        default=d.input_wait_s,
        metavar="S",
        help="a tick's wait for a due scan and odometry, s (default: %(default)s)",
    )
    add_key_prefix_argument(parser)
    add_wire_arguments(parser)
    add_size_limit_argument(parser)
    add_settings_arguments(parser, "controller settings over --method's, also [agent] keys (why: docs/settings.md)")
    return parser


def node_settings_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[NodeSettings, dict]:
    """The node's settings and the controller's overrides from parsed arguments; a bad value is a
    usage error (parser.error: exit 2)."""
    try:
        goal = parse_goal(args.goal) if args.goal else None
        RobotKeys(args.robot)
        size_limits = tuple(parse_size_limits(args.size_limit).items())
    except (argparse.ArgumentTypeError, SizeLimitError, ValueError) as exc:
        parser.error(str(exc))
    if not args.pair_tolerance >= 0:
        parser.error("--pair-tolerance must be >= 0")
    from robot_agent.methods import method_settings
    from robot_agent.settings_cli import overrides_from_args
    from robot_agent.settings_error import SettingsError

    overrides = overrides_from_args(args)
    try:
        method_settings(args.method, overrides)
    except SettingsError as exc:
        parser.error(str(exc))
    settings = NodeSettings(
        robot=args.robot,
        goal=goal,
        connect=endpoint_of(args.connect, args.config),
        config=args.config,
        stale_after_s=args.stale_after,
        cmd_vel_type=args.cmd_vel_type,
        pair_tolerance_s=args.pair_tolerance,
        input_wait_s=args.input_wait,
        key_prefix=args.key_prefix,
        size_limits=size_limits,
        wire=args.wire,
        domain_id=args.domain_id,
    )
    return settings, overrides


def main(argv: list[str]) -> int:
    """`nmpc-lbf agent`: build the controller, run the node until SIGINT/SIGTERM, leave with 0."""
    parser = build_parser()
    args = parser.parse_args(argv)
    settings, overrides = node_settings_from_args(parser, args)
    goal = settings.goal
    from robot_agent.methods import build_controller

    stop = stop_event_on_signals()

    # No torch here: the barrier learns in a process of its own, which sets torch to one thread
    # (robot_agent.learner_process); an agent without it saves 200 MB and 2 s of start-up.
    t0 = time.perf_counter()
    # the barrier learns in a process of its own, beside the solve (robot_agent.learner_process)
    controller = build_controller(args.method, overrides, goal=goal, learner_process=True)
    freeze_heap()
    log.info("%s: %s controller built in %.2f s (goal %s)", args.robot, args.method, time.perf_counter() - t0, goal)
    if stop.is_set():
        controller.close()
        return 0
    try:
        with open_session(settings.connect, file=settings.config) as session:
            node = AgentNode(session, controller, settings)
            node.start()
            # the session line first: a reader of the log who saw "agent ready" finds it there
            log.info("%s: session %s connected to %s", args.robot, session.zid(), settings.connect)
            print("agent ready", flush=True)
            try:
                while not stop.wait(5.0):
                    pass
            finally:
                node.shutdown()
                log.info("%s: stopped after %d control steps", args.robot, node.steps)
    finally:
        controller.close()
    exit_now(0)
    return 0


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: destroying the CasADi solver takes about 1 s,
    which would blow the launcher's 2 s Ctrl-C budget, and nothing is left to clean up here."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
