"""`nmpc-lbf bench headroom`: the largest real-time factor F at which one agent misses no control tick.

The agent's budget is one control tick (Ts = 0.05 s) on the robot's own
computer, a Raspberry Pi 4. `--real-time-factor F` steps the world every Ts / F of wall time, so
every process has 1 / F of the wall time per tick, as on a computer F times slower. The headroom is
the largest F at which one agent under realism tb3_burger (5 Hz scans, 30 Hz odometry, a 20 Hz
control tick) misses no tick; the bar is F >= 3 on the development machines.

The scene is fixed: the shipped scenario1_static (the paper's scenario 1: one robot among six
static obstacles it does not know, 2.8 m from its goal), run in realtime for `duration_s` of
simulation time (default 10 s, first `warmup_s` = 2 s not counted). At the robot's top speed of
0.22 m/s it needs more than 12.7 s to reach its goal, so it learns (a barrier every scan) and
solves a full NMPC among obstacles at every counted tick. Longer trials are refused for that reason;
`--repeats` makes a factor's verdict rest on more ticks instead.

A trial is `bench fleet`'s run of one agent (benchmarks.fleet.run_realtime: the launcher's
machinery, measured from the recording): a missed tick is a tick whose command was received after
the next tick (or never), and a stale brake a step that brakes because its barrier is older than
one scan period plus Ts (a learner update that came too late: an agent with learner_waits off
does not wait for it). A factor passes when every one of its repeats has neither (it stops at
the first that has). The search (`largest_passing`) tries `low`, doubles up to `high`, then
bisects between the last factor that passed and the first that failed until they are within
`tolerance`. It assumes that a slower computer (a larger F) never does better; on a noisy machine
that is not quite so, and the answer is then a factor that passed with one that failed within
`tolerance` above it, not necessarily the largest that would ever pass. The table shows every
factor tried.

The world, the recorder and the router also run F times faster and share the machine's cores
with the agent; the `cores` column shows what each used, so a trial limited by the world rather
than by the agent can be told apart. The machine is shared: compare runs made side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import tomli_w

from benchmarks.fleet import key_values, machine, percentile, run_realtime
from nmpc_lbf.stop_signals import stop_event_on_signals

SCENE = "scenario1_static"
TS = 0.05
#: The longest trial (simulation s) in which the scene's robot cannot reach its goal (2.8 m at 0.22 m/s).
MAX_DURATION_S = 12.0


@dataclass(frozen=True)
class HeadroomSettings:
    low: float = 1.0  # smallest real-time factor tried (the search starts there)
    high: float = 16.0  # largest real-time factor tried
    tolerance: float = 0.25  # the answer is within this of the first factor above it that failed
    duration_s: float = 10.0  # simulation seconds per trial (wall: duration_s / F)
    warmup_s: float = 2.0  # first seconds of simulation time not counted
    repeats: int = 2  # trials per factor; it passes only if every one misses no tick
    realism: str = "tb3_burger"
    scene: str = SCENE
    agent: tuple[tuple[str, str], ...] = ()  # controller settings (TOML values) for the agent, as in [agent]


@dataclass(frozen=True)
class Trial:
    """One run of the scene at one factor."""

    factor: float
    repeat: int  # 1-based
    steps: int  # control ticks counted
    missed: int
    missed_fraction: float
    cpu_ms_per_step_p50: float  # the agent's own process CPU time per control cycle (diagnostics cpu_ms)
    cpu_ms_per_step_p95: float
    latency_ms_p95: float  # tick published -> command received, as the recorder saw them
    robots_moving: int
    cpu_cores: dict  # role -> CPU seconds per wall second; "machine": every process's
    stale_brakes: int  # steps braking on a barrier older than its bar: the learner's deadline missed
    barrier_age_ms_p95: float  # the barrier's age at the navigating steps (one scan period + Ts at most)
    wall_s: float  # how long the trial took, start-up and analysis included
    cpu_ms: list[float] = field(default_factory=list, repr=False)  # the samples, for a factor's pooled figures


@dataclass(frozen=True)
class FactorRow:
    """Every trial of one factor, pooled: a row of the table."""

    factor: float
    tick_ms: float  # the wall time per tick at this factor: Ts / F
    trials: int
    steps: int
    missed: int
    missed_fraction: float
    cpu_ms_per_step_p50: float
    cpu_ms_per_step_p95: float
    latency_ms_p95: float
    passed: bool
    stale_brakes: int = 0
    barrier_age_ms_p95: float = float("nan")


@dataclass(frozen=True)
class SearchResult:
    best: float | None  # the largest factor found to pass; None if `low` failed
    tried: tuple[tuple[float, bool], ...]  # (factor, passed) in the order tried


def largest_passing(passes: Callable[[float], bool], low: float, high: float, tolerance: float) -> SearchResult:
    """The largest factor in [low, high] for which `passes` holds, to within `tolerance`: try `low`,
    double up to `high`, then bisect between the last pass and the first failure until they are
    within `tolerance`. Each factor is tried once. For a monotone predicate (passes up to some F*,
    fails above) the answer is in [F* - tolerance, F*]; for any other it is a factor that passed with
    a failing one at most `tolerance` above it."""
    if not (0 < low <= high) or not tolerance > 0:
        raise ValueError(f"need 0 < low <= high and tolerance > 0, got low={low}, high={high}, tolerance={tolerance}")
    tried: list[tuple[float, bool]] = []

    def check(factor: float) -> bool:
        ok = bool(passes(factor))
        tried.append((factor, ok))
        return ok

    if not check(low):
        return SearchResult(None, tuple(tried))
    good, bad = low, None
    while bad is None and good < high:
        factor = min(good * 2, high)
        if check(factor):
            good = factor
        else:
            bad = factor
    while bad is not None and bad - good > tolerance:
        middle = (good + bad) / 2
        if check(middle):
            good = middle
        else:
            bad = middle
    return SearchResult(good, tuple(tried))


def scene_toml(settings: HeadroomSettings) -> str:
    """The shipped scene as a realtime scenario of `duration_s` under `realism`, with the agent
    settings (bench fleet's TOML values) in [agent]."""
    from benchmarks.fleet import toml_value
    from nmpc_lbf.shipped import SCENARIOS, resolve

    scenario = tomllib.loads(resolve(settings.scene, SCENARIOS).read_text())
    scenario["world"].update(mode="realtime", duration=settings.duration_s, realism=settings.realism)
    agent = {key: tomllib.loads(f"v = {toml_value(value)}")["v"] for key, value in settings.agent}
    scenario["agent"] = {**scenario.get("agent", {}), **agent}
    return tomli_w.dumps(scenario)


class TrialFailed(RuntimeError):
    """A trial's run did not complete (a process crashed, or the launch failed): not a missed tick."""


def run_trial(
    factor: float, repeat: int, settings: HeadroomSettings, workdir: Path, interrupted: threading.Event
) -> Trial:
    """One run of the scene at `factor`, measured; TrialFailed if it did not complete."""
    scenario = workdir / "scene.toml"
    if not scenario.exists():
        scenario.write_text(scene_toml(settings))
    out = workdir / f"F{factor:g}_{repeat}"
    t0 = time.monotonic()
    run = run_realtime(scenario, out, settings.duration_s, settings.warmup_s, interrupted, real_time_factor=factor)
    if run is None:
        raise TrialFailed(f"F = {factor:g} run {repeat} did not complete (see logs in {out / 'logs'})")
    a = run.analysis
    return Trial(
        factor=factor,
        repeat=repeat,
        steps=a["steps"],
        missed=a["missed"],
        missed_fraction=round(a["missed"] / a["steps"], 4) if a["steps"] else float("nan"),
        cpu_ms_per_step_p50=round(percentile(a["cpu_ms"], 50), 2),
        cpu_ms_per_step_p95=round(percentile(a["cpu_ms"], 95), 2),
        latency_ms_p95=round(percentile(a["latency_ms"], 95), 2),
        robots_moving=a["moving"],
        cpu_cores=run.cores,
        stale_brakes=a["stale"],
        barrier_age_ms_p95=round(percentile(a["barrier_age_ms"], 95), 1),
        wall_s=round(time.monotonic() - t0, 1),
        cpu_ms=list(a["cpu_ms"]),
    )


def trial_passed(trial: Trial) -> bool:
    """No missed tick and no brake on a stale barrier (the learner's deadline: an agent that does not
    wait for its learner, learner_waits off, could otherwise pass while its barrier ages), and ticks
    were counted (an empty trial proves nothing)."""
    return trial.steps > 0 and trial.missed == 0 and trial.stale_brakes == 0


def factor_row(factor: float, trials: list[Trial]) -> FactorRow:
    """Every trial of `factor` pooled into one row."""
    steps = sum(t.steps for t in trials)
    missed = sum(t.missed for t in trials)
    cpu = [x for t in trials for x in t.cpu_ms]
    return FactorRow(
        factor=factor,
        tick_ms=round(1000 * TS / factor, 2),
        trials=len(trials),
        steps=steps,
        missed=missed,
        missed_fraction=round(missed / steps, 4) if steps else float("nan"),
        cpu_ms_per_step_p50=round(percentile(cpu, 50), 2),
        cpu_ms_per_step_p95=round(percentile(cpu, 95), 2),
        latency_ms_p95=max((t.latency_ms_p95 for t in trials), default=float("nan")),
        passed=all(trial_passed(t) for t in trials),
        stale_brakes=sum(t.stale_brakes for t in trials),
        barrier_age_ms_p95=max((t.barrier_age_ms_p95 for t in trials), default=float("nan")),
    )


def table(rows: list[FactorRow], trials: list[Trial]) -> str:
    """Each factor tried, in increasing order, with its verdict."""
    lines = [
        f"{'F':>6} {'tick ms':>7} {'runs':>4} {'steps':>6} {'missed':>6} {'missed %':>8} {'cpu p50 ms':>10} "
        f"{'cpu p95 ms':>10} {'lat p95 ms':>10} {'stale':>5} {'age p95':>7} {'moving':>6}  {'result':<6}  "
        "cores used (last run)"
    ]
    for r in sorted(rows, key=lambda r: r.factor):
        last = [t for t in trials if t.factor == r.factor][-1]
        moving = min(t.robots_moving for t in trials if t.factor == r.factor)
        lines.append(
            f"{r.factor:>6.3g} {r.tick_ms:>7.2f} {r.trials:>4} {r.steps:>6} {r.missed:>6} "
            f"{100 * r.missed_fraction:>8.2f} {r.cpu_ms_per_step_p50:>10.1f} {r.cpu_ms_per_step_p95:>10.1f} "
            f"{r.latency_ms_p95:>10.1f} {r.stale_brakes:>5} {r.barrier_age_ms_p95:>7.0f} {moving:>6}  "
            f"{'pass' if r.passed else 'FAIL':<6}  "
            + " ".join(f"{role} {c:.2f}" for role, c in sorted(last.cpu_cores.items()))
        )
    return "\n".join(lines)


def answer_line(result: SearchResult, settings: HeadroomSettings) -> str:
    if result.best is None:
        return (
            f"headroom: none (missed ticks already at F = {settings.low:g}, the smallest factor tried; "
            "a factor below 1 is a faster computer: --low 0.5)"
        )
    failed_above = [f for f, ok in result.tried if not ok and f > result.best]
    top = f"the top of the range {settings.high:g}"
    bound = f"a miss or stale brake at F = {min(failed_above):g}" if failed_above else top
    return (
        f"headroom: F = {result.best:g} (largest factor with no missed tick or stale brake in "
        f"{settings.repeats} run(s), {bound}; bar F >= 3)"
    )


#: `nmpc-lbf bench headroom --help`'s description (the module docstring says how it is measured).
HELP_DESCRIPTION = """\
The largest real-time factor F at which one agent under tb3_burger misses no
control tick: the world steps every Ts/F of wall time, as on a computer F times
slower. Scene: the shipped scenario1_static (six obstacles; the robot learns and
solves at every tick, never reaching its goal within a trial). Searches F by
doubling from --low to --high, then bisection to --tolerance; each factor runs
--repeats times and passes only if none misses a tick or brakes on a stale
barrier. Prints progress lines, a table (each F: missed %, stale brakes, the
barrier's age p95, the agent's CPU per step p50/p95) and the answer;
--json writes it. F = 3 here is about a Pi 4 only if a Pi 4 core were 3x slower
than this one: published single-thread figures say 6-10x (docs/decisions.md).
Exit codes: 0 measured, 1 a trial did not complete, 2 bad arguments."""


def parse_args(argv: list[str]) -> argparse.Namespace:
    d = HeadroomSettings()
    parser = argparse.ArgumentParser(
        prog="nmpc-lbf bench headroom",
        description=HELP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument(
        "--low", type=float, default=d.low, help="smallest real-time factor tried (default: %(default)s)"
    )
    parser.add_argument(
        "--high", type=float, default=d.high, help="largest real-time factor tried (default: %(default)s)"
    )
    parser.add_argument(
        "--tolerance", type=float, default=d.tolerance, help="bisect until within this factor (default: %(default)s)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=d.duration_s,
        help=f"simulation s per trial, first {d.warmup_s:g} s not counted, at most {MAX_DURATION_S:g} "
        "(default: %(default)s)",
    )
    parser.add_argument("--repeats", type=int, default=d.repeats, help="trials per factor (default: %(default)s)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="controller setting of the agent, a TOML value as in [agent], e.g. solver=ipopt; repeatable",
    )
    parser.add_argument(
        "--keep", type=Path, default=None, help="keep the runs (MCAP, logs) in this folder (default: a temporary one)"
    )
    args = parser.parse_args(argv)
    if any("=" not in item for item in args.set):
        parser.error("--set takes KEY=VALUE")
    if not (0 < args.low <= args.high) or not args.tolerance > 0:
        parser.error("need 0 < --low <= --high and --tolerance > 0")
    if not (d.warmup_s + 1 < args.duration <= MAX_DURATION_S):
        parser.error(f"--duration must be > {d.warmup_s + 1:g} and <= {MAX_DURATION_S:g} (the robot must not arrive)")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    return args


def main(argv: list[str]) -> int:
    from nmpc_lbf_deploy.launch import LaunchError

    args = parse_args(argv)
    settings = HeadroomSettings(
        low=args.low,
        high=args.high,
        tolerance=args.tolerance,
        duration_s=args.duration,
        repeats=args.repeats,
        agent=key_values(args.set),
    )
    interrupted = stop_event_on_signals()
    info = machine()
    print(f"machine: {info['platform']}, {info['cpu']}, {info['cpu_count']} cpus, load {info['load_average_at_start']}")
    print(
        f"scene {settings.scene}, realism {settings.realism}, one agent, Ts = {TS} s, {settings.duration_s:g} s "
        f"of simulation per trial (first {settings.warmup_s:g} s not counted), F in [{settings.low:g}, "
        f"{settings.high:g}] to {settings.tolerance:g}, {settings.repeats} run(s) per factor"
        + "".join(f", {key}={value}" for key, value in settings.agent),
        flush=True,
    )
    trials: list[Trial] = []
    rows: list[FactorRow] = []
    with tempfile.TemporaryDirectory(prefix="bench_headroom_") as tmp:
        workdir = args.keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)

        def passes(factor: float) -> bool:
            mine: list[Trial] = []
            for repeat in range(1, settings.repeats + 1):
                if interrupted.is_set():
                    raise TrialFailed("interrupted")
                trial = run_trial(factor, repeat, settings, workdir, interrupted)
                mine.append(trial)
                print(
                    f"F = {factor:g} run {repeat}/{settings.repeats}: {trial.missed}/{trial.steps} ticks missed, "
                    f"agent CPU per step p50/p95 {trial.cpu_ms_per_step_p50:.1f}/{trial.cpu_ms_per_step_p95:.1f} ms "
                    f"(tick {1000 * TS / factor:.1f} ms), {trial.wall_s:.0f} s",
                    flush=True,
                )
                if not trial_passed(trial):
                    break
            trials.extend(mine)
            rows.append(factor_row(factor, mine))
            return rows[-1].passed

        try:
            result = largest_passing(passes, settings.low, settings.high, settings.tolerance)
        except LaunchError as exc:
            print(f"nmpc-lbf bench headroom: {exc}", file=sys.stderr)
            return 2
        except TrialFailed as exc:
            print(f"nmpc-lbf bench headroom: {exc}", file=sys.stderr)
            result = None
    if rows:
        print(table(rows, trials))
    if result is not None:
        print(answer_line(result, settings))
    if args.json:
        write_json(args.json, info, settings, rows, trials, result)
    sys.stdout.flush()
    return 0 if result is not None else 1


def write_json(
    path: Path,
    info: dict,
    settings: HeadroomSettings,
    rows: list[FactorRow],
    trials: list[Trial],
    result: SearchResult | None,
) -> None:
    """The machine, the settings, each factor's row and each trial (without its samples), the order
    the search tried the factors in, and the answer."""
    path.parent.mkdir(parents=True, exist_ok=True)

    def finite(x):  # JSON has no NaN
        return None if isinstance(x, float) and not math.isfinite(x) else x

    def clean(d: dict) -> dict:
        return {k: finite(v) for k, v in d.items() if k != "cpu_ms"}

    path.write_text(
        json.dumps(
            {
                "machine": info,
                "settings": asdict(settings),
                "factors": [clean(asdict(r)) for r in sorted(rows, key=lambda r: r.factor)],
                "trials": [clean(asdict(t)) for t in trials],
                "tried": [] if result is None else [[f, ok] for f, ok in result.tried],  # in search order
                "headroom": None if result is None else result.best,
                "completed": result is not None,
            },
            indent=2,
        )
        + "\n"
    )
