"""Rerun's standard script flags, declared without importing rerun (so a command
line that records nothing, or only parses its arguments, never loads it)."""

from __future__ import annotations

import argparse


def add_sink_args(parser: argparse.ArgumentParser) -> None:
    """Add the flags of ``rerun.script_add_args`` (rerun-sdk 0.41, same names, defaults
    and meanings; ``tests/test_recording.py`` checks they stay the same) to ``parser``.

    ``--headless`` (no viewer), ``--connect`` (stream to a running viewer, at ``--url``
    or the default ``rerun+http://127.0.0.1:9876/proxy``), ``--serve`` (host gRPC + a web
    viewer), ``--url URL``, ``--save PATH`` (the .rrd path instead of ``DIR/run.rrd``) and
    ``--stdout`` (not supported by needlesim: gives a warning).

    needlesim adds two flags for ``--serve``: ``--bind`` (the address the served viewer
    listens on, 127.0.0.1 unless asked otherwise) and ``--web-port`` (its HTTP port).
    """
    parser.add_argument("--headless", action="store_true", help="Don't show GUI")
    parser.add_argument("--connect", action="store_true", help="Connect to an external viewer")
    parser.add_argument(
        "--serve",
        action="store_true",
        help="Host a gRPC & web viewer server (its own process, on --bind; it stays up after "
        "the run)",
    )
    parser.add_argument("--url", type=str, help="Connect to this Rerun URL")
    parser.add_argument("--save", type=str, help="Save data to a .rrd file at this path")
    parser.add_argument(
        "--stdout",
        action="store_true",
        help="Log data to standard output, to be piped into a Rerun Viewer",
    )
    add_serve_args(parser)


#: The flags needlesim adds to Rerun's (for --serve); not in rr.script_add_args.
SERVE_FLAGS = ("--bind", "--web-port")


def add_serve_args(parser: argparse.ArgumentParser) -> None:
    """``--bind`` and ``--web-port``: where ``--serve`` listens (``--url``'s port, else
    9876, is its gRPC port)."""
    parser.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="with --serve: the address the served viewer listens on (default 127.0.0.1, "
        "this machine only; 0.0.0.0 or :: serves other machines too)",
    )
    parser.add_argument(
        "--web-port",
        type=int,
        default=9090,
        metavar="PORT",
        help="with --serve: the web viewer's HTTP port (default 9090)",
    )
