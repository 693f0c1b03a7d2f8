"""Fuzz needlesim's command line and loop: malformed inputs must be one-line errors,
valid random scenarios must run without a crash, and "completed" must mean finite.

Malformed inputs are derived from the bundled scenarios: every field of each set to
values no user means (out of range, non-finite, huge, the wrong type, an unknown key)
through ``--set``, and each file truncated at random points, with junk bytes, or nested
too deeply. Each goes through ``needlesim.cli.main`` in this process: exit status 2 and
one ``needlesim: error:`` line count as a clean error; any exception is a traceback; a
run past ``--timeout`` s is a hang. Inputs that happen to be valid are run briefly and
checked like the valid ones.

Valid random scenarios cover every structure (controller x observer x measurement x
mode, with and without a scene, planar ones) with field values drawn inside their
declared ranges, on short insertions; each is simulated: any exception is a crash, a
"completed" run with a non-finite row is a failure.

    MUJOCO_GL=egl python benchmarks/fuzz.py                  # the full run (~4 min)
    MUJOCO_GL=egl python benchmarks/fuzz.py --malformed 40 --valid 30   # CI's subset

Prints the counts; exit status 1 if anything but clean errors and clean runs was seen.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import needlesim
from needlesim import cli, scenario

BAD_VALUES = [
    "-1e308",
    "1e308",
    "nan",
    "inf",
    "-inf",
    "18446744073709551616",
    "-1",
    "0",
    "'text'",
    "true",
    "[1, 2]",
    "{a = 1}",
    "[[[[[[1]]]]]]",
    "1" + "0" * 400,
]  # fmt: skip  (the last: an integer no float holds)
SHORT = ["--set", "insertion.length=0.01"]


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang


def malformed_inputs(rng: random.Random, tmp: Path) -> list[list[str]]:
    """Command lines (argument lists) with one malformed input each."""
    out = []
    names = list(needlesim.list_scenarios())
    for name in names:
        s = needlesim.load(name)
        for section, fields in scenario.SCHEMA.items():
            for key in fields:
                dotted = key if section == "" else f"{section}.{key}"
                for v in rng.sample(BAD_VALUES, 2):
                    out.append(["run", name, "--set", f"{dotted}={v}"])
        out.append(["run", name, "--set", "needle.unknown_key=1"])
        out.append(["run", name, "--set", "nosection.key=1"])
        text = Path(s.path).read_text()
        for j in range(4):  # truncated at a random point
            f = tmp / f"{name.replace('/', '_')}_cut{j}.toml"
            f.write_text(text[: rng.randrange(1, len(text))])
            out.append(["run", str(f)])
        f = tmp / f"{name.replace('/', '_')}_junk.toml"
        f.write_bytes(
            text.encode()[: len(text) // 2] + bytes(rng.randrange(256) for _ in range(64))
        )
        out.append(["run", str(f)])
    deep = tmp / "deep.toml"
    deep.write_text("[a]\nb = " + "[" * 5000 + "]" * 5000 + "\n")
    out.append(["run", str(deep)])
    for v in ("needle.kappa=uniform(4)", "needle.kappa=grid(1,2,100000000)",
              "seed=uniform(1,2)", "needle.kappa=banana(1,2)"):  # fmt: skip
        out.append(["sweep", "paper_adaptive", "--vary", v, "--runs", "2"])
    out.append(["sweep", "paper_adaptive", "--runs", "2", "--scheduler", "banana"])
    out.append(["sweep", "paper_adaptive", "--runs", "2", "--max-chunks", "-1"])
    out.append(["run", "paper_adaptve"])
    for planners in ("", ",", "rrt,rrt", "astar", "rrt,,smr"):
        out.append(["compare", "planar/open_central", "--planners", planners, "--runs", "1"])
    for w in ("0", "-1", "1000000"):
        out.append(["compare", "planar/open_central", "--workers", w, "--runs", "1"])
        out.append(["sweep", "paper_adaptive", "--workers", w, "--runs", "2"])
    for seed in ("-1", "18446744073709551616"):
        out.append(["plan", "planar/open_central", "--seed", seed, "--no-recording"])
    out += planar_tables(rng, tmp)
    for flag in ("--obstacles", "--seed", "--count"):
        for v in ("-1", "1000000", "18446744073709551616"):
            out.append(["planar-random", flag, v])
    return out


#: Mutations of a [planar] table's obstacle list: (label, function of the list).
_OBSTACLE_MUTATIONS = [
    ("too many", lambda obs: obs * (600 // max(1, len(obs)) + 1)),
    ("zero-size rect", lambda obs: [{"shape": "rect", "min": [0.05, 0.05], "max": [0.05, 0.06]}]),
    ("names a, a_2, a", lambda obs: [{"shape": "circle", "center": [0.02 + 0.01 * i, 0.05],
                                      "radius": 0.002, "name": n}
                                     for i, n in enumerate(("a", "a_2", "a"))]),
    ("shape", lambda obs: [{"shape": "hexagon", "center": [0.05, 0.05], "radius": 0.01}]),
    ("not a table", lambda obs: [0]),
    ("far away", lambda obs: [{"shape": "circle", "center": [1e308, 0.05], "radius": 0.01}]),
]  # fmt: skip


def planar_tables(rng: random.Random, tmp: Path) -> list[list[str]]:
    """plan and run on planar scenario files whose [planar] table is malformed: a field
    set to a bad value (BAD_VALUES), an obstacle list mutated, the table not a table."""
    import tomllib

    out = []
    for name in [n for n in needlesim.list_scenarios() if n.startswith("planar/")]:
        raw = tomllib.loads(Path(needlesim.load(name).path).read_text())
        stem = name.replace("/", "_")
        variants = []
        for dotted in ("start.y", "start.heading", "target.tolerance", "margin",
                       "workspace.min", "obstacles"):  # fmt: skip
            for v in rng.sample(BAD_VALUES, 2):
                variants.append((dotted, v))
        texts = []
        for dotted, v in variants:
            head, _, key = dotted.rpartition(".")
            t = Path(needlesim.load(name).path).read_text()
            section = "[planar." + head + "]" if head else "[planar]"
            texts.append(_set_in_table(t, section, key, v))
        for _label, mutate in _OBSTACLE_MUTATIONS:
            obs = mutate(list(raw["planar"].get("obstacles", [])))
            texts.append(_toml({**raw, "planar": {**raw["planar"], "obstacles": obs}}))
        for bad in (0, [], False, "text"):  # [planar] not a table
            texts.append(_toml({**raw, "planar": bad}))
        for j, text in enumerate(texts):
            f = tmp / f"{stem}_planar{j}.toml"
            f.write_text(text)
            out.append(["plan", str(f), "--no-recording"])
            out.append(["run", str(f)])
    return out


def _set_in_table(text: str, section: str, key: str, value: str) -> str:
    """The TOML text with ``key = value`` in ``section`` (added after the header)."""
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if ln.strip() == section:
            j = i + 1
            while j < len(lines) and not lines[j].startswith("["):
                if lines[j].split("=")[0].strip() == key:
                    lines[j] = f"{key} = {value}"
                    return "\n".join(lines) + "\n"
                j += 1
            lines.insert(i + 1, f"{key} = {value}")
            return "\n".join(lines) + "\n"
    return text + f"\n{section}\n{key} = {value}\n"


def _toml(raw: dict) -> str:
    """A scenario's raw tables as TOML text (top-level values first, tables inline)."""
    import json

    def value(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, bool):
            return "true" if v else "false"
        return json.dumps(v) if isinstance(v, str) else repr(v)

    lines = []
    for k, v in raw.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {value(v)}")
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"{k} = {value(v)}")
    return "\n".join(lines) + "\n"


#: Python values no caller means, for the API's arguments.
BAD_OBJECTS = [None, 5, -1, 0.5, 10**400, float("nan"), "", "paper_adaptve", "\x00", "a" * 5000,
               [], {}, [None], (1, 2), True, object(), np.array([1.0]), b"bytes"]  # fmt: skip


def api_calls(rng: random.Random, tmp: Path) -> list[tuple[str, object]]:
    """(label, call) pairs: the Python API given one bad argument each; each must raise
    a one-line :class:`needlesim.NeedlesimError` naming it (or run, if the value was
    valid after all)."""
    from needlesim import controllers, estimators, sensors, sweeps

    s = needlesim.load("paper_adaptive", {"insertion.length": 0.01})
    short = needlesim.simulate(s)
    planar = needlesim.load("planar/open_central")
    out = []
    for bad in BAD_OBJECTS:
        out += [
            (f"load({bad!r:.40})", lambda b=bad: needlesim.load(b)),
            (f"simulate({bad!r:.40})", lambda b=bad: needlesim.simulate(b)),
            (f"simulate(s, record={bad!r:.40})", lambda b=bad: needlesim.simulate(s, record=b)),
            (f"simulate(s, threads={bad!r:.40})", lambda b=bad: needlesim.simulate(s, threads=b)),
            (f"simulate(s, engine={bad!r:.40})", lambda b=bad: needlesim.simulate(s, engine=b)),
            (f"simulate(s, environment={bad!r:.40})",
             lambda b=bad: needlesim.simulate(s, environment=b)),
            (f"plan(planar, seed={bad!r:.40})", lambda b=bad: needlesim.plan(planar, "rrt", b)),
            (f"plan(planar, {bad!r:.40})", lambda b=bad: needlesim.plan(planar, b)),
            (f"estimators.register({bad!r:.40}, ...)",
             lambda b=bad: estimators.register(b, type("X", (), {}))),
            (f"controllers.register('x', {bad!r:.40})",
             lambda b=bad: controllers.register("fuzz_x", b)),
            (f"sensors.register('x', {bad!r:.40})", lambda b=bad: sensors.register("fuzz_x", b)),
            (f"compare({bad!r:.40})", lambda b=bad: needlesim.compare(b, runs=1, out=tmp)),
            (f"compare(planar, planners={bad!r:.40})",
             lambda b=bad: needlesim.compare([planar], b, runs=1, out=tmp)),
            (f"sweep(s, {bad!r:.40})", lambda b=bad: needlesim.sweep(s, b, runs=2)),
            (f"sweep(s, vary, runs={bad!r:.40})",
             lambda b=bad: needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=b)),
            (f"sweep(s, {{kappa: {bad!r:.40}}})",
             lambda b=bad: needlesim.sweep(s, {"needle.kappa": b}, runs=2)),
            (f"sweep(s, Uniform({bad!r:.40}, 8))",
             lambda b=bad: needlesim.sweep(s, {"needle.kappa": sweeps.Uniform(b, 8)}, runs=2)),
            (f"sweep(s, vary, record={bad!r:.40})",
             lambda b=bad: needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=2,
                                           record=b)),
            (f"sweep(s, vary, workers={bad!r:.40})",
             lambda b=bad: needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=2,
                                           workers=b)),
            (f"planar_random(seed={bad!r:.40})",
             lambda b=bad: needlesim.planar_random(tmp / "pr", seed=b)),
            (f"planar_random(obstacles={bad!r:.40})",
             lambda b=bad: needlesim.planar_random(tmp / "pr", obstacles=b)),
            (f"planar_random(count={bad!r:.40})",
             lambda b=bad: needlesim.planar_random(tmp / "pr", count=b)),
            (f"load(planar, planar={bad!r:.40})",
             lambda b=bad: needlesim.load("planar/open_central", planar=b)),
        ]  # fmt: skip
        if not (isinstance(bad, int) and not isinstance(bad, bool) and bad >= 1):
            out.append((f"compare(planar, runs={bad!r:.40})",
                        lambda b=bad: needlesim.compare([planar], runs=b, out=tmp)))  # fmt: skip
        if not isinstance(bad, str):  # (a string is a valid folder: it would run)
            out += [
                (f"run(s, out={bad!r:.40})", lambda b=bad: needlesim.run(s, b)),
                (f"paper(out={bad!r:.40})", lambda b=bad: needlesim.paper(b)),
                (f"compare(planar, out={bad!r:.40})",
                 lambda b=bad: needlesim.compare([planar], runs=1, out=b)),
                (f"sweep(s, vary, out={bad!r:.40})",
                 lambda b=bad: needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=2,
                                               out=b)),
                (f"planar_random(out={bad!r:.40})", lambda b=bad: needlesim.planar_random(b)),
                (f"Result.save({bad!r:.40})", lambda b=bad: short.save(b)),
            ]  # fmt: skip
    return out


def _draw(f: scenario.Field, rng: random.Random):
    """A value inside the field's declared range (log-uniform over wide ranges)."""
    if f.choices:
        return rng.choice(f.choices)
    lo = f.lo if f.lo is not None else -1.0
    hi = f.hi if f.hi is not None else 1.0
    if f.kind == "int":
        return rng.randint(int(lo), min(int(hi), int(lo) + 1000))
    if lo > 0 and hi / lo > 100:
        v = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    else:
        v = rng.uniform(lo, hi)
    return v if f.kind == "float" else [v, v, v]


STRUCTURES = [  # (controller, observer, measurement, mode, base scenario)
    (c, o, m, mode, base)
    for c in ("kallem_cowan", "adaptive", "none")
    for o, m, mode in (("high_gain", "x", "continuous"), ("high_gain", "x", "sampled"),
                       ("none", "state", "continuous"), ("none", "state", "sampled"),
                       ("ekf", "position", "sampled"))  # fmt: skip
    if not (o == "ekf" and c == "adaptive")
    for base in ("paper_adaptive",)
] + [("kallem_cowan", "ekf", "position", "sampled", "obstacles_ekf"),
     ("adaptive", "high_gain", "x", "sampled", "scene_paper_homogeneous"),
     ("kallem_cowan", "ekf", "position", "sampled", "planar/open_central")]  # fmt: skip

# Fields drawn at random for the valid runs (the rest stay as the base has them).
VARIED = ["needle.kappa", "controller.kappa_nominal", "controller.poles", "initial.x",
          "initial.beta", "initial.gamma", "observer.eps", "controller.adaptation_gain",
          "measurement.noise", "measurement.rtol", "controller.u_max", "seed"]  # fmt: skip


def valid_scenarios(n: int, rng: random.Random) -> list:
    out = []
    tries = 0
    while len(out) < n and tries < 50 * n:
        tries += 1
        c, o, m, mode, base = STRUCTURES[len(out) % len(STRUCTURES)]
        over = {"controller.type": c, "observer.type": o, "measurement.type": m,
                "measurement.mode": mode}  # fmt: skip
        if not base.startswith("planar/"):
            over["insertion.length"] = rng.uniform(0.005, 0.03)
        for dotted in rng.sample(VARIED, 4):
            sec, key = scenario.split_field(dotted)
            over[dotted] = _draw(scenario.SCHEMA[sec][key], rng)
        if over.get("measurement.noise", 0) and mode == "continuous":
            over["measurement.noise"] = 0.0
        if over.get("measurement.noise", 0) > 0.01:
            over["measurement.noise"] = 1e-3 * over["measurement.noise"]  # keep runs meaningful
        try:
            out.append(needlesim.load(base, over))
        except needlesim.ScenarioError:
            continue  # a cross-field rule (e.g. kappa_nominal outside the projection)
    return out


def _guarded(fn, timeout: float, what: str, failure: str, counts: dict, problems: list):
    """fn() under an alarm of ``timeout`` s: (True, its value), or (False, None) after
    counting a hang or (as ``failure``) an exception; a slow call (> 10 s) is printed."""
    t = time.perf_counter()
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        value = fn()
    except _Hang:
        counts["hangs"] += 1
        problems.append(f"hang: {what}")
        return False, None
    except KeyboardInterrupt:  # the user's, not the input's
        raise
    except BaseException as exc:  # noqa: BLE001 - what we are looking for
        counts[failure] += 1
        problems.append(f"{failure} {type(exc).__name__}: {exc}: {what}")
        return False, None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    if time.perf_counter() - t > 10:
        print(f"  slow ({time.perf_counter() - t:.0f} s): {what[:200]}", flush=True)
    return True, value


def _completed_but_not_finite(r) -> bool:
    if r.summary.stopped_reason != "completed" or r.columns is None:
        return False
    return not all(np.isfinite(r[k]).all() for k in ("x", "y", "z", "alpha", "beta", "gamma"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--malformed", type=int, default=0, help="at most this many (0: all)")
    ap.add_argument("--valid", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=120.0, help="s per input: a hang")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    counts = dict(inputs=0, one_line=0, ran=0, api_inputs=0, tracebacks=0, hangs=0,
                  bad_exit=0, valid=0, crashes=0, non_finite_completed=0)  # fmt: skip
    problems: list[str] = []
    old = signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            inputs = malformed_inputs(rng, tmp)
            if args.malformed:
                inputs = rng.sample(inputs, min(args.malformed, len(inputs)))
            for j, a in enumerate(inputs):
                a = [*a, "--out", str(tmp / f"o{j}")]
                if a[0] == "run":
                    a += ["--no-recording", *SHORT]
                counts["inputs"] += 1
                err = io.StringIO()

                def call(a=a, err=err):
                    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                        try:
                            return cli.main(a)
                        except SystemExit as exc:  # argparse's usage errors: exit 2, no traceback
                            return exc.code

                ok, rc = _guarded(call, args.timeout, f"{a}", "tracebacks", counts, problems)
                if not ok:
                    continue
                lines = [ln for ln in err.getvalue().splitlines() if "error" in ln]
                said = err.getvalue()
                if rc == 2 and len(lines) == 1:
                    counts["one_line"] += 1
                elif rc == 0 or (rc == 1 and ("no first plan" in said or "stalled" in said)):
                    counts["ran"] += 1  # the value was valid after all (e.g. 0 for a flag)
                else:
                    counts["bad_exit"] += 1
                    problems.append(f"exit {rc} with {lines}: {a}")
            for what, fn in api_calls(rng, tmp / "api"):
                counts["api_inputs"] += 1

                def api_call(fn=fn):
                    try:
                        fn()
                    except needlesim.NeedlesimError as exc:
                        return str(exc)
                    return None

                ok, msg = _guarded(api_call, args.timeout, what, "tracebacks", counts, problems)
                if ok and msg is not None and ("\n" in msg or "allowed" not in msg):
                    counts["bad_exit"] += 1
                    problems.append(f"not one line with what is allowed: {msg!r}: {what}")
            for s in valid_scenarios(args.valid, rng):
                counts["valid"] += 1
                what = f"{s.name} {s.to_dict()}"
                ok, r = _guarded(lambda s=s: needlesim.simulate(s), args.timeout, what, "crashes",
                                 counts, problems)  # fmt: skip
                if ok and _completed_but_not_finite(r):
                    counts["non_finite_completed"] += 1
                    problems.append(f"completed but not finite: {what}")
    finally:
        signal.signal(signal.SIGALRM, old)
    print(f"fuzz (seed {args.seed}, {time.perf_counter() - t0:.0f} s): " +
          ", ".join(f"{k} {v}" for k, v in counts.items()))  # fmt: skip
    for p in problems[:40]:
        print("  " + p[:300])
    bad = counts["tracebacks"] + counts["hangs"] + counts["bad_exit"] + counts["crashes"]
    return 1 if bad + counts["non_finite_completed"] else 0


if __name__ == "__main__":
    sys.exit(main())
