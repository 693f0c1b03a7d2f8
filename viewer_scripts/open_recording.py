#!/usr/bin/env python3
"""Open a saved recording in the Rerun viewer, with its blueprint.

    python viewer_scripts/open_recording.py out/run1/run.rrd            # spawn a viewer
    python viewer_scripts/open_recording.py run.rrd layout.rbl          # with another layout
    python viewer_scripts/open_recording.py run.rrd --connect           # into a running viewer
    python viewer_scripts/open_recording.py run.rrd --save copy.rrd     # headless re-save

The blueprint is inside files written by needlesim, so spawning ``rerun FILE`` shows the
layout. An ``.rbl`` given as second argument is loaded after the recording and replaces
it (only when spawning a viewer). With ``--connect``/``--serve``/``--save`` the recording's
chunks are re-sent with the same application and recording id, and the default needlesim
blueprint (camera views for the cameras found in the file) is sent with them.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import rerun as rr
from rerun.chunk import RrdReader

from needlesim.recording import (
    DEFAULT_GRPC_URL,
    add_sink_args,
    close_stream,
    grpc_reachable,
    make_blueprint,
)


def _blueprint_for(reader: RrdReader):
    """needlesim's default layout for what the file holds (cameras, clearance, overlays)."""
    entities = {line.split()[0] for line in reader.store().summary().splitlines() if line}
    cameras = sorted({e.split("/")[2] for e in entities if e.startswith("/cameras/")})
    runs = sorted({e.split("/")[2] for e in entities if e.startswith("/runs/")})
    prefixes = [f"runs/{r}" for r in runs] or [""]
    clearance = any("/plots/clearance" in e for e in entities)
    return make_blueprint(prefixes, camera_names=cameras, with_clearance=clearance)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path, help="a .rrd written by needlesim")
    parser.add_argument("layout", type=Path, nargs="?", default=None, help="optional .rbl")
    add_sink_args(parser)
    args = parser.parse_args(argv)
    for f in (args.recording, args.layout):
        if f is not None and not f.is_file():
            print(f"{f}: no such file; allowed: an existing .rrd / .rbl", file=sys.stderr)
            return 2
    streaming = args.connect or args.serve or args.save or args.url or args.stdout
    if not streaming:
        if args.headless:
            print(f"{args.recording}: nothing to do with --headless (add --save or --connect)")
            return 0
        exe = shutil.which("rerun")
        if exe is None:
            print("no 'rerun' on PATH; install rerun-sdk in this environment", file=sys.stderr)
            return 1
        files = [str(args.recording)] + ([str(args.layout)] if args.layout else [])
        subprocess.Popen([exe, *files])  # the viewer outlives this script
        return 0

    if args.connect or args.url:
        url = args.url or DEFAULT_GRPC_URL
        reason = grpc_reachable(url)
        if reason is not None:
            print(f"no viewer at {url}: {reason}", file=sys.stderr)
            return 1
    reader = RrdReader(args.recording)
    entry = reader.recordings()[0]
    if args.layout is not None:
        print(
            "the .rbl is only used when spawning a viewer; sending the default layout",
            file=sys.stderr,
        )
    rec = rr.script_setup(
        args,
        entry.application_id,
        recording_id=entry.recording_id,
        default_blueprint=_blueprint_for(reader),
    )
    rec.send_chunks(reader.store())
    for w in close_stream(rec):
        print(w, file=sys.stderr)
    rr.script_teardown(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
