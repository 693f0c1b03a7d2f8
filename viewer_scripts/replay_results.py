#!/usr/bin/env python3
"""Replay a results folder (trajectory.csv + summary.json) into a recording or a viewer.

    python viewer_scripts/replay_results.py out/run1                    # spawn a viewer
    python viewer_scripts/replay_results.py out/run1 --save run1.rrd    # headless, to a file
    python viewer_scripts/replay_results.py out/run1 --model scene.xml --connect

The scene is drawn from ``--model`` (an MJCF file) or else from the summary's ``model``
entry when that names an existing file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import rerun as rr

from needlesim.errors import NeedlesimError
from needlesim.recording import Recorder, add_sink_args
from needlesim.recording.results import read_results_dir


def _load_model(path: Path):
    import mujoco

    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        raise NeedlesimError(
            f"does not compile ({exc}); allowed: an MJCF file", file=str(path)
        ) from exc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="results folder with trajectory.csv")
    parser.add_argument("--model", type=Path, default=None, help="MJCF scene to draw")
    add_sink_args(parser)
    args = parser.parse_args(argv)
    try:
        cols, summary, events = read_results_dir(args.results)
        model_path = args.model
        if model_path is None and isinstance(summary.get("model"), str):
            candidate = (args.results / summary["model"]).resolve()
            model_path = candidate if candidate.is_file() else None
        model = _load_model(model_path) if model_path is not None else None
    except NeedlesimError as exc:
        print(exc, file=sys.stderr)
        return 2
    rec = Recorder.from_args(
        args,
        None,
        with_clearance="min_clearance" in cols,
        recording_name=args.results.resolve().name,
    )
    if model is not None:
        rec.log_scene(model)
    if summary:
        rec.stream.log(
            "summary",
            rr.TextDocument(json.dumps(summary, indent=2), media_type="text/markdown"),
            static=True,
        )
    rec.log_result(cols, events=events)
    rec.close()
    for w in rec.warnings:
        print(w, file=sys.stderr)
    rr.script_teardown(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
