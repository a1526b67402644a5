"""`nmpc-lbf run SCENARIO --out DIR [--method NAME]`: one run of a scenario, every component its own OS process.

Order: validate the scenario and its [agent] overrides (nothing is started if they are bad),
pick a free 127.0.0.1 port, then start the router, the recorder (DIR/run.mcap), one agent per
robot (its name, its goal, the [agent] overrides and --method as flags; never the scenario file)
and last the world (--wait-agents), waiting for each one's "<name> ready" line. Logs:
DIR/logs/<name>.log. With --view, `nmpc-lbf view` (Foxglove WebSocket on 127.0.0.1:--view-port)
starts after the recorder and is stopped with it. --cmd-vel-type twist makes the agents publish,
and the world and the recorder take, geometry_msgs/msg/Twist on cmd_vel (a TurtleBot3 on Humble).
--key-prefix NS puts every key of the run under NS/ (NS/tb3_1/scan, NS/clock: a zenoh-bridge-ros2dds
namespace), for every process, the access rules and the recording's topics. --size-limit KEY=BYTES
(repeatable) is passed to every process that takes messages: agents, world, recorder and viewer.
--real-time-factor F (realtime only; refused with lockstep) goes to the world, which then steps
every dt/F of wall time; the default --timeout-wall scales with 1/F.

While it runs, one progress line (simulation time, robots at goal, collisions, steps/s) from the
launcher's own subscription to `clock` and `world/events`. The run ends when the world reports
run_finished (or exits), on --timeout-wall, when a child process dies, or on Ctrl-C. Then the
agents and the world are stopped, the recorder last (so the MCAP has the end), each by PID with
SIGTERM and SIGKILL after a grace period; the report (DIR/summary.json, DIR/plots/) is computed
from DIR/run.mcap and a table printed, and DIR/rosbag2/ (metadata.yaml beside the .mcap) is
written for `ros2 bag info/play`. Ctrl-C stops every process within about 1 s and skips
the report (the MCAP is complete; `nmpc-lbf report DIR/run.mcap --out DIR` makes it later).

Access control (unless --insecure): the router runs with user/password authentication and
access rules (nmpc_lbf.secure); every process connects with its own identity, a Zenoh client
config with fresh random credentials in DIR/secrets/<process>.json5 (mode 0600, passed as
--config, never logged). A robot's agent may then publish only <robot>/cmd_vel and
<robot>/nmpc/**, declare <robot>/agent, and subscribe only <robot>/{scan,odom,goal_pose} and clock.

exit codes (the first that applies):
  0    every robot reached its goal, no collision
  130  interrupted (Ctrl-C / SIGTERM)
  5    a process crashed (exited unasked, or never became ready); the tail of its log is printed
  3    a collision
  4    timeout: simulation duration (world.duration) or --timeout-wall passed before every goal
  1    any other failure (for example a robot not at its goal when the world stopped)
  2    bad arguments or an invalid scenario (nothing was started)
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from nmpc_lbf_deploy.progress import RunMonitor, progress_line

from nmpc_lbf.arguments import port, positive
from nmpc_lbf.processes import endpoint, free_port, kill_group, nmpc_lbf_command, spawn, stop_all
from nmpc_lbf.secure import RunSecrets, identities, write_run_secrets
from nmpc_lbf.shipped import SCENARIOS, argument_type
from nmpc_lbf.stop_signals import stop_event_on_signals
from nmpc_lbf.wire.forms import WireForm, add_wire_arguments
from nmpc_lbf.wire.keys import add_key_prefix_argument
from nmpc_lbf.wire.limits import SizeLimitError, add_size_limit_argument, parse_size_limits
from nmpc_lbf.wire.session import open_session
from world_server.server import ServerSettings, add_real_time_factor_argument, real_time_factor_error

log = logging.getLogger("launch")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_COLLISION = 3
EXIT_TIMEOUT = 4
EXIT_CRASH = 5
EXIT_INTERRUPTED = 130


class LaunchError(Exception):
    """A problem found before anything was started; the message says what to fix."""


@dataclass(frozen=True)
class LaunchSettings:
    scenario: Path
    out: Path
    mode: str | None = None  # None: the scenario's world.mode
    real_time_factor: float = 1.0  # realtime: the world steps every dt / factor of wall time
    timeout_wall: float | None = None  # s; None: 20 x world.duration / real_time_factor + 60
    quiet: bool = False
    step_timeout: float = ServerSettings.step_timeout  # lockstep: s the world waits for a live agent's command
    ready_timeout: float = 180.0  # s a process may take to print its ready line
    stop_grace: float = 3.0  # s between SIGTERM and SIGKILL when the run ended normally
    interrupt_grace: float = 0.8  # s between SIGTERM and SIGKILL after Ctrl-C (all must stop within 2 s)
    progress_period: float = 5.0  # s between plain progress lines when stdout is not a terminal
    method: str = "nmpc_lbf"  # every agent's controller (robot_agent.methods.METHODS)
    realism: str | None = None  # the world's realism profile; None: the scenario's world.realism
    insecure: bool = False  # True: no authentication, no access control (anyone on the router may do anything)
    view: bool = False  # also start `nmpc-lbf view` (Foxglove WebSocket server)
    view_port: int = 8765  # its port on 127.0.0.1
    cmd_vel_type: str = "twist_stamped"  # or "twist": what the agents publish and the world takes on cmd_vel
    key_prefix: str = ""  # every key under key_prefix/ (a checked nmpc_lbf.wire.keys.key_prefix)
    wire: str = "bridge"  # the wire form of every process (nmpc_lbf.wire.forms): bridge keys or rmw_zenoh's
    domain_id: int = 0  # the ROS domain of the rmw_zenoh form
    size_limits: tuple[str, ...] = ()  # --size-limit KEY=BYTES items, for every process on the wire


@dataclass(frozen=True)
class Plan:
    """What will be started: the validated scenario and each agent's command-line flags."""

    scenario: object  # world_server.scenario_types.Scenario
    mode: str
    agent_args: dict  # robot name -> list of flags


def agent_flags(overrides: dict) -> list[str]:
    """The agent's command-line flags for flat [agent] overrides (robot_agent.settings_cli.settings_flags:
    `--name VALUE`, `--name` / `--no-name` for a boolean)."""
    from robot_agent.settings_cli import settings_flags

    return settings_flags(overrides)


def plan_run(scenario_path: Path, mode: str | None, method: str = "nmpc_lbf", realism: str | None = None) -> Plan:
    """Validate everything that can be checked before starting a process; LaunchError if bad.
    `method` (robot_agent.methods) is passed to every agent, the [agent] overrides on top of it;
    `realism` replaces the scenario's profile (the agents get its LiDAR offset, as a robot's TF would)."""
    from robot_agent.methods import method_settings
    from robot_agent.settings_error import SettingsError
    from world_server.scenario import ScenarioError, agent_realism, load_scenario

    if not scenario_path.is_file():
        raise LaunchError(f"scenario file {scenario_path} does not exist")
    try:
        scenario = load_scenario(scenario_path, realism)
    except ScenarioError as exc:
        raise LaunchError(str(exc)) from None
    overrides = dict(scenario.agent)
    world_dt = scenario.world.dt
    if "dt" in overrides:
        try:
            agent_dt = float(overrides["dt"])
        except (TypeError, ValueError):
            raise LaunchError(f"{scenario_path}: [agent] dt: expected a number, got {overrides['dt']!r}") from None
        if not abs(agent_dt - world_dt) <= 1e-12:  # NaN too
            raise LaunchError(f"{scenario_path}: [agent] dt = {overrides['dt']} must equal [world] dt = {world_dt}")
    overrides.setdefault("dt", world_dt)
    overrides = {**agent_realism(scenario), **overrides}
    try:
        method_settings(method, overrides)
    except (SettingsError, ValueError) as exc:
        raise LaunchError(f"{scenario_path}: [agent]: {exc}") from None
    flags = [*agent_flags(overrides), "--method", method]
    agent_args = {}
    for robot in scenario.robots:
        agent_args[robot.name] = ["--robot", robot.name, "--goal", *(repr(float(g)) for g in robot.goal), *flags]
    return Plan(scenario=scenario, mode=mode or scenario.world.mode, agent_args=agent_args)


@dataclass
class Child:
    name: str
    role: str  # router | recorder | viewer | agent | world
    proc: subprocess.Popen
    log: Path

    def tail(self, lines: int = 15) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return "\n".join("    " + line for line in text.splitlines()[-lines:])


class Launch:
    """One run: start, watch, stop, report."""

    def __init__(self, plan: Plan, settings: LaunchSettings, interrupted: threading.Event):
        self.plan = plan
        self.settings = settings
        self.interrupted = interrupted
        self.out = settings.out
        self.logs = self.out / "logs"
        self.mcap = self.out / "run.mcap"
        self.children: list[Child] = []
        self.endpoint = endpoint(free_port())
        self.form = WireForm(settings.wire, settings.domain_id, settings.key_prefix)
        self.monitor = RunMonitor([r.name for r in plan.scenario.robots], form=self.form)
        self.session = None
        self.secrets: RunSecrets | None = None  # DIR/secrets/: each process's identity
        self.crashed: list[Child] = []
        self.end_reason = ""
        self.wall_start = time.monotonic()
        self.tty = sys.stdout.isatty()

    # -- starting ------------------------------------------------------------------------------
    def prepare_out(self) -> None:
        self.logs.mkdir(parents=True, exist_ok=True)
        for old in [self.mcap, self.out / "summary.json", *self.logs.glob("*.log")]:
            old.unlink(missing_ok=True)
        copy = self.out / "scenario.toml"
        if not (copy.exists() and copy.samefile(self.settings.scenario)):  # `run DIR/scenario.toml --out DIR`
            shutil.copyfile(self.settings.scenario, copy)

    def identity(self, name: str) -> Path | None:
        """The Zenoh config file `name` connects with (the router's own for "router"); None if insecure."""
        if self.secrets is None:
            return None
        return self.secrets.router if name == "router" else self.secrets.client(name)

    def spawn(self, name: str, role: str, *args: str) -> Child:
        log_path = self.logs / f"{name}.log"
        if self.secrets is not None:
            args = (*args, "--config", str(self.identity(name)))
        child = Child(name, role, spawn(nmpc_lbf_command(*args), log_path), log_path)
        self.children.append(child)
        return child

    def wait_ready(self, children: list[Child], text: str) -> bool:
        """Wait for each child's ready line; False (and self.crashed set) if one dies or is late."""
        deadline = time.monotonic() + self.settings.ready_timeout
        waiting = list(children)
        while waiting:
            if self.interrupted.is_set():
                return False
            for child in list(waiting):
                if child.log.exists() and text in child.log.read_text(errors="replace"):
                    waiting.remove(child)
                elif child.proc.poll() is not None:
                    self.crashed.append(child)
                    return False
            if time.monotonic() > deadline:
                self.crashed.extend(waiting)
                log.error("%s not ready within %.0f s", ", ".join(c.name for c in waiting), self.settings.ready_timeout)
                return False
            time.sleep(0.05)
        return True

    def start(self) -> bool:
        s, scenario = self.settings, self.plan.scenario
        factor = "" if s.real_time_factor == 1.0 else f" x{s.real_time_factor:g}"
        self.say(
            f"run {scenario.world.name}: {len(scenario.robots)} robot(s), {self.plan.mode}{factor}, "
            f"router {self.endpoint}, output {self.out}"
        )
        if not s.insecure:
            robots = [r.name for r in scenario.robots]
            self.secrets = write_run_secrets(self.out / "secrets", robots, self.endpoint, s.key_prefix, self.form)
        router = self.spawn("router", "router", "router", "--listen", self.endpoint)
        if not self.wait_ready([router], "router ready"):
            return False
        self.session = open_session(self.endpoint, file=self.identity("launcher"))
        self.monitor.attach(self.session)
        wire_flags = ["--cmd-vel-type", s.cmd_vel_type]
        if s.key_prefix:  # every process on the wire, the same prefix
            wire_flags += ["--key-prefix", s.key_prefix]
        wire_flags += self.form.flags()  # and the same wire form
        for item in s.size_limits:  # and the same size limits
            wire_flags += ["--size-limit", item]
        recorder = self.spawn(
            "recorder", "recorder", "record", "--out", str(self.mcap), "--connect", self.endpoint, *wire_flags
        )
        if not self.wait_ready([recorder], "recorder ready"):
            return False
        if s.view:
            viewer = self.spawn(
                "view", "viewer", "view", "--connect", self.endpoint, "--port", str(s.view_port), *wire_flags
            )
            if not self.wait_ready([viewer], "view ready"):
                return False
            self.say(f"live view: Foxglove, open connection ws://127.0.0.1:{s.view_port}")
        agents = [
            self.spawn(name, "agent", "agent", *args, "--connect", self.endpoint, *wire_flags)
            for name, args in self.plan.agent_args.items()
        ]
        if not self.wait_ready(agents, "agent ready"):
            return False
        world = self.spawn(
            "world",
            "world",
            "world",
            str(s.scenario),
            "--connect",
            self.endpoint,
            "--mode",
            self.plan.mode,
            "--wait-agents",
            str(s.ready_timeout),
            "--step-timeout",
            str(s.step_timeout),
            "--real-time-factor",
            repr(float(s.real_time_factor)),
            *(["--realism", s.realism] if s.realism else []),
            *wire_flags,
        )
        self.world = world
        return self.wait_ready([world], "world ready")

    # -- watching ------------------------------------------------------------------------------
    def default_timeout_wall(self) -> float:
        """20 x the wall time the simulation duration takes at the real-time factor, plus 60 s
        to start: lockstep may run well below real time, a loaded realtime world falls behind."""
        return 20 * self.plan.scenario.world.duration / self.settings.real_time_factor + 60

    def watch(self) -> None:
        duration = self.plan.scenario.world.duration
        timeout = self.settings.timeout_wall or self.default_timeout_wall()
        dt = self.plan.scenario.world.dt
        next_line = 0.0
        while True:
            now = time.monotonic()
            if self.interrupted.is_set():
                self.end_reason = "interrupted"
                break
            if self.monitor.finished.is_set():
                self.end_reason = "finished"
                try:
                    self.world.proc.wait(5.0)  # it lingers so the recorder gets the end
                except subprocess.TimeoutExpired:
                    pass
                break
            dead = [c for c in self.children if c.proc.poll() is not None]
            if any(c is self.world and c.proc.returncode == 0 for c in dead):
                self.end_reason = "world exited"
                break
            if dead:
                self.crashed.extend(dead)
                self.end_reason = "crash"
                break
            if now - self.wall_start > timeout:
                self.end_reason = "wall timeout"
                break
            if not self.settings.quiet:
                if self.tty:
                    self.progress("\r" + progress_line(self.monitor, dt, duration, now - self.wall_start) + "  ")
                elif now >= next_line:
                    self.progress(progress_line(self.monitor, dt, duration, now - self.wall_start) + "\n")
                    next_line = now + self.settings.progress_period
            time.sleep(0.2)
        if not self.settings.quiet:
            line = progress_line(self.monitor, dt, duration, time.monotonic() - self.wall_start)
            self.progress(("\r" if self.tty else "") + line + "\n")

    def progress(self, text: str) -> None:
        sys.stdout.write(text)
        sys.stdout.flush()

    def say(self, text: str) -> None:
        if not self.settings.quiet:
            print(text, flush=True)

    # -- stopping ------------------------------------------------------------------------------
    def stop(self) -> None:
        """Agents and world first, then the recorder (so the MCAP gets the end), then the router."""
        grace = self.settings.interrupt_grace if self.interrupted.is_set() else self.settings.stop_grace
        roles = ("agent", "world", "recorder", "viewer", "router")
        by_role = {role: [c.proc for c in self.children if c.role == role] for role in roles}
        unexpected = {id(c.proc) for c in self.crashed}
        stop_all(by_role["agent"] + by_role["world"], timeout=grace)
        stop_all(
            by_role["recorder"] + by_role["viewer"], timeout=max(grace, 1.0) if self.interrupted.is_set() else 10.0
        )
        if self.session is not None:
            self.monitor.detach()
            self.session.close()
            self.session = None
        stop_all(by_role["router"], timeout=0.3 if self.interrupted.is_set() else grace)
        for child in self.children:
            if id(child.proc) not in unexpected and child.proc.returncode not in (0, None):
                log.warning("%s did not stop cleanly (exit %s)", child.name, child.proc.returncode)

    def kill_everything(self) -> None:
        for child in self.children:
            kill_group(child.proc)

    # -- result --------------------------------------------------------------------------------
    def report(self) -> dict | None:
        from nmpc_log.report import result_table, write_report

        if not self.mcap.exists():
            print(f"no recording at {self.mcap}", file=sys.stderr)
            return None
        if self.interrupted.is_set():  # a user who pressed Ctrl-C wants out now
            print(
                f"interrupted: recording in {self.mcap}; `nmpc-lbf report {self.mcap} --out {self.out}` "
                "gives its summary and plots",
                flush=True,
            )
            return None
        try:
            summary = write_report(self.mcap, self.out)
        except Exception as exc:  # noqa: BLE001 - report what we can
            log.exception("report failed: %s", exc)
            return None
        print(result_table(summary), flush=True)
        try:
            from nmpc_log.rosbag2 import FOLDER_NAME, export_rosbag2

            export_rosbag2(self.mcap, self.out / FOLDER_NAME)
        except Exception as exc:  # noqa: BLE001 - the MCAP and the summary are what matter
            log.warning("could not write %s: %r", self.out / "rosbag2", exc)
        print(
            f"wrote {self.mcap}, {self.out / 'summary.json'}, {self.out / 'plots'}/, logs in {self.logs}/", flush=True
        )
        return summary

    def exit_code(self, summary: dict | None) -> int:
        state = self.monitor.snapshot()
        if self.end_reason == "interrupted":
            return EXIT_INTERRUPTED
        if self.crashed:
            return EXIT_CRASH
        collisions = summary["collisions"] if summary else 0
        if collisions or state.collisions:
            return EXIT_COLLISION
        if summary and summary["success"] and self.end_reason in ("finished", "world exited"):
            return EXIT_OK
        if state.finished == "timeout" or self.end_reason == "wall timeout":
            return EXIT_TIMEOUT
        return EXIT_FAILED

    def explain(self, code: int) -> None:
        for child in self.crashed:
            rc = child.proc.returncode
            status = f"exited with {rc}" if rc is not None else "never became ready"
            print(f"{child.role} {child.name} {status}; last lines of {child.log}:\n{child.tail()}", file=sys.stderr)
        text = {
            EXIT_OK: "success: every robot at its goal, no collision",
            EXIT_INTERRUPTED: "interrupted",
            EXIT_CRASH: "failed: a process crashed",
            EXIT_COLLISION: "failed: collision",
            EXIT_TIMEOUT: "failed: timeout "
            f"({self.end_reason if self.end_reason == 'wall timeout' else 'simulation duration'})",
            EXIT_FAILED: f"failed ({self.end_reason or 'did not start'})",
        }[code]
        print(f"result: {text} (exit {code})", flush=True)


#: `nmpc-lbf run --help`'s description (the module docstring has the order, the logs and the security).
HELP_DESCRIPTION = """\
One run of a scenario, every component its own process: router, recorder, one
agent per robot (the scenario's [agent] table as flags), world (and --view).
Writes DIR/run.mcap, DIR/summary.json, DIR/plots/, DIR/rosbag2/, DIR/logs/
and, unless --insecure, DIR/secrets/ (an identity per process); prints a result
table.

exit codes (the first that applies):
  0    every robot reached its goal, no collision
  130  interrupted (Ctrl-C / SIGTERM)
  5    a process crashed (exited unasked, or never became ready)
  3    a collision
  4    timeout: world.duration or --timeout-wall passed before every goal
  1    any other failure (e.g. a robot not at its goal when the world stopped)
  2    bad arguments or an invalid scenario (nothing was started)"""


def parse_args(argv: list[str]) -> LaunchSettings:
    from robot_agent.methods import DEFAULT_METHOD, METHODS
    from world_server.realism import PROFILES as REALISM_PROFILES

    parser = argparse.ArgumentParser(
        prog="nmpc-lbf run", description=HELP_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "scenario",
        type=argument_type(SCENARIOS),
        help="scenario file (TOML) or the name of a shipped one, e.g. scenario2_four_robots",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder: run.mcap, summary.json, plots/, logs/")
    parser.add_argument(
        "--mode", choices=("lockstep", "realtime"), default=None, help="clock mode (default: the scenario's world.mode)"
    )
    parser.add_argument(
        "--timeout-wall",
        type=positive,
        default=None,
        metavar="S",
        help="stop after S s of wall time (default: 20 x world.duration / --real-time-factor + 60)",
    )
    add_real_time_factor_argument(parser)
    parser.add_argument(
        "--step-timeout",
        type=positive,
        default=LaunchSettings.step_timeout,
        metavar="S",
        help="lockstep: s the world waits for each live agent's command (default: %(default)s)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line, only the result")
    parser.add_argument(
        "--method", choices=METHODS, default=DEFAULT_METHOD, help="every agent's controller (default: %(default)s)"
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="no authentication or access control for anyone reaching the router (default: an identity per process)",
    )
    parser.add_argument(
        "--view", action="store_true", help="also start `nmpc-lbf view`: the live run in Foxglove (ws://127.0.0.1:PORT)"
    )
    parser.add_argument(
        "--view-port",
        type=port,
        default=LaunchSettings.view_port,
        metavar="PORT",
        help="the viewer's WebSocket port (default: %(default)s)",
    )
    parser.add_argument(
        "--realism",
        choices=sorted(REALISM_PROFILES),
        default=None,
        help="the world's realism profile: tb3_burger is a 5 Hz noisy LiDAR, 30 Hz odometry, a slow base "
        "(default: the scenario's)",
    )
    parser.add_argument(
        "--cmd-vel-type",
        choices=("twist_stamped", "twist"),
        default=LaunchSettings.cmd_vel_type,
        help="cmd_vel message of every process: TwistStamped, or Twist (Humble TurtleBot3) (default: %(default)s)",
    )
    add_key_prefix_argument(parser)
    add_wire_arguments(parser)
    add_size_limit_argument(parser)
    args = parser.parse_args(argv)
    try:
        parse_size_limits(args.size_limit)
    except SizeLimitError as exc:
        parser.error(str(exc))
    if args.timeout_wall is not None and args.timeout_wall <= 0:
        parser.error("--timeout-wall must be > 0")
    if args.step_timeout <= 0:
        parser.error("--step-timeout must be > 0")
    if args.mode is not None and (error := real_time_factor_error(args.mode, args.real_time_factor)):
        parser.error(error)
    return LaunchSettings(
        insecure=args.insecure,
        scenario=args.scenario,
        out=args.out,
        mode=args.mode,
        real_time_factor=float(args.real_time_factor),
        timeout_wall=args.timeout_wall,
        quiet=args.quiet,
        step_timeout=args.step_timeout,
        method=args.method,
        realism=args.realism,
        view=args.view,
        view_port=args.view_port,
        cmd_vel_type=args.cmd_vel_type,
        key_prefix=args.key_prefix,
        wire=args.wire,
        domain_id=args.domain_id,
        size_limits=tuple(args.size_limit),
    )


def main(argv: list[str]) -> int:
    settings = parse_args(argv)
    try:
        plan = plan_run(settings.scenario, settings.mode, settings.method, settings.realism)
    except LaunchError as exc:
        print(f"nmpc-lbf run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if error := real_time_factor_error(plan.mode, settings.real_time_factor, "the scenario's world.mode"):
        print(f"nmpc-lbf run: {settings.scenario}: {error}", file=sys.stderr)
        return EXIT_USAGE
    if not settings.insecure:
        try:
            identities([robot.name for robot in plan.scenario.robots])
        except ValueError as exc:
            print(f"nmpc-lbf run: {settings.scenario}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    interrupted = stop_event_on_signals(tuple(previous))
    launch = Launch(plan, settings, interrupted)
    try:
        launch.prepare_out()
        if launch.start():
            launch.watch()
        elif interrupted.is_set():
            launch.end_reason = "interrupted"
        else:
            launch.end_reason = "start failed"
    except BaseException:
        launch.kill_everything()
        raise
    finally:
        t_stop = time.monotonic()
        launch.stop()
        log.info("stopped every process in %.2f s", time.monotonic() - t_stop)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary = launch.report()
    code = launch.exit_code(summary)
    launch.explain(code)
    exit_now(code)
    return code


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: collecting torch's and matplotlib's module graph
    takes seconds on a loaded machine, and every child is already stopped."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
