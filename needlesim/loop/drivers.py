"""The two drivers of one closed loop, and what they hand back.

Both call the parts in the same fixed order at every control step k:

1. the environment's query at the tip pose (true kappa, extra columns, events);
2. the sensor's measurement of step k;
3. the estimator: ``initial`` at k = 0, else ``update``;
4. the controller's step (``begin``: e.g. a replan), its curvature value th and
   bevel sign (the regulation frame: gamma about 0, or about pi after a bevel flip),
   the estimate at the signed th, the spin command u;
5. the row is recorded and folded into the streaming summary; a non-finite row or
   an event stops the run there (its rows so far are kept);
6. the plant (the exact SE(3) step), the estimator and the controller advance over
   [l_k, l_k+1] with u held, or piece by piece where the controller spins the bevel
   over part of the step (duty cycling, a bevel flip). Stopped runs keep their state,
   so a run's numbers never depend on the batch it is in.

:func:`run_kernel` does this in compiled code (:mod:`needlesim.loop.kernel`, composed of
the parts' compiled functions by :mod:`needlesim.loop.compose`) when every part has
them and the tissue is homogeneous (:func:`run_kernel_per_step`, in a scene: the
kernel's step, the environment between steps); :func:`needlesim.loop.steps.run_steps`
is a Python loop over steps whose parts may be Python code (a MuJoCo scene, imaging, the EKF). The
per-run equations are the same compiled functions (:mod:`needlesim.core`) in both.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .. import sensors
from ..control import angle
from ..kinematics import euler_array
from ..noise import NoiseStream
from . import compose
from . import kernel as kk
from .batch import Batch, Stats
from .columns import COLUMNS
from .integrators import INT_RK4, INTEGRATORS

RowsCallback = Callable[[int, int, dict[str, np.ndarray]], None]


@dataclass
class Output:
    """What a driver produced for a batch of N runs.

    rec : (columns, R, K + 1) rows of the R recorded runs (NaN after a run stopped; the
        kernel's has two more rows, its estimate's cosines: kernel.REC_ROWS);
    slot : (N,) each run's index into rec's second axis, -1 if not recorded.
    """

    rec: np.ndarray
    slot: np.ndarray
    extra: dict[str, np.ndarray]
    stop_index: np.ndarray
    reasons: list[str]
    events: list[list[tuple[int, float, str]]]
    stats: Stats
    non_finite: np.ndarray
    kappa_std: np.ndarray
    env_summary: dict[str, np.ndarray] = field(default_factory=dict)
    report: dict = field(default_factory=dict)  # the controller's own (e.g. its plans)


class StopFlag:
    """With ``enabled``, make Ctrl-C set a flag that the drivers read between steps.

    A KeyboardInterrupt can land anywhere (between recording a row and summarising
    it, or inside compiled code, where it waits until the code returns); a flag read at
    one consistent point per step (per segment in the kernel) cannot tear a row. A
    second Ctrl-C raises at once. Only the main thread can own signal handlers;
    elsewhere (and when not enabled) nothing changes.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.raised = False
        self._old = None

    def _handler(self, signum, frame):
        if self.raised:
            raise KeyboardInterrupt
        self.raised = True

    def __enter__(self) -> StopFlag:
        if self.enabled:
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            signal.signal(signal.SIGINT, self._old)


def _slots(n: int, record) -> tuple[np.ndarray, np.ndarray]:
    record = np.arange(n) if record is None else np.asarray(record, int)
    slot = np.full(n, -1, np.int64)
    slot[record[::-1]] = np.arange(record.size)[::-1]  # the first slot if listed twice
    return record, slot


def _every(n: int, record) -> bool:
    """Whether the recorded runs are all the runs, in order (rec's runs are the rows'):
    :func:`_keep_columns` then stores plain slices."""
    return record.size == n and bool((record == np.arange(n)).all())


def _rows(rec, record, start, stop) -> dict[str, np.ndarray]:
    return {nm: rec[j, 0, start:stop] for j, nm in enumerate(COLUMNS)}


def _finish_rows(rec, record, stop_index, start: int, stop: int) -> None:
    """Rows start .. stop-1 of the recorded runs, once the kernel has passed them: NaN
    after each run's stop (the row buffer is not pre-filled), then the estimate angles
    from the sines and cosines the kernel records (kernel.REC_ROWS), in place. Call it
    once per row: the angles overwrite their sines."""
    if stop <= start or not record.size:
        return
    for j in np.flatnonzero(stop_index[record] + 1 < stop):
        rec[:, j, max(start, int(stop_index[record[j]]) + 1) : stop] = np.nan
    for c, cc in ((kk._C_BHAT, kk._C_CBH), (kk._C_GHAT, kk._C_CGH)):
        angle(rec[c, :, start:stop], rec[cc, :, start:stop], out=rec[c, :, start:stop])


def _stream(on_rows, rec, extra, record, start: int, stop: int) -> None:
    """Rows start .. stop-1 of the first recorded run, with its extra columns."""
    rows = _rows(rec, record, start, stop)
    rows.update({nm: v[0, start:stop] for nm, v in extra.items()})
    on_rows(start, stop, rows)


# ------------------------------------------------------------------- the kernel


def run_kernel(b: Batch, parts: tuple, record, on_rows: RowsCallback | None, chunk: int,
               threads: int, stop: StopFlag) -> Output:  # fmt: skip
    """The compiled driver of a batch whose estimator and controller have compiled
    functions (``parts``: their kernels, :func:`needlesim.loop.compose.parts`). Steps run
    in segments: between segments ``on_rows`` streams recorded run 0's new rows and the
    next block of noise is drawn (so memory stays O(N x segment))."""
    n, K = b.n, b.steps
    est, ctrl = parts
    record, slot = _slots(n, record)
    # (see kernel.REC_ROWS) Not filled: the kernel writes every row up to a run's stop,
    # the rows after it are set to NaN below (filling the whole first was ~3 % of the
    # paper case).
    rec = np.empty((kk.REC_ROWS, record.size, K + 1))
    S, M = b.initial_state(compose.layout(est, ctrl)), b.initial_stats()
    P = compose.params(b, est, ctrl)
    noise = NoiseStream(b.seeds, b.noise)
    sampled = b.mode == "sampled"
    integ = INT_RK4 if sampled else INTEGRATORS[b.integrator]  # (unread when sampled)
    active, stop_index, non_finite = np.ones(n, bool), np.full(n, K), np.zeros(n, bool)
    noisy = sampled and noise.any
    if on_rows is not None:
        seg = max(1, chunk)
    else:  # bound the noise block to ~4M numbers
        seg = max(16, (1 << 22) // max(n, 1)) if noisy else K + 1
    if stop.enabled:  # answer a Ctrl-C within ~1e6 run-steps (about a second)
        seg = min(seg, max(16, (1 << 20) // max(n, 1)))
    segment, restore = None, None
    if threads > 1 and n > 1:  # numba's threads: the caller's count is restored after
        import numba

        restore = numba.get_num_threads()
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        segment = compose.parallel_segment(est, ctrl)
    lengths = b.lengths
    use_last = sampled and b.short_last_step
    flushed, interrupted, finished = 0, False, 0  # finished: rows 0 .. finished-1 done
    try:
        for k0 in range(0, K + 1, seg):
            k1 = min(K + 1, k0 + seg)
            # noise of draws k0+1 .. k1 (steps k0 .. k1-1); a dummy block when noise-free
            block = noise.draws(k0 + 1, k1 + 1) if noisy else np.zeros((n, k1 - k0))
            args = (k0, k1, K, lengths, sampled, integ, use_last, False, block, k0 + 1, P, S, M,
                    active, stop_index, non_finite, slot, rec)  # fmt: skip
            if segment is None:  # serial: the ahead-of-time build if it fits, else the JIT
                segment = compose.serial_segment(est, ctrl, args)
            segment(*args)
            _finish_rows(rec, record, stop_index, k0, k1)
            finished = k1
            if on_rows is not None and record.size:
                end = min(k1, int(stop_index[record[0]]) + 1)
                if end > flushed:
                    _stream(on_rows, rec, {}, record, flushed, end)
                    flushed = end
            if stop.raised and k1 <= K:  # rows 0 .. k1-1 are complete for every run
                interrupted = True
                stop_index[active] = k1 - 1
                break
            if not active.any():
                break
    finally:
        if restore is not None:
            numba.set_num_threads(restore)
        _finish_rows(rec, record, stop_index, finished, K + 1)  # (rows never reached)
    reasons = ["non_finite" if f else "integration_stalled" if n < 0 else "completed"
               for f, n in zip(non_finite, S.dp_n, strict=True)]  # fmt: skip
    if interrupted:
        reasons = ["interrupted" if a and r == "completed" else r
                   for r, a in zip(reasons, active, strict=True)]  # fmt: skip
    return Output(rec, slot, {}, stop_index, reasons, [[] for _ in range(n)], M, non_finite,
                  est.kappa_std(S.xe, P.est))  # fmt: skip


def _keep_columns(store, values, k: int, keep, record, every: bool) -> None:
    """Row k of the recorded runs that are still active: ``values`` (a (columns, N)
    array, or a dict of (N,) columns) into ``store`` (rec (columns, R, K + 1), or a dict
    of (R, K + 1)). ``every``: the recorded runs are all the runs, in order."""
    plain = every and keep.all()  # (the common case: plain slices, no index arrays)
    if isinstance(store, dict):
        for name, v in values.items():
            if plain:
                store[name][:, k] = v
            else:
                store[name][keep, k] = np.asarray(v, float)[record[keep]]
    elif plain:
        store[:, :, k] = values
    else:
        store[:, np.flatnonzero(keep), k] = values[:, record[keep]]


def _take_events(step_events, active, k: int, l: float, events, reasons) -> bool:
    """Keep step k's events of the active runs; an event is a run's stop reason unless
    it has one. Whether an active run got one (an active run's reason changes only
    here and on a non-finite row: a run is inactive once it has one)."""
    ended = False
    for i, text in step_events:
        if active[i]:
            events[i].append((k, float(l), text))
            if reasons[i] == "completed":
                reasons[i] = text
            ended = True
    return ended


def _stopping(active, reasons, ended: bool, stop: StopFlag):
    """The runs that end on this row (its event, a non-finite state, Ctrl-C in "stop"
    mode: every active run, on a finished row before anything advances), or None."""
    stopping = active & np.array([r != "completed" for r in reasons]) if ended else None
    if stop.raised:
        for i in np.flatnonzero(active & ~stopping if ended else active):
            reasons[i] = "interrupted"
        stopping = active.copy()
    return stopping


def run_kernel_per_step(b: Batch, env, parts: tuple, record, on_rows: RowsCallback | None,
                        chunk: int, stop: StopFlag) -> Output:  # fmt: skip
    """The compiled kernel's step body, called once per control step with an
    environment in between: the sampled loop of a scene (or of any Python environment)
    whose estimator and controller the kernel has.

    At each step the environment is queried at the tip (curvature, extra columns,
    events) and the sensor measures it (imaging, or the noisy true position); the
    kernel then records and summarises the row with that curvature and measured x and,
    unless a run stops there, advances it one step. The per-step driver
    (:func:`run_steps`) does the same with the parts' Python methods, and gives the same
    bits (tested on every bundled scene)."""
    n, K = b.n, b.steps
    est, ctrl = parts
    record, slot = _slots(n, record)
    rec = np.empty((kk.REC_ROWS, record.size, K + 1))  # (the rows after a stop: NaN below)
    extra = {k: np.full((record.size, K + 1), np.nan) for k in env.extra_columns}
    S, M = b.initial_state(compose.layout(est, ctrl)), b.initial_stats()
    P = compose.params(b, est, ctrl)
    sensor = sensors.build(b, env)
    active, stop_index, non_finite = np.ones(n, bool), np.full(n, K), np.zeros(n, bool)
    reasons = ["completed"] * n
    events: list[list] = [[] for _ in range(n)]
    lengths, kappa = b.lengths, P.kappa  # kappa: the plant's, set at every step
    y = np.zeros((n, 1))  # the step's measured x, the kernel's input
    use_last = b.short_last_step
    every = _every(n, record)
    segment, flushed, converted = None, 0, 0

    def call(k, last, act):  # the kernel's step k for the runs in act (in place)
        nonlocal segment
        args = (k, k + 1, last, lengths, True, INT_RK4, use_last, True, y, k + 1, P, S, M, act,
                stop_index, non_finite, slot, rec)  # fmt: skip
        if segment is None:  # the ahead-of-time build if it fits, else the JIT
            segment = compose.serial_segment(est, ctrl, args)
        segment(*args)

    def convert(end):  # rows converted .. end-1 finished (_finish_rows)
        nonlocal converted
        if end > converted:
            _finish_rows(rec, record, stop_index, converted, end)
            converted = end

    try:
        for k in range(K + 1):
            l = lengths[k]
            # (copies: the kernel advances S in place, and an environment may keep what
            # it is given, as it may from the per-step driver, which passes new arrays)
            quat, pos = S.quat.copy(), S.pos.copy()
            q = env.query(k, quat, pos, active)
            m = sensor.measure(k, pos, euler_array(quat) if sensor.state else None, active)
            kappa[:] = q.kappa
            y[:, 0] = m.position[:, 0]
            ended = _take_events(q.events, active, k, l, events, reasons)
            stopping = _stopping(active, reasons, ended, stop)
            _keep_columns(extra, q.columns, k, active[record], record, every)
            was = active.copy()
            if stopping is None:  # every active run goes on: one call, active in place
                call(k, K, active)
            else:  # the stopping runs take row k as their last (K = k: no next step)
                for part, last in ((stopping, k), (active & ~stopping, K)):
                    if part.any():
                        act = part.copy()
                        call(k, last, act)
                        active[part] = act[part]
                stop_index[stopping] = k
                active &= ~stopping
            gone = was & ~active  # stopped at this row (events, Ctrl-C, non-finite)
            if gone.any():
                for i in np.flatnonzero(gone & non_finite):
                    reasons[i] = "non_finite"  # (the kernel stopped it on this row)
                env.stopped(k, gone)  # e.g. a camera frame at the stop
            done = k == K or not active.any()
            if (
                on_rows is not None
                and record.size
                and (k + 1 - flushed >= chunk or done or not active[record[0]])
            ):
                end = min(k + 1, int(stop_index[record[0]]) + 1)
                if end > flushed:
                    convert(end)
                    _stream(on_rows, rec, extra, record, flushed, end)
                flushed = k + 1
            if done:
                break
    finally:
        convert(K + 1)
    return Output(rec, slot, extra, stop_index, reasons, events, M, non_finite,
                  est.kappa_std(S.xe, P.est), env.summary())  # fmt: skip
