"""A snapshot of every bundled scenario's run, to compare the bits before and after a
change: a sha256 over every trajectory column (float64 bytes), the summary and the plans.

    MUJOCO_GL=egl python benchmarks/snapshot.py before.json      # on the old commit
    MUJOCO_GL=egl python benchmarks/snapshot.py after.json       # on the new one
    python benchmarks/snapshot.py --compare before.json after.json

Prints one line per scenario; with --compare, which scenarios differ (exit status 1 if
any does).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys


def snapshot() -> dict:
    import numpy as np

    import needlesim

    out = {}
    runs = [(name, needlesim.load(name)) for name in needlesim.list_scenarios()]
    # every estimator x controller the kernel has, on each mode and integrator, with
    # noise in the sampled mode (the bundled scenarios do not cover them all)
    base = needlesim.load("paper_adaptive").replace(insertion={"length": 0.1})
    for obs in ("none", "high_gain"):
        for ctrl in ("none", "kallem_cowan", "adaptive"):
            for mode in ("sampled", "rk4", "dopri5", "rodas4"):
                m = (
                    {"mode": "sampled", "noise": 1e-5}
                    if mode == "sampled"
                    else {"mode": "continuous", "integrator": mode}
                )
                m["type"] = "state" if obs == "none" else "x"
                v = base.replace(observer={"type": obs}, controller={"type": ctrl}, measurement=m)
                runs.append((f"{obs}+{ctrl}+{mode}", v))
    for name, sc in runs:
        r = needlesim.simulate(sc)
        h = hashlib.sha256()
        for k in sorted(r.columns):
            h.update(k.encode())
            h.update(np.ascontiguousarray(r.columns[k], dtype=float).tobytes())
        plans = [[float(l), [sg.to_dict() for sg in p.segments], p.found] for l, p in r.plans]
        out[name] = {"columns": h.hexdigest(), "summary": r.summary.to_dict(), "plans": plans}
        print(f"{name:28s} {h.hexdigest()[:12]} {r.summary.stopped_reason}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="OUT.json, or two files with --compare")
    ap.add_argument("--compare", action="store_true")
    args = ap.parse_args(argv)
    if not args.compare:
        with open(args.files[0], "w") as fh:
            json.dump(snapshot(), fh, indent=1, default=str)
        return 0
    a, b = (json.load(open(f)) for f in args.files[:2])
    differ = 0
    for name in sorted(set(a) | set(b)):
        same = a.get(name) == b.get(name)
        differ += not same
        print(f"{name:28s} {'same' if same else 'DIFFERS'}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
