"""The ``needlesim`` command line: a thin layer over the Python API, one module per
command (each has ``add_parser(sub)`` and ``command(args)``). The only package that
prints or exits; it alone maps the library's errors to flags.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings

# Offscreen rendering on the CPU (Mesa EGL) unless the user chose another backend;
# this must happen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from .. import __version__  # noqa: E402
from ..errors import NeedlesimError, NeedlesimWarning  # noqa: E402
from . import (  # noqa: E402
    compare,
    list_scenarios,
    paper,
    plan,
    planar_random,
    run,
    sweep,
)
from .common import recording_args, warn  # noqa: E402

#: The commands in the order ``needlesim --help`` lists them.
COMMANDS = (run, list_scenarios, paper, sweep, plan, compare, planar_random)

_default_show = warnings.showwarning

__all__ = ["COMMANDS", "build_parser", "main", "recording_args"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlesim", description="Image-guided bevel-tip needle steering in 3D."
    )
    parser.add_argument("--version", action="version", version=f"needlesim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    for command in sub.choices.values():  # an API argument's error names the flag
        flags = {a.dest: a.option_strings[-1] for a in command._actions if a.option_strings}
        command.set_defaults(flags=flags)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """needlesim's own warnings as one line each; others as Python shows them."""
    if issubclass(category, NeedlesimWarning):
        warn(str(message))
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
        from ..recording.sinks import STUCK

        if STUCK:  # Rerun's exit handler would wait for the stuck sink forever
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
    return rc


def _main(args) -> int:
    try:
        return args.func(args)
    except NeedlesimError as exc:
        print(f"needlesim: error: {exc.named(getattr(args, 'flags', {}))}", file=sys.stderr)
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
