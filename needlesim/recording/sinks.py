"""Sinks: the .rrd file, and a viewer beside it (spawned, at a URL, or served)."""

from __future__ import annotations

import argparse
import os
import socket
import sys
from pathlib import Path
from urllib.parse import urlparse

import rerun as rr
import rerun.blueprint as rrb

from ..sink_args import add_sink_args  # noqa: F401 - re-exported

APPLICATION_ID = "needlesim"
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
RRD_NAME = "run.rrd"

#: The least room (bytes) a recording file is started with: a bundled scenario's run.rrd
#: is 1.4-1.7 MB (paper_adaptive, obstacles_ekf). With less (a full disk, a small
#: ``ulimit -f``) Rerun's file writer fails at once and ``set_sinks`` can wait for it
#: forever, deaf to Ctrl-C; the run goes on without the file instead.
MIN_RRD_ROOM = 4 << 20

#: How long opening the sinks may take before the run gives up on them (s).
SET_SINKS_TIMEOUT_S = 10.0


def _size_limit() -> int | None:
    """The process's file-size limit in bytes (``ulimit -f``), None if unlimited."""
    import resource

    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return None if soft == resource.RLIM_INFINITY else soft


def writable_room(path: Path) -> int | None:
    """How many bytes a new file at ``path`` can hold: the free space of its file system,
    or the file-size limit if lower; None if neither is known."""
    rooms = [r for r in (_free_space(path), _size_limit()) if r is not None]
    return min(rooms) if rooms else None


def _free_space(path: Path) -> int | None:
    try:
        st = os.statvfs(path.parent)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def file_may_be_cut(path: Path, spare: int = 1 << 20) -> bool:
    """Whether a file just written may have been cut short: less than ``spare`` bytes
    left for it (a full disk, a small file-size limit), or as long as the limit allows."""
    try:
        size = path.stat().st_size
    except OSError:
        return True
    room, limit = writable_room(path), _size_limit()
    return (room is not None and room < spare) or (limit is not None and size >= limit)


def _set_sinks(rec: rr.RecordingStream, sinks: list, blueprint) -> None:
    """``rec.set_sinks`` in a daemon thread: a sink that fails as it opens (a file that
    cannot grow) can block it forever; after SET_SINKS_TIMEOUT_S that is an error."""
    import threading

    from ..errors import NeedlesimError

    t = threading.Thread(target=rec.set_sinks, args=sinks,
                         kwargs={"default_blueprint": blueprint}, daemon=True,
                         name="rerun-set-sinks")  # fmt: skip
    t.start()
    t.join(SET_SINKS_TIMEOUT_S)
    if t.is_alive():
        msg = f"rerun: the recording's sinks did not open within {SET_SINKS_TIMEOUT_S:g} s"
        STUCK.append(msg)
        raise NeedlesimError(f"{msg} (a file that cannot be written, or a viewer that hangs); "
                             "allowed: a writable results folder with room, or no recording",
                             field="out")  # fmt: skip


def grpc_reachable(url: str, timeout: float = 0.5) -> str | None:
    """None if something accepts TCP connections at the URL's host:port, else the reason.

    Rerun's GrpcSink never fails to construct: it retries in the background, blocks
    ``set_sinks`` for ~5 s and raises only on flush. Probing first gives a prompt warning.
    """
    bad = f"not a Rerun gRPC URL (want rerun+http://HOST:PORT/proxy): {url}"
    try:
        parsed = urlparse(url)
        host = parsed.hostname or "127.0.0.1"
        port = parsed.port or (443 if parsed.scheme == "rerun+https" else 9876)
    except ValueError:  # a port out of range or not a number, a bad IPv6 literal
        return bad
    if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or parsed.path != "/proxy":
        return bad
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return f"nobody listens at {host}:{port} ({exc.strerror or exc})"


def _rerun_binary() -> str:
    """The ``rerun`` executable itself (not the ``.venv/bin/rerun`` Python wrapper, which
    runs it as a child and does not pass signals on)."""
    if "RERUN_CLI_PATH" in os.environ:
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli

    name = "rerun.exe" if sys.platform == "win32" else "rerun"
    return str(Path(rerun_cli.__file__).parent / name)


def serve_viewer(bind: str, grpc_port: int, web_port: int, wait_s: float = 20.0) -> tuple[str, str]:
    """Host a gRPC server and a web viewer on ``bind`` in a process of its own.

    Unlike ``rr.serve_web_viewer`` (which binds 0.0.0.0 and dies with the caller), the
    served viewer listens on ``bind`` only and stays up after the run, until the user
    stops it; a viewer already serving at ``bind:grpc_port`` is reused. Returns (the
    gRPC URL to log to, a one-line note saying where to look and how to stop it).
    Raises OSError when the server does not come up within ``wait_s``.
    """
    import subprocess
    import time

    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    if ":" in host and not host.startswith("["):  # an IPv6 literal goes in brackets
        host = f"[{host}]"
    url = f"rerun+http://{host}:{grpc_port}/proxy"
    quoted = host.replace("[", "%5B").replace("]", "%5D").replace(":", "%3A")
    web = f"http://{host}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{quoted}%3A{grpc_port}%2Fproxy"
    if grpc_reachable(url) is None:
        return url, f"rerun: logging to the viewer already served at {url} (web: {web})"
    proc = subprocess.Popen(
        [_rerun_binary(), "--serve-web", "--bind", bind, "--port", str(grpc_port),
         "--web-viewer-port", str(web_port)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # not ended by the run's Ctrl-C, nor with its process
    )  # fmt: skip
    deadline = time.monotonic() + wait_s
    try:
        while grpc_reachable(url, timeout=0.2) is not None:
            if proc.poll() is not None:
                raise OSError(f"rerun --serve-web exited with status {proc.returncode} "
                              f"(is {bind}:{grpc_port} or :{web_port} taken?)")  # fmt: skip
            if time.monotonic() > deadline:
                raise OSError(f"rerun --serve-web did not listen on {bind}:{grpc_port} in "
                              f"{wait_s:g} s")  # fmt: skip
            time.sleep(0.1)
    except BaseException:  # not up (or Ctrl-C meanwhile): leave no server behind
        proc.kill()
        proc.wait()
        raise
    return url, (f"rerun: web viewer at {web} (listening on {bind}); it stays up after the "
                 f"run: stop it with `kill {proc.pid}`")  # fmt: skip


def _display_available() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_stream(
    args: argparse.Namespace | None,
    out_dir: str | os.PathLike | None,
    *,
    application_id: str = APPLICATION_ID,
    recording_id: str | None = None,
    blueprint: rrb.Blueprint | None = None,
) -> tuple[rr.RecordingStream, Path | None, list[str]]:
    """Open a recording stream with the sinks the flags ask for.

    The file is always written when there is a path for it: ``--save PATH`` or else
    ``out_dir/run.rrd``. A viewer is added beside it: ``--connect`` (at ``--url``),
    ``--serve`` (gRPC server + web viewer) or, unless ``--headless``, a spawned viewer
    (only when a display is available). A viewer that cannot be reached gives a warning
    and the file is still written; this function never raises for a viewer problem.

    Returns (stream, rrd path or None, warnings).
    """
    warnings: list[str] = []
    get = (lambda k, d=None: getattr(args, k, d)) if args is not None else (lambda k, d=None: d)
    rec = rr.RecordingStream(application_id, recording_id=recording_id)

    rrd: Path | None = None
    if get("save"):
        rrd = Path(get("save"))
    elif out_dir is not None:
        rrd = Path(out_dir) / RRD_NAME
    sinks: list = []
    if rrd is not None:
        rrd.parent.mkdir(parents=True, exist_ok=True)
        if get("save") is None and rrd.is_symlink():  # planted in --out: replaced, as
            rrd.unlink()  # every file needlesim writes there is, never written through
        room = writable_room(rrd)
        if room is not None and room < MIN_RRD_ROOM:
            warnings.append(f"rerun: {rrd}: only {room:,} bytes can be written there (free "
                            "space, or the file-size limit ulimit -f); no recording written "
                            "(the results still are)")  # fmt: skip
            rrd = None
        else:
            sinks.append(rr.FileSink(str(rrd)))

    only = f"writing {rrd} only" if rrd is not None else "no recording written"
    if get("stdout"):
        warnings.append("rerun: --stdout is not supported by needlesim; use --save or --connect")
    if get("serve"):
        grpc_port = 9876
        if get("url"):
            try:
                grpc_port = urlparse(get("url")).port or grpc_port
            except ValueError:
                pass  # a bad --url: the default port (the CLI has already warned)
        try:
            url, note = serve_viewer(get("bind", "127.0.0.1"), grpc_port, get("web_port", 9090))
            sinks.append(rr.GrpcSink(url))
            warnings.append(note)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop a run
            warnings.append(f"rerun: could not serve a web viewer ({exc}); {only}")
    elif get("connect") or get("url"):
        url = get("url") or DEFAULT_GRPC_URL
        reason = grpc_reachable(url)
        if reason is None:
            sinks.append(rr.GrpcSink(url))
        else:
            warnings.append(f"rerun: no viewer at {url}: {reason}; {only}")
    elif args is not None and not get("headless") and not get("save"):
        # As in rr.script_setup: --save alone means a file and no viewer.
        if not _display_available():
            warnings.append(
                f"rerun: no display to spawn a viewer on; {only} (--headless silences this)"
            )
        else:
            try:
                rr.spawn(port=9876, connect=False, hide_welcome_screen=True)
                sinks.append(rr.GrpcSink(DEFAULT_GRPC_URL))
            except Exception as exc:  # noqa: BLE001
                warnings.append(f"rerun: could not spawn a viewer ({exc}); {only}")
    if not sinks:
        if rrd is not None or out_dir is None:  # (a file with no room has said so)
            warnings.append("rerun: no file and no viewer; the recording goes nowhere")
        rec.memory_recording()  # keep the stream valid; the data is discarded with it
    else:
        _set_sinks(rec, sinks, blueprint)
    return rec, rrd, warnings


#: Set when a stream could not be closed in time (a sink stuck, e.g. its file on a full
#: disk): Rerun's own shutdown at exit would wait for it forever, so the command line
#: ends the process without it (see needlesim.cli.main).
STUCK: list[str] = []


def close_stream(stream: rr.RecordingStream, timeout_sec: float = 10.0) -> list[str]:
    """Flush and close every sink of ``stream``; returns warnings instead of raising.

    Rerun's disconnect can block forever when a sink failed (its .rrd file on a full
    disk: ENOSPC, then a futex wait deaf to Ctrl-C). It runs in a daemon thread here;
    after ``timeout_sec`` the run goes on with a warning and the stream is left behind.
    """
    import threading

    notes: list[str] = []
    try:
        stream.flush(timeout_sec=timeout_sec)
    except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop a run
        notes.append(f"rerun: flushing to the viewer failed ({exc})")
    closer = threading.Thread(target=stream.disconnect, daemon=True, name="rerun-close")
    closer.start()
    closer.join(timeout_sec)
    if closer.is_alive():
        msg = (f"rerun: the recording could not be closed within {timeout_sec:g} s (a sink "
               "failed, e.g. a full disk)")  # fmt: skip
        STUCK.append(msg)
        notes.append(msg)
    return notes
