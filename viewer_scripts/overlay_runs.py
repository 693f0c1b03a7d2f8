#!/usr/bin/env python3
"""Overlay two or more results folders (e.g. baseline and adaptive) in one viewer.

    python viewer_scripts/overlay_runs.py out/baseline out/adaptive
    python viewer_scripts/overlay_runs.py out/baseline out/adaptive --save both.rrd

Each folder's trajectory.csv is logged under ``runs/<folder name>/...`` in one recording;
the blueprint overlays every run's states, curvature and control in shared plots, each
run in its own colour (its estimates in a lighter shade).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import rerun as rr

from needlesim.errors import NeedlesimError
from needlesim.recording import (
    Recorder,
    add_sink_args,
    close_stream,
    make_blueprint,
    open_stream,
)
from needlesim.recording.results import read_results_dir

# Tableau colours: distinct on the viewer's dark background.
PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (140, 86, 75)]


def run_names(folders: list[Path]) -> list[str]:
    """Entity-safe, unique names from the folder names (a, b, b -> a, b, b_2)."""
    names: list[str] = []
    for f in folders:
        base = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in f.resolve().name)
        name, k = base or "run", 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+", help="results folders")
    add_sink_args(parser)
    args = parser.parse_args(argv)
    try:
        runs = [read_results_dir(f) for f in args.results]
    except NeedlesimError as exc:
        print(exc, file=sys.stderr)
        return 2
    names = run_names(args.results)
    prefixes = [f"runs/{n}" for n in names]
    with_clearance = any("min_clearance" in cols for cols, _, _ in runs)
    # the Events panel only where a run has events (an empty one only takes room)
    with_events = any(len(events) for _, _, events in runs)
    blueprint = make_blueprint(prefixes, with_clearance=with_clearance, with_events=with_events)
    stream, _, warnings = open_stream(args, None, blueprint=blueprint)
    stream.send_recording_name(" vs ".join(names))
    for i, ((cols, _, events), name, prefix) in enumerate(zip(runs, names, prefixes, strict=True)):
        color = PALETTE[i % len(PALETTE)]
        rec = Recorder(stream, prefix=prefix, color=color, name=name)
        rec.log_result(cols, events=events)
    warnings += close_stream(stream)
    for w in warnings:
        print(w, file=sys.stderr)
    rr.script_teardown(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
