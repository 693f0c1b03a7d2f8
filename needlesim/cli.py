"""The ``needlesim`` command line. The only module that prints or exits."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings
from pathlib import Path

# Offscreen rendering on the CPU (Mesa EGL) unless the user chose another backend;
# this must happen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from . import __version__, api  # noqa: E402
from ._io import make_folder  # noqa: E402
from .errors import NeedlesimError, NeedlesimWarning  # noqa: E402


def _warn(message: str) -> None:
    print(f"needlesim: warning: {message}", file=sys.stderr)


_default_show = warnings.showwarning


def _default_out(path: str) -> Path:
    return Path("out") / Path(path).stem


def _fmt(value, unit: str = "", none: str = "n/a") -> str:
    """A summary number for people: 4 significant digits, ``none`` for null (NaN)."""
    return none if value is None else f"{value:.4g}{unit}"


def cmd_run(args) -> int:
    out = Path(args.out) if args.out else _default_out(args.scenario)
    sinks = None if args.no_recording else args
    scen = _load(args.scenario, args.set)
    _render_note(scen)
    bar: list[_Progress] = []

    def progress(done: int, total: int) -> None:  # rows done: a long run's steps so far
        if not bar:
            bar.append(_Progress(total, unit="step", quiet_s=RUN_PROGRESS_AFTER_S))
        bar[0].update(done - bar[0].n)

    try:
        result = api.run(scen, out, recording=sinks is not None, sinks=sinks, warn=_warn,
                         progress=progress, trajectory_format=args.trajectory_format)  # fmt: skip
        if getattr(args, "whole_process", False):  # the results are whole: a Ctrl-C now
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # would only cut the line below
    except KeyboardInterrupt:
        for b in bar:  # (before the line below; closing twice is a no-op)
            b.close()
        if (out / "summary.json").exists():  # removed at the start, written last
            print(f"needlesim: interrupted after the run ended; its results in {out} are "
                  "complete", file=sys.stderr)  # fmt: skip
            return 130
        raise
    finally:  # (the bar ends before any line that follows it, an error's included)
        for b in bar:
            b.close()
    summary = result.summary.to_dict()
    if result.plans:  # a planar run: how the plan went
        err, clear, xm = summary["target_error"], summary["min_clearance"], summary["max_abs"]["x"]
        first = result.plans[0][1]
        timed = sum(a.reason == "time_limit" for a in result.plan_attempts)
        notes = "" if first.found else f", no first plan ({first.reason}: {first.message})"
        if timed:
            notes += (f", {timed} planning attempts ended by the wall-clock guard "
                      "planning.time_limit (their plans depend on the machine)")  # fmt: skip
        print(
            f"{out}: {summary['stopped_reason']} at l = {_fmt(summary['final_l'], ' m')}, "
            f"target error {_fmt(None if err is None else err * 1e3, ' mm')}, "
            f"min clearance {_fmt(None if clear is None else clear * 1e3, ' mm')}, "
            f"{len(result.plans) - 1} replans, "
            f"max |x| {_fmt(None if xm is None else xm * 1e3, ' mm')}{notes}"
        )
    else:
        scene = "".join(  # a scene's target and obstacles, where it has them
            f", {label} {summary[key] * 1e3:.3g} mm"
            for key, label in (("target_error", "target error"), ("min_clearance", "min clearance"))
            if summary.get(key) is not None
        )
        print(
            f"{out}: {summary['stopped_reason']} at l = {_fmt(summary['final_l'], ' m')}, "
            f"settled {_fmt(summary['settle_length'], ' m', 'never')}, "
            f"final kappa_hat {_fmt(summary['final_kappa_hat'], ' 1/m')}{scene}"
        )
    if summary["stopped_reason"] == "interrupted":
        print(f"needlesim: interrupted; the rows computed so far are in {out}", file=sys.stderr)
        return 130
    if summary["stopped_reason"] == "no_plan":
        print(
            f"needlesim: no first plan was found, so nothing was inserted; allowed: a larger "
            f"planning.max_expansions (now {scen['planning']['max_expansions']}), another "
            "seed or planner, or planning.on_no_plan = 'straight' to insert straight ahead",
            file=sys.stderr,
        )
        return 1
    if summary["stopped_reason"] == "integration_stalled":
        print(
            f"needlesim: the integrator stalled (its step underflowed or it took "
            f"{_max_steps():,} steps); the rows computed so far are in {out}; allowed: a "
            "larger measurement.atol or rtol (an observer eps of a few um needs atol >= "
            "~1e-7), measurement.integrator = 'rodas4' for a stiff loop, or measurement.mode "
            "= 'sampled'",
            file=sys.stderr,
        )
        return 1
    return 0


#: A run streaming its rows (a recording, or a scene) shows its progress once it has
#: taken this long (s): a bar on a terminal, a line in a log.
RUN_PROGRESS_AFTER_S = 2.0


def _max_steps() -> int:
    from .loop.integrators import DP_MAX_STEPS

    return DP_MAX_STEPS


#: A render-mode control step (both cameras rendered and segmented) on this project's
#: 2-core CPU machine: about a fixed part plus a part per megapixel of one camera
#: (measured on obstacles_ekf: 24 ms at 640 x 480, 207 ms at 1920 x 1440; the renders
#: draw no shadows, see imaging.Imager.render).
RENDER_S_PER_STEP = (0.001, 0.075)


def _render_note(scen) -> None:
    """Render mode renders two camera images per control step: say how long it will take
    before starting, when that is more than a few seconds."""
    im = scen["imaging"]
    if not scen["scene"]["model"] or im["mode"] != "render":
        return
    from .loop.batch import Batch

    steps = Batch.from_scenarios([scen]).steps + 1
    t = steps * (RENDER_S_PER_STEP[0] + RENDER_S_PER_STEP[1] * im["width"] * im["height"] / 1e6)
    if t > 5.0:
        print(f"needlesim: note: render mode renders 2 camera images of {im['width']} x "
              f"{im['height']} px at each of {steps} control steps: about {t:.0f} s on a "
              "2-core CPU (imaging.mode = 'analytic' projects instead)",
              file=sys.stderr)  # fmt: skip


def _load(name: str, sets: list[str] | None):
    """A scenario from the command line: --set values are read as TOML."""
    from . import scenario

    path = scenario.resolve(name)
    if not path.exists():
        api.load(name)  # the one-line error that names the bundled scenarios
    return scenario.load(path, sets or [])


def cmd_list(args) -> int:
    for name, description in api.list_scenarios().items():
        print(f"{name:28s} {description}")
    return 0


# ---- paper (needlesim.paper_case) ------------------------------------------------
def cmd_paper(args) -> int:
    from . import paper_case as paper

    out = Path(args.out)
    res = paper.run_case(out, sinks=args, warn=_warn, do_sweep=args.sweep)
    summaries, paths = res["summaries"], res["paths"]
    for key, s in summaries.items():
        x_mm = None if s["final_abs"]["x"] is None else s["final_abs"]["x"] * 1e3
        print(
            f"{out / key}: settled {_fmt(s['settle_length'], ' m', 'never')}, "
            f"final |x| {_fmt(x_mm, ' mm')}"
        )
    for p in paths.values():
        print(p)
    return 0


# ---- end paper --------------------------------------------------------------


def recording_args(parser: argparse.ArgumentParser) -> None:
    """Rerun's own script flags (--headless, --connect, --serve, --url, --save)."""
    from .sink_args import add_sink_args

    add_sink_args(parser)


# ---------------------------------------------------------------- sweep (batch)


class _Progress:
    """Items done out of a total, on stderr: a tqdm bar on a terminal, closed as the last
    item lands (a sweep's tables and plots come after); in a log (stderr not a terminal)
    a plain line every LOG_EVERY_S seconds and one at the end, instead of a bar whose
    carriage returns a log keeps (its final line twice).

    ``quiet_s``: for a run's steps: nothing shows (bar or line) until this many seconds
    have passed, and a log's lines come every LOG_EVERY_S after that, so a run of a few
    ms says nothing and a long one tells early that it is under way.
    """

    LOG_EVERY_S = 30.0

    def __init__(self, total: int, done: int = 0, unit: str = "run", quiet_s: float = 0.0):
        import time

        self.total, self.n, self.unit, self._clock = total, done, unit, time.monotonic
        self._quiet_until = self._clock() + quiet_s
        self._last = self._clock() + (quiet_s - self.LOG_EVERY_S if quiet_s else 0.0)
        self._bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit=unit, file=sys.stderr,
                             delay=quiet_s)  # fmt: skip

    def update(self, k: int) -> None:
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            if self.n >= self.total:
                self.close()
            return
        now = self._clock()
        due = self.n >= self.total or now - self._last >= self.LOG_EVERY_S
        if due and now >= self._quiet_until:
            self._last = now
            print(f"needlesim: {self.n} of {self.total} {self.unit}s done", file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


#: How `needlesim sweep --workers N` starts its workers when the command line is the
#: whole process. It has no thread but OpenBLAS's when they start (OpenBLAS stops its
#: threads around a fork; the progress bar comes later), so on Linux they are forked:
#: ready at once, where a spawned worker spends ~0.3 s importing. An in-process
#: ``main([...])`` and a library call spawn (run_sweep's default): their process may
#: have threads that a fork would copy in a bad state.
SWEEP_START_METHOD = "fork" if sys.platform == "linux" else "spawn"


def cmd_sweep(args) -> int:
    from . import sweeps as sweep
    from .errors import ScenarioError

    record = []
    for part in (args.record or "").split(","):
        if part.strip():
            try:
                record.append(int(part))
            except ValueError:
                raise ScenarioError(
                    f"got {part.strip()!r}; allowed: comma-separated run indices", file="--record"
                ) from None
    spec = sweep.SweepSpec.build(
        args.scenario, args.set or [], args.vary or [], args.runs, args.chunk_size, record
    )
    out = Path(args.out) if args.out else Path("out") / f"{Path(args.scenario).stem}_sweep"
    bars: list[_Progress] = []

    def start(total, done):
        bars.append(_Progress(total, done))

    def close():
        for b in bars:
            b.close()

    try:
        res = sweep.run_sweep(
            spec, out, args.workers, args.scheduler, progress=lambda k: bars[0].update(k),
            max_chunks=args.max_chunks, on_start=start, plots=not args.no_plots,
            start_method=SWEEP_START_METHOD if getattr(args, "whole_process", False) else "spawn",
        )  # fmt: skip
    except KeyboardInterrupt:
        close()
        print(
            f"needlesim: interrupted; finished chunks are kept in {out}; "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    finally:
        close()
    if not res.complete:
        print(
            f"{out}: {res.chunks_skipped + res.chunks_done} of {res.chunks_total} chunks done "
            "(chunk limit); rerun without --max-chunks to finish"
        )
        return 0
    agg = res.aggregates
    print(
        f"{out}: {agg['runs']} runs, success rate {agg['success_rate']:.3f}, "
        f"settled {agg['counts']['settled']}, not NaN-free {agg['counts']['not_nan_free']}, "
        f"stopped {agg['counts']['stopped']} ({res.chunks_skipped} chunks resumed)"
    )
    return 0


def _add_sweep_parser(sub) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo sweep: many runs with sampled fields")
    p.add_argument("scenario", help="a scenario file, or the name of a bundled one")
    p.add_argument(
        "--vary",
        action="append",
        metavar="KEY=DIST",
        help="uniform(a,b), normal(m,s), grid(a,b,n) or choice(v,...) over a field, e.g. "
        "needle.kappa=uniform(4,8), controller.poles[0]=grid(-30,-20,5)",
    )
    p.add_argument("--runs", type=int, help="number of runs (default: the grid's size)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field")
    p.add_argument("--workers", type=int, default=1,
                   help="local processes, this one included (default 1)")  # fmt: skip
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--out", help="results folder (default: out/<scenario>_sweep)")
    p.add_argument("--chunk-size", type=int, default=200, help="runs per chunk file")
    p.add_argument("--max-chunks", type=int, help="stop after this many new chunks (resume later)")
    p.add_argument(
        "--record", metavar="RUNS", help="write the full trajectories of these runs, e.g. 0,17"
    )
    p.add_argument(
        "--no-plots", action="store_true", help="write the tables only, no plots/ (~1 s less)"
    )
    p.set_defaults(func=cmd_sweep)


# ---------------------------------------------------------------- end sweep


# ---------------------------------------------------------------- planning


def cmd_plan(args) -> int:
    from .planning.report import plan_points_3d, write_plan

    scen = _load(args.scenario, args.set)
    out = make_folder(Path(args.out) if args.out else _default_out(args.scenario))
    p = api.plan(scen, args.planner, args.seed)
    paths = write_plan(out, api.planar_problem(scen), p)
    if not args.no_recording:
        from . import recording
        from .scene_loop import environment_for

        env = environment_for(scen, 1)
        try:
            rec = recording.Recorder.from_args(args, out, recording_name=f"{scen['name']} plan")
            for w in rec.warnings:
                _warn(w)
            rec.log_scene(env.scene.model, env.scene.data)
            rec.log_planned_path("plan", plan_points_3d(p))
            for w in rec.close():
                _warn(w)
        finally:
            env.close()
    what = "found" if p.found else f"not found ({p.reason}: {p.message})"
    print(f"{paths['json']}: {p.planner} {what} in {p.planning_time_s * 1e3:.1f} ms, "
          f"{len(p.segments)} segments, predicted target error "
          f"{_fmt(p.predicted_target_error * 1e3, ' mm')}")  # fmt: skip
    return 0 if p.found else 1


def cmd_compare(args) -> int:
    from .planning import compare

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    out = make_folder(Path(args.out) if args.out else Path("out") / "compare")
    scens = [_load(name, args.set) for name in args.scenarios]
    total = args.runs * len(planners) * len(scens)
    bar = _Progress(total)
    try:
        res = compare.run(scens, planners, args.runs, out, args.workers, args.scheduler,
                          progress=bar.update)  # fmt: skip
    finally:
        bar.close()
    print(compare.markdown(res["table"]))
    print(f"{out}: runs.csv, table.md, table.csv, plots/, recordings/")
    return 0


def cmd_planar_random(args) -> int:
    from .planning.defaults import EXECUTION_TOML
    from .planning.random_scene import random_problem, to_toml

    out = make_folder(Path(args.out))
    for j in range(args.count):
        seed = args.seed + j
        name = f"random_{seed:04d}"
        try:
            problem = random_problem(seed, n_obstacles=args.obstacles)
        except ValueError as exc:  # no feasible scene with these settings
            raise NeedlesimError(f"{exc}; allowed: fewer obstacles or another seed",
                                 field="--obstacles") from None  # fmt: skip
        text = to_toml(problem, name, seed=seed)
        path = out / f"{name}.toml"
        path.write_text(text.rstrip() + "\n\n" + EXECUTION_TOML)
        scenario_check = _load(str(path), None)  # it loads (one-line error otherwise)
        print(f"{path}: {len(scenario_check['planar']['obstacles'])} obstacles")
    return 0


def _add_planning_parsers(sub) -> None:
    p = sub.add_parser("plan", help="plan a planar scenario: plan.json, path.csv, plan.png")
    p.add_argument("scenario", help="a planar scenario (e.g. planar/target_behind)")
    p.add_argument("--planner", choices=("rrt", "smr", "ompl"),
                   help="default: the scenario's planning.planner")  # fmt: skip
    p.add_argument("--seed", type=int, help="default: the scenario's seed")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field")
    p.add_argument("--out", help="results folder (default: out/<scenario>)")
    p.add_argument("--no-recording", action="store_true", help="write no Rerun recording")
    recording_args(p)
    p.set_defaults(func=cmd_plan)

    c = sub.add_parser("compare", help="planners executed in 3D under the scenarios' uncertainty")
    c.add_argument("scenarios", nargs="+", help="planar scenarios")
    c.add_argument("--planners", default="rrt,smr", help="comma-separated: rrt, smr, ompl")
    c.add_argument("--runs", type=int, default=20, help="runs per scenario and planner")
    c.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field")
    c.add_argument("--workers", type=int, default=1,
                   help="local processes, this one included (default 1)")  # fmt: skip
    c.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:PORT")
    c.add_argument("--out", help="results folder (default: out/compare)")
    c.set_defaults(func=cmd_compare)

    r = sub.add_parser("planar-random", help="random planar scenarios (TOML files)")
    r.add_argument("--seed", type=int, default=0, help="first seed")
    r.add_argument("--count", type=int, default=1, help="how many scenes")
    r.add_argument("--obstacles", type=int, default=6, help="obstacles per scene")
    r.add_argument("--out", default="out/planar_random", help="folder for the TOML files")
    r.set_defaults(func=cmd_planar_random)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlesim", description="Image-guided bevel-tip needle steering in 3D."
    )
    parser.add_argument("--version", action="version", version=f"needlesim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p_run = sub.add_parser("run", help="run one scenario headless")
    p_run.add_argument("scenario", help="a scenario file, or the name of a bundled one")
    p_run.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field, e.g. --set controller.adaptation_gain=0.1",
    )
    p_run.add_argument("--out", help="results folder (default: out/<scenario>)")
    p_run.add_argument(
        "--no-recording",
        action="store_true",
        help="write no Rerun recording (the CSV and JSON are the same)",
    )
    p_run.add_argument(
        "--trajectory-format",
        choices=["csv", "npz"],
        default="csv",
        help="trajectory.csv (default), or trajectory.npz: the same columns as numpy "
        "arrays, bit for bit, ~20x faster to write (numpy.load reads it)",
    )
    recording_args(p_run)
    p_run.set_defaults(func=cmd_run)

    p_list = sub.add_parser("list", help="list the bundled scenarios")
    p_list.set_defaults(func=cmd_list)

    # ---- paper (needlesim.paper_case) --------------------------------------------
    p_paper = sub.add_parser("paper", help="the paper's case: figures, table, analysis")
    p_paper.add_argument("--out", default="out/paper", help="results folder")
    p_paper.add_argument("--sweep", action="store_true", help="also write sweep.md (~1 min)")
    recording_args(p_paper)
    p_paper.set_defaults(func=cmd_paper)
    # ---- end paper ----------------------------------------------------------

    _add_sweep_parser(sub)
    _add_planning_parsers(sub)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """needlesim's own warnings as one line each; others as Python shows them."""
    if issubclass(category, NeedlesimWarning):
        _warn(str(message))
    else:
        _default_show(message, category, filename, lineno, file, line)


class _NoPandas:
    """An import finder that makes pandas unimportable in a ``needlesim`` process.

    The command line never handles a pandas object, but pyarrow (under Rerun) imports
    pandas, when it is installed, at its first conversion of a Python list, only to ask
    whether the list is a pandas object: 0.2-0.35 s of a 0.7 s recorded run. pyarrow
    then remembers "no pandas" for that question for the rest of the process, so the
    finder is installed only when the command line is the whole process (``main()``
    with no argv), never for an in-process ``main([...])`` whose caller may use pandas.
    """

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(
                f"No module named {name!r} (not used by the needlesim command line)", name=name
            )
        return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # Only a whole process forks sweep workers: an in-process caller may have threads
    # (Rerun's, after a recorded run) that a fork would copy in a bad state.
    args.whole_process = argv is None
    finder = _NoPandas() if argv is None else None
    if finder is not None:
        sys.meta_path.insert(0, finder)
    rc = None
    try:
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _show_warning
                rc = _main(args)
        finally:
            if finder is not None:
                sys.meta_path.remove(finder)
        if argv is None and rc == 0:  # the command's work is done: a Ctrl-C now would only
            # turn a finished run's exit status into death by SIGINT, in the interpreter's
            # exit
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    except KeyboardInterrupt:
        # A Ctrl-C that lands after the command returned (leaving the warnings context,
        # removing the finder: a few bytecodes, once seen in CI 5 ms after summary.json
        # appeared) does not change a finished command's status; before that, _main
        # has already turned it into its one line and 130.
        if finder is not None and finder in sys.meta_path:
            sys.meta_path.remove(finder)
        if rc is None:
            print("needlesim: interrupted", file=sys.stderr)
            rc = 130
        if argv is None and rc == 0:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    if "rerun" in sys.modules and argv is None:
        from .recording.sinks import STUCK

        if STUCK:  # Rerun's exit handler would wait for the stuck sink forever
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
    return rc


def _main(args) -> int:
    try:
        return args.func(args)
    except NeedlesimError as exc:
        print(f"needlesim: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a folder that cannot be written, a full disk, ...
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"needlesim: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("needlesim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
