"""Sweeps on a Dask distributed scheduler (``--scheduler tcp://host:port``)."""

from __future__ import annotations

import re

from ..errors import NeedlesimError
from .chunks import _chunk_task
from .distributions import SWEEP
from .pool import _lost

_SCHEDULER_RE = re.compile(r"(tcp|tls)://([^\s/:\[\]]+|\[[0-9a-fA-F:.]+\])(:(\d{1,5}))?")


def _scheduler_address_ok(address: str) -> bool:
    """tcp://HOST[:PORT] or tls://..., HOST a name, an IPv4 or a bracketed IPv6 address."""
    m = _SCHEDULER_RE.fullmatch(address)
    return bool(m) and (m.group(4) is None or 0 < int(m.group(4)) <= 65535)


#: Seconds to wait for a scheduler's handshake. Dask's own connect timeout covers the TCP
#: connection, not the handshake: a service that accepts the connection and never
#: answers (an HTTP server) would hold the sweep forever.
CONNECT_TIMEOUT_S = 20.0


def _connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A Dask client of the scheduler at ``address``, or a one-line NeedlesimError."""
    import threading

    from distributed import Client as client_cls

    got: dict = {}
    lock = threading.Lock()

    def connect():
        try:
            client = client_cls(address, timeout=f"{timeout_s / 2:g}s")
        except BaseException as exc:  # noqa: BLE001 - whatever a non-scheduler makes Dask raise
            got["error"] = exc
            return
        with lock:
            if got.get("abandoned"):  # it answered after the deadline: nobody will use it
                client.close()
            else:
                got["client"] = client

    allowed = "allowed: the address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786"
    t = threading.Thread(target=connect, daemon=True, name="dask-connect")
    t.start()
    t.join(timeout_s)
    with lock:
        if "client" in got:
            return got["client"]
        got["abandoned"] = True
    if "error" not in got:  # connected, and no Dask handshake came back
        why = f"no Dask scheduler answered at {address} within {timeout_s:g} s"
    else:
        exc = got["error"]
        if isinstance(exc, OSError):  # refused, unroutable, timed out, name unknown
            why = f"cannot reach the Dask scheduler at {address} ({exc})"
        else:  # it answered, and not in Dask's protocol (the message can be absurd)
            why = f"the service at {address} is not a Dask scheduler ({type(exc).__name__})"
    raise NeedlesimError(f"{why}; {allowed}", file=SWEEP, field="scheduler")


def _run_dask(spec, pending, values_of, land, client, out) -> int:
    from distributed import as_completed

    done = 0
    futs = [client.submit(_chunk_task, spec, c, values_of(c), pure=False) for c in pending]
    try:
        for f in as_completed(futs):
            c, text, trajectories = f.result()
            land(c, text, trajectories)
            done += 1
    except (KeyboardInterrupt, NeedlesimError):
        raise
    except Exception as exc:  # KilledWorker, lost connection, ...
        raise _lost(out, spec, exc) from None
    finally:
        client.cancel(futs)
    return done
