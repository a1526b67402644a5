"""`nmpc-lbf eval SUITE.toml --out DIR`: every episode of a suite with every method, side by side.

Writes DIR/results.jsonl (a row per episode and method, appended as each finishes), results.csv,
summary.json, table.md, plots/, logs/ (tracebacks of error rows) and failures/ (each failed
episode's scenario, runnable with `nmpc-lbf run`, and for the default method its run through the
real runtime: run.mcap, summary.json, plots). `--report DIR` redraws everything from results.jsonl.

Exit codes: 0 every task ran (whatever the methods' outcomes), 1 some task is an error row,
2 bad suite or arguments (nothing ran), 130 interrupted (finished rows are kept: --resume).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import sys
import time
from pathlib import Path

from evaluation.episode import INTERRUPTED, EpisodeSettings, parse_method
from evaluation.outcomes import ERROR, SUCCESS
from evaluation.runner import (
    MODES,
    TRANSPORTS,
    ResultsFile,
    RunOptions,
    execute,
    launcher_run,
    pending_tasks,
    read_rows,
    tasks_of,
)
from nmpc_lbf.arguments import nonnegative, number
from nmpc_lbf.shipped import SUITES, argument_type
from world_server.realism import PROFILES as REALISM_PROFILES
from world_server.server import add_real_time_factor_argument, real_time_factor_error

EXIT_OK, EXIT_ERRORS, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


#: `nmpc-lbf eval --help`'s description.
HELP_DESCRIPTION = """\
Run every episode of a suite (seeded scenario families) with every method
(nmpc_lbf, paper, scan_cbf, dwa, no_barrier, or variants NAME:key=value), side
by side. Writes DIR/results.jsonl (a row per episode and method, as each
finishes), results.csv, summary.json, table.md, plots/, logs/ and failures/
(failed episodes re-run with `nmpc-lbf run`); --report DIR redraws them.
--mode realtime runs each episode through real processes over Zenoh at
--real-time-factor F, half the cores' worth of episodes at once by default.
Exit codes: 0 every task ran (whatever the outcomes), 1 some task is an error
row, 2 bad suite or arguments (nothing ran), 130 interrupted (--resume)."""


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="nmpc-lbf eval", description=HELP_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "suite", type=argument_type(SUITES), nargs="?", help="suite file (TOML) or a shipped suite's name, e.g. quick"
    )
    parser.add_argument("--out", type=Path, help="output folder (required unless --export or --report)")
    parser.add_argument(
        "--methods",
        help="comma-separated methods or variants NAME:key=value[:...] (default: the suite's)",
    )
    parser.add_argument("--families", help="comma-separated family names: run only these (default: all)")
    parser.add_argument(
        "--workers",
        type=number(minimum=1, integer=True),
        default=None,
        help=f"local worker processes (default: the core count, {os.cpu_count() or 1}; "
        f"realtime: half of it, {realtime_workers()})",
    )
    parser.add_argument("--dask", metavar="ADDRESS", help="run on this Dask scheduler (needs the [cluster] extra)")
    parser.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default=None,
        help="inprocess (no transport) or zenoh (each episode through `nmpc-lbf run`) "
        "(default: inprocess; zenoh in realtime)",
    )
    parser.add_argument(
        "--mode",
        choices=MODES,
        default="lockstep",
        help="the world's clock: lockstep, or realtime through real processes over Zenoh (default: %(default)s)",
    )
    add_real_time_factor_argument(parser)
    parser.add_argument("--resume", action="store_true", help="keep DIR/results.jsonl and run only what is missing")
    parser.add_argument("--export", type=Path, metavar="DIR", help="write the generated scenarios to DIR, run nothing")
    parser.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="redraw table, summary and plots of DIR from its results.jsonl, run nothing",
    )
    parser.add_argument(
        "--rerun-failures",
        type=number(minimum=-1, integer=True),
        default=5,
        metavar="N",
        help="re-run up to N failed default-method episodes with `nmpc-lbf run` into failures/; -1 all "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--stall-s",
        type=nonnegative,
        default=EpisodeSettings.stall_s,
        metavar="S",
        help="stop an episode once every unfinished robot stood still S s (static scenes; 0: never) "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--perturb",
        type=number(minimum=0, integer=True),
        default=None,
        metavar="K",
        help="run each episode K times, starts jittered up to 2 cm and 2 deg, another noise seed "
        "(default: the suite's perturbations, else 0)",
    )
    parser.add_argument(
        "--realism",
        choices=sorted(REALISM_PROFILES),
        default=None,
        help="every episode's world realism profile, e.g. tb3_burger (default: the suite's realism, "
        "where an episode sets none, else ideal)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress, only the table at the end")
    args = parser.parse_args(argv)
    if args.report is None and args.suite is None:
        parser.error("a suite file is required (or --report DIR)")
    if args.report is None and args.export is None and args.out is None:
        parser.error("--out DIR is required")
    if args.workers is not None and args.workers < 1:
        parser.error("--workers must be >= 1")
    if error := timing_error(args):
        parser.error(error)
    if args.transport is None:
        args.transport = "zenoh" if args.mode == "realtime" else "inprocess"
    if args.workers is None:
        args.workers = realtime_workers() if args.mode == "realtime" else os.cpu_count() or 1
    elif args.mode == "realtime" and args.workers > realtime_workers() and not args.quiet:
        print(
            f"nmpc-lbf eval: warning: {args.workers} realtime episodes at once on {os.cpu_count()} cores: "
            "they take each other's CPU time, and the missed ticks will show the sweep, not the method",
            file=sys.stderr,
        )
    return args


def realtime_workers() -> int:
    """Realtime episodes at once by default: half the cores (1 on 2 cores). An episode is a router,
    a world, a recorder and an agent per robot that must keep the wall clock's pace; more episodes
    side by side would take each other's time and make missed ticks a property of the sweep."""
    return max(1, (os.cpu_count() or 1) // 2)


def timing_error(args: argparse.Namespace) -> str | None:
    """Why --mode, --real-time-factor, --transport and --dask cannot go together (None if they can)."""
    if error := real_time_factor_error(args.mode, args.real_time_factor):
        return error
    if args.mode == "realtime" and args.transport == "inprocess":
        return "--mode realtime needs --transport zenoh: an in-process episode steps in lockstep"
    if args.mode == "realtime" and args.dask:
        return "--mode realtime runs on local workers only: a Dask cluster cannot bound the episodes at once"
    return None


def _split(text: str | None) -> tuple[str, ...] | None:
    return tuple(t.strip() for t in text.split(",") if t.strip()) if text else None


def load_tasks(args: argparse.Namespace):
    """(suite, methods, episodes) from the arguments; ValueError with a user-facing message."""
    from evaluation.suite import SuiteError, load_suite
    from robot_agent.methods import METHODS

    try:
        suite = load_suite(args.suite)
    except (SuiteError, OSError) as exc:
        raise ValueError(str(exc)) from None
    methods = _split(args.methods) or tuple(suite.methods)
    for spec in methods:
        check_method_spec(spec, METHODS)
    from evaluation.perturbation import PerturbationError

    try:
        episodes = suite.episodes(args.perturb, args.realism)
    except (PerturbationError, SuiteError) as exc:
        raise ValueError(str(exc)) from None
    families = _split(args.families)
    if families:
        missing = sorted(set(families) - {e.family for e in episodes})
        if missing:
            raise ValueError(f"{args.suite}: no family named {', '.join(missing)}")
        episodes = [e for e in episodes if e.family in families]
    return suite, methods, episodes


def check_method_spec(spec: str, known: tuple[str, ...]) -> None:
    """ValueError unless spec is a known method, optionally with valid settings (NAME:key=value...)."""
    from robot_agent.methods import method_settings
    from robot_agent.settings_error import SettingsError

    name, overrides = parse_method(spec)
    if name not in known:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(known)} (a variant: NAME:key=value)")
    try:
        method_settings(name, overrides)
    except SettingsError as exc:
        raise ValueError(f"method {spec!r}: {exc}") from None


class Progress:
    """Episodes done, failures so far and an ETA: a tqdm bar on a terminal, a line per task otherwise."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet = total, quiet
        self.done = self.failed = self.errors = 0
        self.started = time.monotonic()
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="episode", dynamic_ncols=True)

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row["outcome"] != SUCCESS
        self.errors += row["outcome"] == ERROR
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.set_postfix(failed=self.failed, errors=self.errors, refresh=False)
            self.bar.update(1)
            return
        elapsed = time.monotonic() - self.started
        eta = elapsed / self.done * (self.total - self.done)
        print(
            f"[{self.done}/{self.total}] {row['episode']} {row['method']}: {row['outcome']} "
            f"({row.get('reached', 0)}/{row.get('robots', '?')} reached, {row.get('wall_s') or 0:.0f} s) "
            f"| failed {self.failed}, errors {self.errors}, elapsed {elapsed / 60:.1f} min, "
            f"ETA {eta / 60:.1f} min",
            flush=True,
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def export(episodes, out: Path) -> int:
    from evaluation.suite import write_episode

    for episode in episodes:
        write_episode(episode, out)
    layout = (
        "<family>/<index>/p<k>.toml" if any(e.perturbation is not None for e in episodes) else "<family>/<index>.toml"
    )
    print(f"wrote {len(episodes)} scenarios to {out}/{layout}")
    return EXIT_OK


def failed_episodes(rows: list[dict], out: Path) -> list[tuple[dict, object]]:
    """(row, Scenario or None) for every failed row, whose scenario is in out/failures/."""
    from world_server.scenario import ScenarioError, load_scenario

    failed = []
    for row in rows:
        if row["outcome"] == SUCCESS:
            continue
        path = out / "failures" / row["episode"] / "scenario.toml"  # <family>/<folder>
        try:
            scenario = load_scenario(path) if path.exists() else None
        except ScenarioError:
            scenario = None
        failed.append((row, scenario))
    return failed


def write_failures(rows: list[dict], episodes_by_id: dict, out: Path) -> list[dict]:
    """failures/<family>/<index>/scenario.toml and methods.txt for every episode some method failed."""
    failed = {}
    for row in rows:
        if row["outcome"] != SUCCESS and row["episode"] in episodes_by_id:
            failed.setdefault(row["episode"], []).append((row["method"], row["outcome"]))
    for episode_id, outcomes in failed.items():
        episode = episodes_by_id[episode_id]
        folder = out / "failures" / episode.family / episode.folder
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "scenario.toml").write_text(episode.to_toml())
        lines = [f"{method}: {outcome}" for method, outcome in outcomes]
        reproduce = [reproduce_line(folder / "scenario.toml", episode.id, method) for method, _ in outcomes]
        (folder / "methods.txt").write_text("\n".join(lines) + "\n\n" + "\n".join(reproduce) + "\n")
    return [r for r in rows if r["episode"] in failed]


def reproduce_line(scenario: Path, episode_id: str, method: str) -> str:
    """The `nmpc-lbf run` command that runs `method` on a failed episode's scenario; a variant's
    settings (NAME:key=value) go in the scenario's [agent] table, since run takes a method's name."""
    name, variant = parse_method(method)
    line = f"reproduce {method}: nmpc-lbf run {scenario} --out runs/{episode_id.replace('/', '_')} --method {name}"
    if variant:
        line += " (with " + ", ".join(f"{key} = {value}" for key, value in variant.items()) + " in its [agent] table)"
    return line


def rerun_default_failures(
    rows: list[dict],
    episodes_by_id: dict,
    out: Path,
    method: str,
    limit: int,
    quiet: bool,
    mode: str = "lockstep",
    real_time_factor: float = 1.0,
) -> list[str]:
    """The default method's failed episodes through `nmpc-lbf run` into failures/.../<method>/, in
    the sweep's clock mode and at its real-time factor."""
    failed = [
        r
        for r in rows
        if r["method"] == method and r["outcome"] not in (SUCCESS, ERROR) and r["episode"] in episodes_by_id
    ]
    failed.sort(key=lambda r: (r.get("robots") or 0, r["episode"]))
    if limit >= 0:
        failed = failed[:limit]
    done = []
    for i, row in enumerate(failed, 1):
        episode = episodes_by_id[row["episode"]]
        folder = out / "failures" / episode.family / episode.folder
        if not quiet:
            print(f"failure {i}/{len(failed)}: {row['episode']} {method} through nmpc-lbf run ...", flush=True)
        code = launcher_run(
            folder / "scenario.toml", folder / method, method, mode=mode, real_time_factor=real_time_factor
        )
        done.append(f"{row['episode']}: exit {code}")
    return done


def report(out: Path, suite_name: str | None = None, methods: tuple = (), families: tuple = ()) -> dict:
    """Table, summary, csv and plots of out/ from out/results.jsonl."""
    from evaluation.plots import write_plots
    from evaluation.results import write_outputs

    rows = read_rows(out / "results.jsonl")
    if not rows:
        raise ValueError(f"{out / 'results.jsonl'} has no rows")
    manifest = out / "eval.json"
    if manifest.exists() and not methods:  # the sweep's own order of methods and families
        saved = json.loads(manifest.read_text())
        suite_name, methods, families = saved.get("suite"), tuple(saved["methods"]), tuple(saved.get("families", ()))
    summary = write_outputs(rows, out, suite_name, methods, families)
    write_plots(rows, summary, out, failed_episodes(rows, out))
    return summary


def episodes_text(episodes) -> str:
    """The progress line's count: "62 episodes", or "7 episodes x 10 perturbations"."""
    base = {(e.family, e.index) for e in episodes}
    text = f"{len(base)} episode{'' if len(base) == 1 else 's'}"
    if episodes and episodes[0].perturbation is not None:
        text += f" x {len(episodes) // len(base)} perturbations"
    return text


def suite_perturbations(suite, args: argparse.Namespace) -> int:
    """K of this sweep: --perturb, else the suite's."""
    return suite.perturbations if args.perturb is None else args.perturb


def resumable(
    out: Path, perturbations: int, realism: str = "ideal", mode: str = "lockstep", real_time_factor: float = 1.0
) -> None:
    """ValueError if out/'s rows were made with another number of perturbations, another realism
    profile, clock mode or real-time factor (--resume would mix them)."""
    manifest = out / "eval.json"
    if manifest.exists():
        info = json.loads(manifest.read_text())
        before = info.get("perturbations", 0)
        if before != perturbations:
            raise ValueError(
                f"{out} was run with {before} perturbations, this sweep has {perturbations}: "
                "resume with the same --perturb, or use another --out"
            )
        profile = info.get("realism", "ideal")
        if profile != realism:
            raise ValueError(
                f"{out} was run under realism {profile}, this sweep is {realism}: "
                "resume with the same --realism, or use another --out"
            )
        timing = (info.get("mode", "lockstep"), float(info.get("real_time_factor", 1.0)))
        if timing != (mode, real_time_factor):
            raise ValueError(
                f"{out} was run {timing[0]} at real-time factor {timing[1]:g}, this sweep is {mode} at "
                f"{real_time_factor:g}: resume with the same --mode and --real-time-factor, or use another --out"
            )


def sweep_realism(suite, args: argparse.Namespace) -> str:
    """The realism profile of this sweep: --realism, else the suite's, else ideal."""
    return args.realism or suite.realism or "ideal"


def write_manifest(out: Path, args: argparse.Namespace, suite, methods, families, tasks: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(suite.path, out / "suite.toml")
    manifest = {
        "suite": suite.name,
        "suite_file": str(suite.path),
        "methods": list(methods),
        "families": list(families),
        "tasks": tasks,
        "perturbations": suite_perturbations(suite, args),
        "realism": sweep_realism(suite, args),
        "transport": args.transport,
        "mode": args.mode,
        "real_time_factor": args.real_time_factor,
        "workers": args.workers,
        "dask": args.dask,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    (out / "eval.json").write_text(json.dumps(manifest, indent=2) + "\n")


def run_suite(args: argparse.Namespace) -> int:
    try:
        suite, methods, episodes = load_tasks(args)
    except ValueError as exc:
        print(f"nmpc-lbf eval: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.export:
        return export(episodes, args.export)
    from robot_agent.methods import DEFAULT_METHOD

    out = args.out
    if args.resume:
        try:
            resumable(
                out, suite_perturbations(suite, args), sweep_realism(suite, args), args.mode, args.real_time_factor
            )
        except ValueError as exc:
            print(f"nmpc-lbf eval: {exc}", file=sys.stderr)
            return EXIT_USAGE
    tasks = tasks_of(episodes, methods)
    families = tuple(dict.fromkeys(e.family for e in episodes))
    write_manifest(out, args, suite, methods, families, len(tasks))
    results = ResultsFile(out / "results.jsonl", resume=args.resume)
    todo = pending_tasks(tasks, read_rows(results.path)) if args.resume else tasks
    if not args.quiet:
        print(
            f"suite {suite.name}: {episodes_text(episodes)} x methods {', '.join(methods)} = {len(tasks)} tasks"
            f"{f', {len(tasks) - len(todo)} already done' if args.resume else ''}; {args.transport}, {args.mode}"
            f"{f' x{args.real_time_factor:g}' if args.real_time_factor != 1.0 else ''}, "
            f"{'dask ' + args.dask if args.dask else f'{args.workers} workers'}",
            flush=True,
        )
    options = RunOptions(
        out=out,
        transport=args.transport,
        episode=EpisodeSettings(stall_s=args.stall_s),
        mode=args.mode,
        real_time_factor=args.real_time_factor,
        episodes_at_once=None if args.dask else args.workers,
    )
    progress = Progress(len(todo), args.quiet)
    started = time.monotonic()

    def on_row(row: dict) -> None:
        results.append(row)
        progress.update(row)

    INTERRUPTED.clear()
    previous = signal.signal(signal.SIGTERM, _interrupt)  # kill PID: stop as Ctrl-C does
    ctrl_c = signal.getsignal(signal.SIGINT)
    take_ctrl_c = ctrl_c is signal.default_int_handler  # not when ignored (a background job)
    if take_ctrl_c:
        signal.signal(signal.SIGINT, _interrupt)
    try:
        execute(todo, options, args.workers, args.dask, on_row)
    except KeyboardInterrupt:
        progress.close()
        results.close()
        print(f"\ninterrupted: {progress.done} rows kept in {results.path}; continue with --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
        if take_ctrl_c:
            signal.signal(signal.SIGINT, ctrl_c)
    progress.close()
    results.close()
    sweep_s = time.monotonic() - started

    rows = [r for r in read_rows(results.path) if (r["episode"], r["method"]) in {t.key for t in tasks}]
    by_id = {e.id: e for e in episodes}
    write_failures(rows, by_id, out)
    if args.rerun_failures and DEFAULT_METHOD in methods:
        rerun_default_failures(
            rows, by_id, out, DEFAULT_METHOD, args.rerun_failures, args.quiet, args.mode, args.real_time_factor
        )
    summary = report(out, suite.name, methods, families)
    print((out / "table.md").read_text())
    print(f"sweep: {len(todo)} tasks in {sweep_s / 60:.1f} min wall; outputs in {out}")
    errors = sum(r["outcome"] == ERROR for r in rows)
    if not args.quiet:
        total = summary["results"]
        print("success (total): " + ", ".join(f"{m} {100 * total[m]['total']['success_rate']:.0f} %" for m in total))
    return EXIT_ERRORS if errors else EXIT_OK


def _interrupt(signum, frame) -> None:
    INTERRUPTED.set()  # in case the KeyboardInterrupt lands inside a solve, which swallows it
    raise KeyboardInterrupt


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    if args.report is not None:
        try:
            report(args.report)
        except ValueError as exc:
            print(f"nmpc-lbf eval: {exc}", file=sys.stderr)
            return EXIT_USAGE
        print((args.report / "table.md").read_text())
        return EXIT_OK
    return run_suite(args)
