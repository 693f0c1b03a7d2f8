"""Benchmark: writing a run's trajectory, against what a user would write instead.

    MUJOCO_GL=egl python benchmarks/trajectory_write.py [--repeat 7]

The columns are those of real runs (``needlesim.simulate``): the paper case (4,001 rows)
and the stiff case of paper_case.py (eps 1e-4 m over 4 m with rodas4: 40,001 rows),
20 columns each. Timed, best of ``--repeat``, into a temporary folder:

* needlesim's writers (``needlesim.loop.result.write_trajectory``, what ``needlesim
  run`` and ``Result.save`` call): trajectory.csv (17 significant digits, so the
  values read back exactly) and trajectory.npz (``--trajectory-format npz``);
* the competitors a user would write with the same columns in hand: ``np.savetxt``
  with its default ``%.18e`` (exact too, longer lines), and ``np.save`` of the stacked
  2-D array (the floor of a binary write: one memory copy).

Every file is read back and compared with the columns, bit for bit, before its time is
printed. Then the whole process: ``needlesim run paper_adaptive --no-recording`` with
either format, best of ``--repeat`` fresh processes.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine, whole_process

import needlesim
from needlesim.loop.result import read_trajectory, write_trajectory


def columns_of(scenario) -> dict[str, np.ndarray]:
    r = needlesim.simulate(scenario)
    return {k: np.asarray(r[k]) for k in r.columns}


def best(fn, repeat: int) -> float:
    out = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t)
    return out


def writers_for(cols: dict[str, np.ndarray], tmp: Path) -> dict:
    """{what: (path, write(path), read(path) -> {column: values})}."""
    names = list(cols)
    data = np.column_stack([np.asarray(cols[n], float) for n in names])

    def columns_of_2d(a):
        return dict(zip(names, a.T, strict=True))

    return {
        "needlesim trajectory.csv": (tmp / "t.csv", lambda p: write_trajectory(p, cols),
                                     read_trajectory),
        "needlesim trajectory.npz": (tmp / "t.npz", lambda p: write_trajectory(p, cols),
                                     read_trajectory),
        "np.savetxt, default %.18e": (
            tmp / "u.csv",
            lambda p: np.savetxt(p, data, delimiter=",", header=",".join(names)),
            lambda p: columns_of_2d(np.loadtxt(p, delimiter=",")),
        ),
        "np.save of the 2-D array": (tmp / "u.npy", lambda p: np.save(p, data),
                                     lambda p: columns_of_2d(np.load(p))),
    }  # fmt: skip


def measure(label: str, cols: dict[str, np.ndarray], tmp: Path, repeat: int) -> bool:
    """Print each writer's best time and file size; False if one reads back otherwise."""
    print(f"\n{label}: {len(cols['l'])} rows x {len(cols)} columns; best of {repeat}")
    times = {}
    for what, (path, write, read) in writers_for(cols, tmp).items():
        write(path)
        back = read(path)
        if not all(np.array_equal(np.asarray(back[n], float), np.asarray(v, float),
                                  equal_nan=True) for n, v in cols.items()):  # fmt: skip
            print(f"  {what}: does not read back the same values", file=sys.stderr)
            return False
        times[what] = best(lambda w=write, p=path: w(p), repeat)
        size = path.stat().st_size / 1e6
        print(f"  {what:28s} {times[what] * 1e3:8.2f} ms  {size:6.2f} MB  (reads back exact)")
    csv, npz = times["needlesim trajectory.csv"], times["needlesim trajectory.npz"]
    print(
        f"  needlesim csv vs np.savetxt: {times['np.savetxt, default %.18e'] / csv:.2f}x "
        f"faster; npz vs csv {csv / npz:.0f}x faster; npz vs np.save "
        f"{npz / times['np.save of the 2-D array']:.1f}x slower"
    )
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    print(machine())
    stiff = needlesim.load(
        "paper_adaptive",
        {"insertion.length": 4.0, "observer.eps": 1e-4, "controller.poles": [-10, -10, -10],
         "observer.a": [3, 3, 1], "measurement.integrator": "rodas4"},
    )  # fmt: skip
    cases = [("paper case", needlesim.load("paper_adaptive")), ("stiff case", stiff)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for label, scen in cases:
            if not measure(label, columns_of(scen), tmp, args.repeat):
                return 1
        print(f"\nwhole process (fresh python, imports included; best of {args.repeat})")
        for fmt in ("csv", "npz"):
            t = whole_process(
                ["-m", "needlesim", "run", "paper_adaptive", "--no-recording", "--out",
                 str(tmp / f"run_{fmt}"), "--trajectory-format", fmt],
                args.repeat,
            )  # fmt: skip
            print(f"  needlesim run paper_adaptive --no-recording --trajectory-format {fmt}: "
                  f"{t:.3f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
