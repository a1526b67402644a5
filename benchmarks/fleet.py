"""`nmpc-lbf bench fleet`: how many agents this machine runs in realtime with no missed deadline.

For each fleet size (1, 2, 4, 8 by default) it generates an open scenario (robots in parallel
lanes 0.8 m apart, each driving 3 m along its lane, so every agent solves a full NMPC the whole
time and no robot meets another), runs it with the launcher's machinery in realtime mode
(Ts = 0.05 s) for a few seconds, and measures from the recording:

- missed deadline: an agent steps at every control tick (the world's `clock`, every Ts, whatever
  the scan rate: under `--realism tb3_burger` a new scan comes every 4th tick). The step of tick k
  is on time if the command answering it (cmd_vel header.stamp == tick k's stamp) was received
  before tick k+1 was, i.e. the command in force is not older than Ts. An unanswered tick (the
  agent skips to the newest one when it falls behind) is a miss too.
- end-to-end latency: command received - tick published, both as the recorder (a third session
  on the same router) saw them, p50 / p95 / max. (Until 2026-12-21 both were counted per scan,
  which at one scan per tick is the same to within the microseconds between scan and clock.)
- the agents' own step time (diagnostics step_ms) p95, and each agent process's RSS and PSS.
- agent CPU per step: the agent processes' CPU time (user + system) per wall second and agent,
  divided by the steps it answered per wall second: the mean cost of a control step, everything
  included; and cpu_ms_per_step p50 / p95 over the navigating steps, which each agent reports
  itself (diagnostics cpu_ms: its process CPU time, every thread, from one control step's start
  to the next).
  `--compare KEY=VALUE ...` runs every fleet size again with those settings, in turn, and prints the ratios.

The first `warmup_s` of simulation time (start-up, barrier learning with the robot held still)
are not counted. The machine is shared: compare runs made side by side, not across days.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nmpc_lbf.stop_signals import stop_event_on_signals
from world_server.realism import FIELDS as REALISM_FIELDS
from world_server.realism import PROFILES

log = logging.getLogger("bench.fleet")

TS = 0.05


@dataclass(frozen=True)
class FleetBenchSettings:
    counts: tuple[int, ...] = (1, 2, 4, 8)
    duration_s: float = 8.0  # simulation (= wall, realtime) seconds per fleet size
    warmup_s: float = 2.0  # first seconds of simulation time not counted
    lane_spacing_m: float = 0.8
    lane_length_m: float = 3.0
    agent: tuple[tuple[str, str], ...] = ()  # controller overrides (TOML values) for every agent
    realism: str = "ideal"  # the world's realism profile (world_server.realism.PROFILES)
    realism_fields: tuple[tuple[str, str], ...] = ()  # fields over the profile (TOML values), as in [realism]


@dataclass(frozen=True)
class FleetResult:
    agents: int
    steps: int  # (robot, step) pairs counted
    missed: int
    missed_fraction: float
    latency_ms_p50: float
    latency_ms_p95: float
    latency_ms_max: float
    agent_step_ms_p95: float
    rss_mb_per_agent: float
    pss_mb_per_agent: float | None
    robots_moving: int  # robots that actually drove (so the agents were solving, not idling)
    cpu_cores: dict  # role -> CPU seconds per wall second (agents: all of them); "machine": every process's
    agent_cpu_ms_per_step: float = float("nan")  # mean agent process CPU time per control step (Ts of wall time)
    # the agents' own measure (diagnostics cpu_ms: process CPU time, all threads, per control cycle)
    cpu_ms_per_step_p50: float = float("nan")
    cpu_ms_per_step_p95: float = float("nan")
    config: str = "default"  # the controller overrides this row ran with
    stale_brakes: int = 0  # steps braking on a barrier over its age bar (its update came too late)
    barrier_age_ms_p95: float = float("nan")


def open_scenario(n: int, settings: FleetBenchSettings) -> str:
    """TOML of n robots in parallel lanes, no obstacles, realtime."""
    half = settings.lane_length_m / 2
    ys = [(i - (n - 1) / 2) * settings.lane_spacing_m for i in range(n)]
    ymax = max(1.2, max(abs(y) for y in ys) + 0.6)
    lines = [
        "[world]",
        f'name = "fleet_{n}"',
        f"bounds = [{-half - 0.7}, {-ymax}, {half + 0.7}, {ymax}]",
        f"dt = {TS}",
        f"duration = {settings.duration_s}",
        "seed = 0",
        'mode = "realtime"',
        f'realism = "{settings.realism}"',
        "",
    ]
    if settings.realism_fields:
        lines += ["[realism]", *(f"{key} = {toml_value(value)}" for key, value in settings.realism_fields), ""]
    if settings.agent:
        lines += ["[agent]", *(f"{key} = {toml_value(value)}" for key, value in settings.agent), ""]
    for i, y in enumerate(ys, start=1):
        lines += [
            "[[robots]]",
            f'name = "tb3_{i}"',
            f"start = [{-half}, {y:.3f}, 0.0]",
            f"goal = [{half}, {y:.3f}]",
            "",
        ]
    return "\n".join(lines)


def toml_value(text: str) -> str:
    """A --set / --compare value as TOML: as given if it is a TOML value (false, 10, [1, 2], "x"),
    else a quoted string (solver=ipopt means "ipopt")."""
    try:
        tomllib.loads(f"v = {text}")
        return text
    except tomllib.TOMLDecodeError:
        return json.dumps(text)


def percentile(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def analyse(mcap: Path, robots: list[str], warmup_s: float) -> dict:
    """Deadlines, latency and step times of every robot from a recording."""
    from nmpc_log.mcap_io import header_stamp_ns, iter_messages

    from nmpc_lbf.wire.codec import decode_recorded

    ticks: dict[int, int] = {}  # clock stamp -> first receive time (ns)
    cmds: dict[str, dict[int, int]] = {r: {} for r in robots}
    step_ms: list[float] = []
    cpu_ms: list[float] = []  # the agents' own process CPU time per control cycle (diagnostics cpu_ms)
    barrier_age_ms: list[float] = []  # age of the barrier each navigating step solved with
    stale = 0  # steps braking on a barrier older than its bar (a learner update that came too late)
    start: dict[str, tuple[float, float]] = {}
    last: dict[str, tuple[float, float]] = {}
    keys = ["clock"] + [f"{r}/{k}" for r in robots for k in ("cmd_vel", "nmpc/diagnostics", "ground_truth")]
    warmup_ns = int(warmup_s * 1e9)
    for m in iter_messages(mcap, log_time_order=False, keys=keys):
        robot, _, kind = m.key.partition("/")
        stamp = header_stamp_ns(m.data, m.typename)
        if stamp is None:
            continue
        if m.key == "clock":
            ticks.setdefault(stamp, m.log_time)
        elif kind == "cmd_vel":
            cmds[robot].setdefault(stamp, m.log_time)
        elif kind == "nmpc/diagnostics" and stamp >= warmup_ns:
            diagnostics = decode_recorded(m.data, m.typename, m.schema)
            step_ms.append(diagnostics.step_ms)
            stale += diagnostics.fallback == "brake"
            if diagnostics.phase == "navigating":
                barrier_age_ms.append(1000.0 * diagnostics.barrier_age_s)
            if diagnostics.cpu_ms > 0 and diagnostics.phase == "navigating":  # 0: the agent's first step
                cpu_ms.append(diagnostics.cpu_ms)  # the cycle before this navigating step
        elif kind == "ground_truth":
            p = decode_recorded(m.data, m.typename, m.schema).pose.pose.position
            start.setdefault(robot, (p.x, p.y))
            last[robot] = (p.x, p.y)
    steps = missed = answered_steps = 0
    latency_ms: list[float] = []
    stamps = sorted(ticks)
    for robot in robots:
        for k, stamp in enumerate(stamps[:-1]):
            if stamp < warmup_ns:
                continue
            steps += 1
            answered = cmds[robot].get(stamp)
            if answered is None or answered > ticks[stamps[k + 1]]:
                missed += 1
            if answered is not None:
                latency_ms.append((answered - ticks[stamp]) * 1e-6)
                answered_steps += 1
    moving = sum(1 for r in robots if r in start and np.hypot(*np.subtract(last[r], start[r])) > 0.2)
    return dict(
        steps=steps,
        missed=missed,
        answered=answered_steps,
        latency_ms=latency_ms,
        step_ms=step_ms,
        cpu_ms=cpu_ms,
        barrier_age_ms=barrier_age_ms,
        stale=stale,
        moving=moving,
    )


def agent_memory(launch) -> tuple[float, float | None]:
    """Mean RSS and PSS (MB) of the running agent processes."""
    import psutil

    rss, pss = [], []
    for child in launch.children:
        if child.role != "agent":
            continue
        try:
            info = psutil.Process(child.proc.pid).memory_full_info()
        except psutil.Error:
            continue
        rss.append(info.rss / 2**20)
        if getattr(info, "pss", None) is not None:
            pss.append(info.pss / 2**20)
    return (float(np.mean(rss)) if rss else float("nan")), (float(np.mean(pss)) if pss else None)


def cpu_seconds(launch) -> dict[str, float]:
    """CPU time (user + system) used so far by the launcher's children, summed per role."""
    import psutil

    used: dict[str, float] = {}
    for child in launch.children:
        try:
            t = psutil.Process(child.proc.pid).cpu_times()
        except psutil.Error:
            continue
        used[child.role] = used.get(child.role, 0.0) + t.user + t.system
    return used


def machine_busy_seconds() -> float:
    """CPU seconds all cores spent not idle, since boot (every process on the machine)."""
    import psutil

    t = psutil.cpu_times()
    return sum(t) - t.idle - getattr(t, "iowait", 0.0)


@dataclass(frozen=True)
class RealtimeRun:
    """What one realtime run measured: the recording's analysis (see `analyse`), and the processes'
    memory and CPU sampled while they all still ran."""

    robots: list[str]
    analysis: dict
    memory: tuple[float, float | None]  # mean agent RSS and PSS, MB
    cores: dict  # role -> CPU seconds per wall second (agents: all of them); "machine": every process's
    wall_per_step_s: float  # Ts / real-time factor


def run_realtime(
    scenario: Path,
    out: Path,
    duration_s: float,
    warmup_s: float,
    interrupted: threading.Event,
    real_time_factor: float = 1.0,
) -> RealtimeRun | None:
    """Run a realtime scenario (its world.duration = duration_s of simulation time) with the launcher's
    machinery at `real_time_factor`, and measure it. None if a process crashed or it was interrupted;
    LaunchError if the scenario is bad. Every process it started is stopped (by PID) before it returns:
    `bench fleet` and `bench headroom` share it."""
    from nmpc_lbf_deploy.launch import Launch, LaunchSettings, plan_run

    plan = plan_run(scenario, "realtime")
    wall_s = duration_s / real_time_factor
    launch = Launch(
        plan,
        LaunchSettings(
            scenario=scenario,
            out=out,
            mode="realtime",
            real_time_factor=real_time_factor,
            quiet=True,
            timeout_wall=wall_s * 4 + 120,
        ),
        interrupted,
    )
    memory = (float("nan"), None)
    cores: dict = {}
    try:
        launch.prepare_out()
        if not launch.start():
            log.error("%s did not start: %s", scenario.name, ", ".join(c.name for c in launch.crashed))
            return None
        memory_box: list = []
        cpu_box: list = []
        machine_start = machine_busy_seconds()
        cpu_start, wall_start = cpu_seconds(launch), time.monotonic()
        # sampled while every process still runs (the realtime world exits at the end of the run)
        samplers = [
            threading.Timer(wall_s / 2, lambda: memory_box.append(agent_memory(launch))),
            threading.Timer(
                wall_s * 0.8,
                lambda: cpu_box.append((cpu_seconds(launch), time.monotonic(), machine_busy_seconds())),
            ),
        ]
        for sampler in samplers:
            sampler.start()
        launch.watch()
        for sampler in samplers:
            sampler.cancel()
        if cpu_box:
            cpu_end, t_end, machine_end = cpu_box[0]
            cores = {
                role: round((cpu_end[role] - cpu_start.get(role, 0.0)) / (t_end - wall_start), 2) for role in cpu_end
            }
            cores["machine"] = round((machine_end - machine_start) / (t_end - wall_start), 2)  # everyone's
        if memory_box:
            memory = memory_box[0]
    finally:
        launch.stop()
    if launch.crashed or interrupted.is_set():
        return None
    robots = [r.name for r in plan.scenario.robots]
    analysis = analyse(launch.mcap, robots, warmup_s)
    return RealtimeRun(robots, analysis, memory, cores, plan.scenario.world.dt / real_time_factor)


def mean_cpu_ms_per_step(run: RealtimeRun) -> float:
    """The agent processes' CPU per wall second and agent, over the steps each answered per wall
    second (1 / wall_per_step_s if all): the mean cost of a control step, everything included."""
    a = run.analysis
    if "agent" not in run.cores or not a["answered"]:
        return float("nan")
    return round(1000 * run.wall_per_step_s * run.cores["agent"] / len(run.robots) / (a["answered"] / a["steps"]), 2)


def run_fleet(n: int, settings: FleetBenchSettings, workdir: Path, interrupted: threading.Event) -> FleetResult | None:
    scenario = workdir / f"fleet_{n}.toml"
    scenario.write_text(open_scenario(n, settings))
    run = run_realtime(scenario, workdir / f"fleet_{n}", settings.duration_s, settings.warmup_s, interrupted)
    if run is None:
        return None
    a, memory = run.analysis, run.memory
    return FleetResult(
        agents=n,
        steps=a["steps"],
        missed=a["missed"],
        missed_fraction=round(a["missed"] / a["steps"], 4) if a["steps"] else float("nan"),
        latency_ms_p50=round(percentile(a["latency_ms"], 50), 2),
        latency_ms_p95=round(percentile(a["latency_ms"], 95), 2),
        latency_ms_max=round(max(a["latency_ms"], default=float("nan")), 2),
        agent_step_ms_p95=round(percentile(a["step_ms"], 95), 2),
        rss_mb_per_agent=round(memory[0], 1),
        pss_mb_per_agent=None if memory[1] is None else round(memory[1], 1),
        robots_moving=a["moving"],
        cpu_cores=run.cores,
        agent_cpu_ms_per_step=mean_cpu_ms_per_step(run),
        cpu_ms_per_step_p50=round(percentile(a["cpu_ms"], 50), 2),
        cpu_ms_per_step_p95=round(percentile(a["cpu_ms"], 95), 2),
        config=" ".join(f"{k}={v}" for k, v in settings.agent) or "default",
        stale_brakes=a["stale"],
        barrier_age_ms_p95=round(percentile(a["barrier_age_ms"], 95), 1),
    )


def machine() -> dict:
    model = ""
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "platform": platform.platform(),
        "cpu": model or platform.processor(),
        "cpu_count": os.cpu_count(),
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
    }


def table(results: list[FleetResult]) -> str:
    lines = [
        f"{'agents':>6} {'steps':>6} {'missed':>6} {'missed %':>8} {'lat p50 ms':>10} {'lat p95 ms':>10} "
        f"{'lat max ms':>10} {'step p95 ms':>11} {'cpu ms/st':>9} {'cpu p50':>7} {'cpu p95':>7} {'RSS MB':>7} "
        f"{'PSS MB':>7} {'moving':>6} {'stale':>5} {'age p95':>7}  cores used"
    ]
    for r in results:
        pss = "-" if r.pss_mb_per_agent is None else f"{r.pss_mb_per_agent:.0f}"
        lines.append(
            f"{r.agents:>6} {r.steps:>6} {r.missed:>6} {100 * r.missed_fraction:>8.2f} {r.latency_ms_p50:>10.1f} "
            f"{r.latency_ms_p95:>10.1f} {r.latency_ms_max:>10.1f} {r.agent_step_ms_p95:>11.1f} "
            f"{r.agent_cpu_ms_per_step:>9.1f} {r.cpu_ms_per_step_p50:>7.1f} {r.cpu_ms_per_step_p95:>7.1f} "
            f"{r.rss_mb_per_agent:>7.0f} {pss:>7} {r.robots_moving:>6} {r.stale_brakes:>5} "
            f"{r.barrier_age_ms_p95:>7.0f}  "
            + " ".join(f"{role} {c:.2f}" for role, c in sorted(r.cpu_cores.items()))
            + f"  [{r.config}]"
        )
    return "\n".join(lines)


#: `nmpc-lbf bench fleet --help`'s description (the module docstring defines each figure).
HELP_DESCRIPTION = """\
How many agents this machine runs in realtime with no missed deadline: for each
fleet size, robots in parallel lanes through the launcher's machinery, measured
from the recording (missed deadlines, tick-to-command latency, the agents' CPU
per step, RSS and PSS). Prints a table; --json writes it, --keep keeps the runs.
Exit codes: 0 measured, 1 no fleet size ran, 2 bad arguments or a launch error."""


def key_values(items: list[str]) -> tuple[tuple[str, str], ...]:
    """("KEY=VALUE", ...) as ((key, value), ...), both stripped."""
    return tuple(tuple(part.strip() for part in item.split("=", 1)) for item in items)


def parse_args(argv: list[str]) -> argparse.Namespace:
    d = FleetBenchSettings()
    parser = argparse.ArgumentParser(
        prog="nmpc-lbf bench fleet", description=HELP_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument("--max-agents", type=int, default=max(d.counts), help="largest fleet (default: %(default)s)")
    parser.add_argument(
        "--counts",
        default=None,
        help="fleet sizes, comma separated (default: 1, 2, 4, ... up to and including --max-agents)",
    )
    parser.add_argument("--duration", type=float, default=d.duration_s, help="s per fleet size (default: %(default)s)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="controller setting of every agent, a TOML value as in [agent], e.g. fit_check=false; repeatable",
    )
    parser.add_argument(
        "--compare",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="also run every fleet size with these settings on top of --set, side by side, e.g. fit_check=false",
    )
    parser.add_argument(
        "--realism",
        choices=sorted(PROFILES),
        default=d.realism,
        help="the world's realism profile, e.g. tb3_burger (5 Hz scans, 30 Hz odometry) (default: %(default)s)",
    )
    parser.add_argument(
        "--realism-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a field of the realism profile, a TOML value as in [realism], e.g. scan_stagger=true; repeatable",
    )
    parser.add_argument(
        "--keep", type=Path, default=None, help="keep the runs (MCAP, logs) in this folder (default: a temporary one)"
    )
    args = parser.parse_args(argv)
    if args.max_agents < 1 or args.duration <= d.warmup_s + 1:
        parser.error(f"--max-agents must be >= 1 and --duration > {d.warmup_s + 1}")
    if any("=" not in item for item in args.set + args.realism_set):
        parser.error("--set and --realism-set take KEY=VALUE")
    args.agent = key_values(args.set)
    args.realism_fields = key_values(args.realism_set)
    unknown = sorted({key for key, _ in args.realism_fields} - set(REALISM_FIELDS))
    if unknown:
        parser.error(f"--realism-set: unknown realism field {unknown[0]!r} (known: {', '.join(REALISM_FIELDS)})")
    if args.compare is not None and any("=" not in item for item in args.compare):
        parser.error("--compare takes KEY=VALUE ...")
    args.compare_agent = None if args.compare is None else dict(args.agent) | dict(key_values(args.compare))
    return args


def fleet_sizes(args: argparse.Namespace) -> tuple[int, ...]:
    if args.counts:
        return tuple(sorted({int(c) for c in args.counts.split(",") if int(c) >= 1}))
    sizes, n = [], 1
    while n <= args.max_agents:
        sizes.append(n)
        n *= 2
    if sizes[-1] != args.max_agents:
        sizes.append(args.max_agents)
    return tuple(sizes)


def main(argv: list[str]) -> int:
    from nmpc_lbf_deploy.launch import LaunchError

    args = parse_args(argv)
    settings = FleetBenchSettings(
        counts=fleet_sizes(args),
        duration_s=args.duration,
        agent=args.agent,
        realism=args.realism,
        realism_fields=args.realism_fields,
    )
    configs = [settings]
    if args.compare_agent is not None:
        configs.append(dataclasses.replace(settings, agent=tuple(args.compare_agent.items())))
    interrupted = stop_event_on_signals()
    info = machine()
    print(f"machine: {info['platform']}, {info['cpu']}, {info['cpu_count']} cpus, load {info['load_average_at_start']}")
    print(
        f"fleet sizes {settings.counts}, realtime Ts = {TS} s, {settings.duration_s} s each "
        f"(first {settings.warmup_s} s not counted), realism {settings.realism} {dict(settings.realism_fields) or ''}, "
        f"agent settings {dict(settings.agent) or 'defaults'}",
        flush=True,
    )
    results: list[FleetResult] = []
    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as tmp:
        workdir = args.keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        failed = False
        for n in settings.counts:
            for config in configs:  # side by side: each fleet size in every configuration in turn
                if interrupted.is_set() or failed:
                    break
                t0 = time.monotonic()
                try:
                    result = run_fleet(n, config, workdir, interrupted)
                except LaunchError as exc:
                    print(f"nmpc-lbf bench fleet: {exc}", file=sys.stderr)
                    return 2
                if result is None:
                    print(f"{n} agents: run failed (see logs in {workdir / f'fleet_{n}' / 'logs'})", flush=True)
                    failed = not args.keep
                    continue
                results.append(result)
                print(
                    f"{n} agents [{result.config}]: {result.missed}/{result.steps} missed, latency p95 "
                    f"{result.latency_ms_p95:.1f} ms, agent CPU {result.agent_cpu_ms_per_step:.1f} ms/step (mean), "
                    f"cpu_ms_per_step p50/p95 {result.cpu_ms_per_step_p50:.1f}/{result.cpu_ms_per_step_p95:.1f} "
                    f"({time.monotonic() - t0:.0f} s)",
                    flush=True,
                )
    print(table(results))
    base = results[0].config if results else ""
    first = {r.agents: r for r in results if r.config == base}
    for r in results:
        if r.config != base and r.agents in first:
            print(
                f"{r.agents} agents, [{r.config}] / [{base}]: agent CPU per step "
                f"{r.agent_cpu_ms_per_step / first[r.agents].agent_cpu_ms_per_step:.2f}, cpu_ms_per_step p50 "
                f"{r.cpu_ms_per_step_p50 / first[r.agents].cpu_ms_per_step_p50:.2f} p95 "
                f"{r.cpu_ms_per_step_p95 / first[r.agents].cpu_ms_per_step_p95:.2f}, latency p95 "
                f"{r.latency_ms_p95 / first[r.agents].latency_ms_p95:.2f}"
            )
    best = max((r.agents for r in results if r.missed == 0 and r.config == base), default=0)
    print(f"agents with no missed deadline: {best} (largest fleet size tried with zero misses, first configuration)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "machine": info,
                    "settings": asdict(settings),
                    "results": [asdict(r) for r in results],
                    "max_agents_no_missed_deadline": best,
                },
                indent=2,
            )
            + "\n"
        )
    sys.stdout.flush()
    return 0 if results else 1
