"""The closed loop: plant, measurement, observer, controller, adaptation.

One engine serves a single run and a batch of N runs: every state is an array
with a leading run axis, and a batch is N scenarios that share their structure
(controller type, observer type, measurement type and mode, insertion length and
step) but may differ in every number (true kappa, initial pose, gains, eps,
noise, seed...). Run i of a batch gives the same numbers as the same run alone:
its noise is a counter-based stream keyed by its own seed (Philox,
:mod:`needlesim.noise`: draw d of run i is a pure function of (seed_i, d)).

Two engines run the same equations (``simulate(engine=...)``): a compiled numba
kernel (:mod:`needlesim._kernel`, the default for homogeneous tissue: one run at a
time, bit-identical alone or batched, ~1-2 us per run and control step) and the
numpy engine below (arrays over runs, a Python loop over steps; used when the
environment is Python code, e.g. a MuJoCo scene). They agree to rounding.

Two modes (``measurement.mode``):

sampled
    A sampled-data loop at the measurement rate: control step dl = speed / rate.
    At step k the tip is measured (y_k) and u_k is computed from the estimate and
    held over [l_k, l_k + dl]. The high-gain observer is a one-step predictor: its
    estimate at l_k was formed from y_0 .. y_{k-1}, and y_k enters the update to
    l_{k+1} (the EKF instead corrects with y_k before u_k is computed). The plant
    advances by the exact SE(3) exponential; the observer's linear part by its exact
    zero-order-hold discretisation (y and phi0 held); the auxiliary state zeta by the
    exact ZOH of its stable linear part zeta' = r + Lambda zeta (r held), which stays
    stable for any dl |Lambda|; th by one explicit Euler step (its rate has no stiff
    term), clipped to its projection bounds.
continuous
    The continuous closed loop of the paper, integrated by classical fixed-step RK4
    with step ``measurement.step`` on the state (x, y, z, alpha, beta, gamma,
    w_hat, th, zeta), the plant written in the Euler-angle rows of model.md. With
    the default 1e-4 m step the paper's case is within 1.1e-4 on p of solve_ivp
    (RK45, rtol 1e-8), the error being in gamma at the kink where its estimate
    saturates; x agrees to 2e-7 m (``benchmarks/paper_case.py`` measures it).

The engine returns data (:class:`RunResult`); writing files is :mod:`needlesim.results`.
"""

from __future__ import annotations

import math
import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import control as ctl
from . import ekf as ekf_mod
from . import kinematics as kin
from .noise import NoiseStream
from .scenario import Scenario

# |u| counts as saturated when it is within this fraction of u_max: the law clips
# exactly to u_max, so any tolerance far above rounding and far below 1 works.
_SAT_REL = 1e-9

# fmt: off
COLUMNS = (
    "step", "l", "x", "y", "z", "alpha", "beta", "gamma", "u", "kappa",
    "kappa_hat", "x_hat", "beta_hat", "gamma_hat",
    # Internal states, for analysis and tests: the observer's w_hat and the
    # adaptive controller's auxiliary zeta (NaN where the controller has none).
    "w_hat_1", "w_hat_2", "w_hat_3", "zeta_1", "zeta_2", "zeta_3",
)
# fmt: on


def wrap_angle(a):
    """Angle(s) on (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


class Environment:
    """What the plant sees around the tip: the true curvature and stop events.

    The default is homogeneous tissue of curvature ``kappa`` per run, with no
    events. A MuJoCo scene provides its own (see :mod:`needlesim.scene_loop`).
    """

    extra_columns: tuple[str, ...] = ()

    def __init__(self, kappa: np.ndarray):
        self._kappa = np.asarray(kappa, float)

    def kappa(self, quat: np.ndarray, p: np.ndarray, active: np.ndarray) -> np.ndarray:
        """True curvature (N,) at tip poses quat (N, 4) (w, x, y, z) and p (N, 3)."""
        return self._kappa

    def observe(self, step: int, quat: np.ndarray, p: np.ndarray, active: np.ndarray):
        """Called at every step. Returns ({column: (N,)}, [(run, event)])."""
        return {}, []

    def measure(self, p_delayed: np.ndarray, active: np.ndarray) -> np.ndarray | None:
        """Measured tip positions (N, 3) if the environment images the tip, else None
        (the loop then adds measurement.noise to the true position)."""
        return None

    def summary(self) -> dict[str, np.ndarray]:
        """Extra per-run summary fields, (N,) arrays."""
        return {}


@dataclass
class Batch:
    """The numbers of N runs, as arrays with a leading run axis."""

    n: int
    controller: str
    measurement: str
    mode: str
    length: float
    dl: float
    speed: float
    q0: np.ndarray  # (N, 6) x, y, z, alpha, beta, gamma
    kappa: np.ndarray  # (N,) true curvature, 1/m
    kappa_nominal: np.ndarray
    params: ctl.ControlParams
    adaptive: ctl.AdaptiveParams
    observer: ctl.HighGainObserver | None
    noise: np.ndarray  # (N,) m
    seeds: np.ndarray  # (N,) int
    settle_x_tol: np.ndarray
    settle_angle_tol: np.ndarray
    latency_steps: int = 0  # measurement delay in control steps (sampled mode)
    settle_hold: np.ndarray | float = 0.0  # (N,) m the settle test must hold at the end
    ekf: ekf_mod.EKF | None = None  # observer.type = "ekf" (needlesim/ekf.py)
    ekf_prior_error: np.ndarray | None = None  # (N, 3) rad, added to the prior angles

    @classmethod
    def from_scenarios(cls, scenarios: Sequence[Scenario]) -> Batch:
        s0 = scenarios[0]
        structure = (
            "controller.type",
            "observer.type",
            "measurement.type",
            "measurement.mode",
            "insertion.length",
        )
        for s in scenarios[1:]:
            for key in structure:
                if s.get_field(key) != s0.get_field(key):
                    raise ValueError(f"runs in one batch must share {key}")
        m = s0["measurement"]
        if m["mode"] == "sampled":
            dls = {s["insertion"]["speed"] / s["measurement"]["rate"] for s in scenarios}
        else:
            dls = {s["measurement"]["step"] for s in scenarios}
        if len(dls) != 1:
            raise ValueError("runs in one batch must share the control step speed/rate")
        dl = dls.pop()
        delays = {round(s["imaging"]["latency"] * s["insertion"]["speed"] / dl) for s in scenarios}
        if len(delays) != 1:
            raise ValueError("runs in one batch must share the latency in control steps")

        def col(dotted):
            return np.array([s.get_field(dotted) for s in scenarios], dtype=float)

        q0 = np.column_stack(
            [col(f"initial.{k}") for k in ("x", "y", "z", "alpha", "beta", "gamma")]
        )
        gains = np.array([ctl.gains_from_poles(s["controller"]["poles"]) for s in scenarios])
        params = ctl.ControlParams(
            gains, col("controller.u_max"), col("controller.beta_max"), col("controller.gamma_max")
        )
        adaptive = ctl.AdaptiveParams.build(
            col("controller.adaptation_gain"),
            col("controller.lambda_poles"),
            col("controller.q"),
            col("controller.kappa_min"),
            col("controller.kappa_max"),
        )
        observer = None
        if s0["observer"]["type"] == "high_gain":
            observer = ctl.HighGainObserver(col("observer.a"), col("observer.eps"))
        # ---- EKF observer (observer.type = "ekf") ----
        ekf = None
        if s0["observer"]["type"] == "ekf":
            ekf = ekf_mod.EKF.build(
                len(scenarios),
                col("observer.ekf_position_std"),
                col("observer.ekf_kappa_walk"),
                col("observer.ekf_angle_walk"),
                col("observer.ekf_angle_std"),
                col("observer.ekf_kappa_rel_std"),
                col("controller.kappa_min"),
                col("controller.kappa_max"),
            )
        # ---- end EKF ----
        return cls(
            n=len(scenarios),
            controller=s0["controller"]["type"],
            measurement=m["type"],
            mode=m["mode"],
            length=s0["insertion"]["length"],
            dl=dl,
            speed=s0["insertion"]["speed"],
            q0=q0,
            kappa=col("needle.kappa"),
            kappa_nominal=col("controller.kappa_nominal"),
            params=params,
            adaptive=adaptive,
            observer=observer,
            noise=col("measurement.noise"),
            seeds=np.array([s["seed"] for s in scenarios], dtype=np.int64),
            settle_x_tol=col("summary.settle_x_tol"),
            settle_angle_tol=col("summary.settle_angle_tol"),
            settle_hold=col("summary.settle_hold"),
            latency_steps=delays.pop(),
            ekf=ekf,
            ekf_prior_error=col("observer.ekf_prior_error"),
        )

    @property
    def steps(self) -> int:
        """Number of control steps; the last one may be shorter so the run ends at length."""
        return max(1, math.ceil(self.length / self.dl - 1e-9))


@dataclass
class RunResult:
    """What a batch of runs produced.

    columns : {name: (N, K+1)} trajectories (rows after a run stopped are NaN), or
        only for the runs in ``recorded``.
    stop_index : (N,) index of each run's last row.
    stopped_reason : per run, "completed", an event ("left_tissue", ...) or "non_finite".
    summary : {name: (N,) or (N, 3)} per-run summary fields.
    events : per run, list of (step, l, text).
    """

    columns: dict[str, np.ndarray]
    recorded: np.ndarray
    stop_index: np.ndarray
    stopped_reason: list[str]
    summary: dict[str, np.ndarray]
    events: list[list[tuple[int, float, str]]] = field(default_factory=list)

    def run_columns(self, i: int) -> dict[str, np.ndarray]:
        """Trajectory of run i (index into the batch), truncated at its stop."""
        j = int(np.flatnonzero(self.recorded == i)[0])
        end = int(self.stop_index[i]) + 1
        return {k: v[j, :end] for k, v in self.columns.items()}


def _settle_length(
    last_bad_l: np.ndarray, final_l: np.ndarray, lengths: np.ndarray, hold: np.ndarray
) -> np.ndarray:
    """First row length after which the settle test holds to the end; NaN if never.

    ``last_bad_l``: per run, the last l at which the test failed (-inf if never);
    ``final_l``: the l of each run's last row. "Settled" also needs the test to have
    held over at least ``hold`` (m) at the end of the run, so a run that only dips
    inside the tolerance on its last rows does not count. The settle point is the row
    after the last failing one (the grid's own lengths, so a shorter final step is
    handled). Both engines use this one rule.
    """
    never_bad = np.isinf(last_bad_l)
    idx = np.searchsorted(lengths, np.where(never_bad, -1.0, last_bad_l), side="right")
    out = np.where(never_bad, 0.0, lengths[np.minimum(idx, lengths.size - 1)])
    ok = (last_bad_l < final_l) & (final_l - out >= hold - 1e-12)
    return np.where(ok, out, np.nan)


class _Summary:
    """Streaming per-run summaries: no trajectory needs to be kept."""

    def __init__(self, b: Batch):
        n = b.n
        self.b = b
        self.max_abs = np.zeros((n, 3))
        self.final = np.full((n, 3), np.nan)
        self.last_bad_l = np.full(n, -np.inf)  # last l at which the settle test failed
        self.final_l = np.zeros(n)
        self.saturated = np.zeros(n)
        self.finite = np.ones(n, bool)

    def update(self, l, p, u, dl_next, active):
        b = self.b
        a = active
        self.max_abs[a] = np.maximum(self.max_abs[a], np.abs(p[a]))
        self.final[a] = p[a]
        self.final_l[a] = l
        bad = (np.abs(p[:, 0]) > b.settle_x_tol) | (
            np.maximum(np.abs(p[:, 1]), np.abs(p[:, 2])) > b.settle_angle_tol
        )
        self.last_bad_l = np.where(a & bad, l, self.last_bad_l)
        sat = np.abs(u) >= b.params.u_max * (1.0 - _SAT_REL)
        self.saturated += np.where(a & sat, dl_next, 0.0)


def simulate(
    b: Batch,
    env: Environment | None = None,
    record: Sequence[int] | None = None,
    on_rows: Callable[[int, int, dict[str, np.ndarray]], None] | None = None,
    chunk: int = 256,
    engine: str = "auto",
    threads: int = 1,
    interrupt: str = "raise",
) -> RunResult:
    """Run the closed loop for every run of the batch.

    Parameters
    ----------
    record : indices of runs whose trajectories are kept (default: all; ``[]`` keeps
        none, only the per-run summaries: what a large sweep wants).
    on_rows : called as on_rows(start, stop, columns) for recorded run 0 every
        ``chunk`` rows (live streaming), columns sliced [start:stop].
    engine : "auto" (default) runs the compiled kernel (:mod:`needlesim._kernel`,
        numba) when ``env`` is None or a plain homogeneous :class:`Environment`, and
        the numpy engine otherwise (an environment with its own kappa field, events
        or extra columns is Python code called every step). "numpy" forces the numpy
        engine, "kernel" the compiled one. The two agree to rounding
        (tests/test_batch.py).
    threads : kernel only: spread the runs over this many threads (numba prange);
        the numbers do not depend on it. Keep 1 inside worker processes.
    interrupt : what Ctrl-C (KeyboardInterrupt) does: "raise" (default) lets it
        propagate; "stop" ends the runs there with stopped_reason "interrupted" and
        returns the rows computed so far (what ``needlesim run`` writes to disk).
    """
    if interrupt not in ("raise", "stop"):
        raise ValueError(f"interrupt must be 'raise' or 'stop', not {interrupt!r}")
    if engine not in ("auto", "numpy", "kernel"):
        raise ValueError(f"engine must be 'auto', 'numpy' or 'kernel', not {engine!r}")
    # The kernel covers homogeneous tissue with the paper's observers; the EKF, image
    # latency and Python environments (a MuJoCo scene) run on the numpy engine.
    plain = (env is None or type(env) is Environment) and b.ekf is None and b.latency_steps == 0
    if engine == "kernel" and not plain:
        raise ValueError("the compiled kernel handles homogeneous tissue without EKF or latency")
    with _StopFlag(interrupt == "stop") as stop_flag:
        if engine != "numpy" and plain:
            kappa = b.kappa if env is None else np.broadcast_to(env._kappa, (b.n,))
            return _simulate_kernel(
                b, np.asarray(kappa, float), record, on_rows, chunk, threads, stop_flag
            )
        return _simulate_numpy(b, env, record, on_rows, chunk, stop_flag)


class _StopFlag:
    """In "stop" mode, make Ctrl-C set a flag that the loops check between steps.

    A KeyboardInterrupt can land anywhere (between recording a row and summarising
    it, or inside compiled code, where it waits until the code returns); a flag read
    at one consistent point per step (per segment in the kernel) cannot tear a row.
    A second Ctrl-C raises at once. Only the main thread can own signal handlers;
    elsewhere (and in "raise" mode) nothing changes.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.raised = False
        self._old = None

    def _handler(self, signum, frame):
        if self.raised:
            raise KeyboardInterrupt
        self.raised = True

    def __enter__(self) -> _StopFlag:
        if self.enabled:
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            signal.signal(signal.SIGINT, self._old)


def _keep(active: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """``new`` for active runs, ``old`` for stopped ones (leading axis = runs)."""
    return np.where(active.reshape((-1,) + (1,) * (np.ndim(old) - 1)), new, old)


def _zoh_diagonal(zeta: np.ndarray, dzeta: np.ndarray, lam: np.ndarray, h: float) -> np.ndarray:
    """Advance zeta' = r + lam * zeta (lam diagonal, < 0) over h with r held (exact ZOH).

    ``dzeta`` is the rate at the start, so r = dzeta - lam * zeta. Unlike an Euler step,
    which diverges once h * |lam| > 2, this is stable and exact for any step.
    """
    r = dzeta - lam * zeta
    return np.exp(lam * h) * zeta + np.expm1(lam * h) / lam * r


def _discretise(obs: ctl.HighGainObserver, h: float):
    """obs.discretise(h), one matrix exponential per distinct (a, eps) of the batch.

    scipy's expm of these stiff 5x5 matrices costs ~20 ms each, and a sweep's runs
    mostly share their observer; the rows are copied, so the numbers are unchanged.
    """
    keys = np.column_stack([obs.a, obs.eps])
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sub = ctl.HighGainObserver(np.ascontiguousarray(uniq[:, :3]), uniq[:, 3].copy())
    return tuple(np.ascontiguousarray(m[inverse]) for m in sub.discretise(h))


def _lengths(b: Batch) -> np.ndarray:
    """Insertion length at each control row 0..K; the last step may be shorter."""
    return np.minimum(np.arange(b.steps + 1) * b.dl, b.length)


def _last_step_is_short(b: Batch, lengths: np.ndarray) -> bool:
    """Whether the final step differs from dl by more than rounding (1e-9 relative)."""
    return b.steps >= 1 and abs((lengths[-1] - lengths[-2]) - b.dl) > 1e-9 * b.dl


def _simulate_numpy(b, env, record, on_rows, chunk, stop_flag) -> RunResult:
    """The numpy engine: arrays over runs, a Python loop over steps."""
    env = env or Environment(b.kappa)
    record = np.arange(b.n) if record is None else np.asarray(record, int)
    K = b.steps
    names = COLUMNS + tuple(env.extra_columns)
    cols = {k: np.full((record.size, K + 1), np.nan) for k in names}
    summ = _Summary(b)
    stop_index = np.full(b.n, K)
    reason = ["completed"] * b.n
    events: list[list] = [[] for _ in range(b.n)]
    active = np.ones(b.n, bool)
    # Counter-based per-run noise: draw k + 1 is step k's measurement; values depend
    # only on (seed, draw, coordinate), never on the batch.
    noise = NoiseStream(b.seeds, b.noise)

    quat, pos = kin.pose_from_coordinates(b.q0)
    q = b.q0.copy()
    th = b.kappa_nominal.copy()
    adaptive = b.controller == "adaptive"
    obs = b.observer
    if obs is not None:
        # Observer starts at the first measurement for w1, zero for the rest.
        w_hat = np.zeros((b.n, 3))
    else:
        w_hat = np.full((b.n, 3), np.nan)
    zeta = None

    lengths = _lengths(b)
    if b.mode == "sampled" and obs is not None:
        # Full steps use the discretisation over dl; a final step shorter than dl by
        # more than rounding uses its own. (k*dl - (k-1)*dl differs from dl by an ulp
        # at some k; that is rounding, not a shorter step.)
        disc_full = _discretise(obs, b.dl)
        disc_last = disc_full
        if _last_step_is_short(b, lengths):
            disc_last = _discretise(obs, lengths[-1] - lengths[-2])
    flushed = 0
    history: list[np.ndarray] = []
    y_last = b.q0[:, :3].copy()

    # ---- EKF observer state (observer.type = "ekf"): s (N, 7), P (N, 7, 7) ----
    ekf = b.ekf
    if ekf is not None and b.mode != "sampled":
        raise ValueError("observer 'ekf' needs measurement.mode = 'sampled'")
    s_ekf = P_ekf = None

    def estimate(p_true, y):
        if ekf is not None:  # (x_hat, beta_hat, gamma_hat) from the filter
            return s_ekf[:, [0, 4, 5]].copy()
        if obs is None:  # full state measured; position noise acts on x, angles exact
            return np.column_stack([y, p_true[:, 1:]])
        return ctl.W_inverse(w_hat, th, b.params)

    for k in range(K + 1):
        l = lengths[k]
        if b.mode == "sampled":
            quat_cur, p_true_pos = quat, pos
            angles = np.column_stack(kin.euler_from_quat(quat))
        else:
            # RK4 integrates the angles unwrapped; report them on (-pi, pi].
            q[:, 3:] = wrap_angle(q[:, 3:])
            quat_cur, p_true_pos = kin.quat_from_euler(q[:, 3], q[:, 4], q[:, 5]), q[:, :3]
            angles = q[:, 3:6]
        p_red = np.column_stack([p_true_pos[:, 0], angles[:, 1:]])  # (x, beta, gamma)
        # Measurement: the tip as it was latency_steps ago (held at the entry point
        # before the first delayed frame), from imaging or with Gaussian noise.
        history.append(p_true_pos.copy())
        seen = history[max(0, len(history) - 1 - b.latency_steps)]
        if len(history) > b.latency_steps + 1:
            history.pop(0)
        # Step k's measurement is draw k + 1 of each run's counter-based stream;
        # coordinates 0, 1, 2 are the x, y, z noise (the kernel uses the same x).
        nz = noise.at3(k + 1) if b.mode == "sampled" else np.zeros((b.n, 3))
        imaged = env.measure(seen, active)
        y_pos = seen + nz if imaged is None else imaged
        # A frame in which the tip is not found keeps the previous measurement.
        y_pos = np.where(np.isfinite(y_pos), y_pos, y_last)
        y_last = y_pos
        y = y_pos[:, 0]
        if k == 0 and obs is not None:
            w_hat[:, 0] = y  # the observer starts at the first measurement, w2 = w3 = 0
        # ---- EKF: initialise from the first frame, else update with it ----------
        if ekf is not None:
            if k == 0:
                s_ekf, P_ekf = ekf.initial(y_pos, b.q0[:, 3:6] + b.ekf_prior_error, b.kappa_nominal)
            else:
                s_new, P_new = ekf.update(s_ekf, P_ekf, y_pos)
                s_ekf, P_ekf = _keep(active, s_new, s_ekf), _keep(active, P_new, P_ekf)
            th = s_ekf[:, 6].copy()  # the law uses the filter's kappa
        # ---- end EKF ----
        p_hat = estimate(p_red, y)
        if zeta is None:
            zeta = ctl.W(p_hat, th)  # e(0) = 0
        u = (
            np.zeros(b.n)
            if b.controller == "none"
            else ctl.linearising_control(p_hat, th, b.params)
        )
        zeta_rec = zeta if adaptive else np.full((b.n, 3), np.nan)
        kappa = np.broadcast_to(env.kappa(quat_cur, p_true_pos, active), (b.n,)).copy()
        extra, new_events = env.observe(k, quat_cur, p_true_pos, active)

        coords = np.column_stack([p_true_pos, angles])
        row = {
            "step": np.full(b.n, k, float),
            "l": np.full(b.n, l),
            "x": coords[:, 0],
            "y": coords[:, 1],
            "z": coords[:, 2],
            "alpha": coords[:, 3],
            "beta": coords[:, 4],
            "gamma": coords[:, 5],
            "u": u,
            "kappa": kappa,
            "kappa_hat": th,
            "x_hat": p_hat[:, 0],
            "beta_hat": p_hat[:, 1],
            "gamma_hat": p_hat[:, 2],
            "w_hat_1": w_hat[:, 0],
            "w_hat_2": w_hat[:, 1],
            "w_hat_3": w_hat[:, 2],
            "zeta_1": zeta_rec[:, 0],
            "zeta_2": zeta_rec[:, 1],
            "zeta_3": zeta_rec[:, 2],
            **extra,
        }
        rec_active = active[record]
        for name in names:
            cols[name][rec_active, k] = np.asarray(row[name], float)[record][rec_active]
        dl_next = lengths[k + 1] - l if k < K else 0.0
        summ.update(l, p_red, u, dl_next, active)

        finite = np.isfinite(coords).all(1) & np.isfinite(u) & np.isfinite(th)
        for i in np.flatnonzero(active & ~finite):
            summ.finite[i] = False
            reason[i] = "non_finite"
        for i, text in new_events:
            if active[i]:
                events[i].append((k, float(l), text))
                if reason[i] == "completed":
                    reason[i] = text
        stopping = active & ((~finite) | np.array([r != "completed" for r in reason]))
        stop_index[stopping] = k
        active &= ~stopping
        # Row k is complete (recorded and summarised) and nothing has advanced yet:
        # the one place a Ctrl-C in "stop" mode ends the runs, consistently.
        if stop_flag.raised:
            for i in np.flatnonzero(active):
                reason[i] = "interrupted"
            stop_index[active] = k
            active[:] = False
        if (
            on_rows is not None
            and record.size
            and (k + 1 - flushed >= chunk or k == K or not active[record[0]])
        ):
            if flushed <= k:
                on_rows(flushed, k + 1, {n_: v[0, flushed : k + 1] for n_, v in cols.items()})
            flushed = k + 1
        if k == K or not active.any():
            break

        # ---- advance everything over [l, l + dl] with u held ----------------
        # Runs that have stopped keep their state, so a run's numbers never depend
        # on the batch it is in.
        h = dl_next
        if b.mode == "sampled":
            quat_new, pos_new = kin.step(quat, pos, kappa, u, h)
            quat, pos = _keep(active, quat_new, quat), _keep(active, pos_new, pos)
            if obs is not None:
                phi0 = ctl.phi(p_hat, u, th)
                Ad, by, bphi = disc_last if k == K - 1 else disc_full
                w_new = np.einsum("nij,nj->ni", Ad, w_hat) + by * y[:, None] + bphi * phi0[:, None]
                w_hat = _keep(active, w_new, w_hat)
            if ekf is not None:  # ---- EKF predict over h with the u just applied ----
                s_new, P_new = ekf.predict(s_ekf, P_ekf, u, h)
                s_ekf, P_ekf = _keep(active, s_new, s_ekf), _keep(active, P_new, P_ekf)
            if adaptive:
                dth, dzeta = ctl.adaptation_rates(p_hat, th, zeta, u, b.adaptive)
                zeta = _keep(active, _zoh_diagonal(zeta, dzeta, b.adaptive.lam, h), zeta)
                th_new = np.clip(th + h * dth, b.adaptive.kappa_min, b.adaptive.kappa_max)
                th = _keep(active, th_new, th)
        else:
            new = _rk4(b, q, w_hat, th, zeta, kappa, h, adaptive)
            q, w_hat, th, zeta = (
                _keep(active, n_, o_) for n_, o_ in zip(new, (q, w_hat, th, zeta), strict=True)
            )
    summary = {
        "settle_length": _settle_length(summ.last_bad_l, summ.final_l, lengths, b.settle_hold),
        "max_abs": summ.max_abs,
        "final_abs": np.abs(summ.final),
        "final_kappa_hat": th.copy(),
        # EKF: the filter's final kappa std, 1/m (NaN without the EKF).
        "final_kappa_hat_std": (
            np.sqrt(P_ekf[:, 6, 6]) if P_ekf is not None else np.full(b.n, np.nan)
        ),
        "saturated_length": summ.saturated,
        "nan_free": summ.finite & np.isfinite(summ.final).all(1),
        "final_l": summ.final_l,
        **env.summary(),
    }
    return RunResult(cols, record, stop_index, reason, summary, events)


def _closed_loop_rates(b: Batch, q, w_hat, th, zeta, kappa, adaptive):
    """d/dl of the continuous closed loop's state (continuous mode)."""
    p_red = q[:, [0, 4, 5]]
    obs = b.observer
    if obs is None:
        p_hat = p_red
    else:
        p_hat = ctl.W_inverse(w_hat, th, b.params)
    u = np.zeros(b.n) if b.controller == "none" else ctl.linearising_control(p_hat, th, b.params)
    dq = kin.euler_rates(q, kappa, 1.0, u)
    dw = obs.rates(w_hat, q[:, 0], ctl.phi(p_hat, u, th)) if obs is not None else 0.0 * w_hat
    if adaptive:
        dth, dzeta = ctl.adaptation_rates(p_hat, th, zeta, u, b.adaptive)
    else:
        dth, dzeta = np.zeros_like(th), np.zeros_like(zeta)
    return dq, dw, dth, dzeta


def _rk4(b: Batch, q, w, th, zeta, kappa, h, adaptive):
    """One classical RK4 step of the continuous closed loop; th clipped to its bounds."""
    state = (q, w, th, zeta)

    def add(s, d, c):
        return tuple(si + c * di for si, di in zip(s, d, strict=True))

    k1 = _closed_loop_rates(b, *state, kappa, adaptive)
    k2 = _closed_loop_rates(b, *add(state, k1, h / 2), kappa, adaptive)
    k3 = _closed_loop_rates(b, *add(state, k2, h / 2), kappa, adaptive)
    k4 = _closed_loop_rates(b, *add(state, k3, h), kappa, adaptive)
    new = tuple(
        s + h / 6.0 * (d1 + 2 * d2 + 2 * d3 + d4)
        for s, d1, d2, d3, d4 in zip(state, k1, k2, k3, k4, strict=True)
    )
    q, w, th, zeta = new
    if adaptive:
        th = np.clip(th, b.adaptive.kappa_min, b.adaptive.kappa_max)
    return q, w, th, zeta


def _simulate_kernel(
    b: Batch, kappa: np.ndarray, record, on_rows, chunk, threads, stop_flag
) -> RunResult:
    """The compiled engine (:mod:`needlesim._kernel`) for homogeneous tissue.

    Steps run in segments: between segments ``on_rows`` streams recorded run 0's new
    rows, and the next block of noise is drawn (so memory stays O(N x segment)).
    """
    from . import _kernel as kk

    n, K = b.n, b.steps
    record = np.arange(n) if record is None else np.asarray(record, int)
    lengths = _lengths(b)
    rec = np.full((len(COLUMNS), record.size, K + 1), np.nan)
    rec_slot = np.full(n, -1, np.int64)
    rec_slot[record[::-1]] = np.arange(record.size)[::-1]  # first slot if listed twice

    obs = b.observer
    z3, z33 = np.zeros((n, 3)), np.zeros((n, 3, 3))
    H = obs.H if obs is not None else z3
    disc = disc_last = (z33, z3, z3)
    use_last = False
    if b.mode == "sampled" and obs is not None:
        disc = disc_last = _discretise(obs, b.dl)
        if _last_step_is_short(b, lengths):
            use_last = True
            disc_last = _discretise(obs, lengths[-1] - lengths[-2])
    ctrl = {"none": kk.CTRL_NONE, "kallem_cowan": kk.CTRL_KC, "adaptive": kk.CTRL_ADAPTIVE}[
        b.controller
    ]
    p, ap = b.params, b.adaptive
    c = np.ascontiguousarray

    noise = NoiseStream(b.seeds, b.noise)
    R, pos = kin.pose_from_coordinates(b.q0)  # R: unit quaternions (N, 4), (w, x, y, z)
    q = b.q0.copy()
    th = b.kappa_nominal.copy()
    w_hat = np.full((n, 3), np.nan)
    if obs is not None:
        w_hat[:] = 0.0
        # The observer starts at the first measurement (step 0's, draw 1), w2 = w3 = 0.
        w_hat[:, 0] = b.q0[:, 0] + (noise.at(1) if b.mode == "sampled" else 0.0)
    zeta, zeta_set = np.zeros((n, 3)), np.zeros(n, bool)
    active, stop_index, non_finite = np.ones(n, bool), np.full(n, K), np.zeros(n, bool)
    # final: (x, beta, gamma, kappa_hat) of each run's last finished row
    max_abs, final = np.zeros((n, 3)), np.full((n, 4), np.nan)
    last_bad_l, final_l, saturated = np.full(n, -np.inf), np.zeros(n), np.zeros(n)

    sampled = b.mode == "sampled"
    noisy = sampled and noise.any
    if on_rows is not None:
        seg = max(1, chunk)
    else:  # bound the noise block to ~4M numbers
        seg = max(16, (1 << 22) // max(n, 1)) if noisy else K + 1
    if stop_flag.enabled:  # answer a Ctrl-C within ~1e6 run-steps (about a second)
        seg = min(seg, max(16, (1 << 20) // max(n, 1)))
    flushed = 0
    segment = kk.run_segment
    if threads > 1 and n > 1:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        segment = kk.run_segment_parallel

    def run_segment(k0, k1):
        # noise of draws k0+1 .. k1 (steps k0 .. k1-1); a dummy column when noise-free
        block = noise.draws(k0 + 1, k1 + 1) if noisy else np.zeros((n, k1 - k0))
        segment(
            k0, k1, K, lengths, b.dl, sampled, obs is not None, ctrl,
            c(kappa, float), c(p.gains), c(p.u_max), np.sin(p.beta_max), np.sin(p.gamma_max),
            c(p.c_min), c(ap.gamma, float), c(ap.lam), c(ap.P), c(ap.kappa_min, float),
            c(ap.kappa_max, float), c(H), c(disc[0]), c(disc[1]), c(disc[2]),
            c(disc_last[0]), c(disc_last[1]), c(disc_last[2]), use_last,
            block, k0 + 1, c(b.settle_x_tol), c(b.settle_angle_tol), _SAT_REL,
            R, pos, q, w_hat, th, zeta, zeta_set, active, stop_index, non_finite,
            max_abs, final, last_bad_l, final_l, saturated, rec_slot, rec,
        )  # fmt: skip

    interrupted = False
    for k0 in range(0, K + 1, seg):
        k1 = min(K + 1, k0 + seg)
        run_segment(k0, k1)  # compiled code: a Ctrl-C only sets stop_flag meanwhile
        if on_rows is not None and record.size:
            end = min(k1, int(stop_index[record[0]]) + 1)
            if end > flushed:
                rows = {nm: rec[j, 0, flushed:end] for j, nm in enumerate(COLUMNS)}
                on_rows(flushed, end, rows)
                flushed = end
        if stop_flag.raised and k1 <= K:  # rows 0 .. k1-1 are complete for every run
            interrupted = True
            stop_index[active] = k1 - 1
            break
        if not active.any():
            break

    summary = {
        "settle_length": _settle_length(last_bad_l, final_l, lengths, b.settle_hold),
        "max_abs": max_abs,
        "final_abs": np.abs(final[:, :3]),
        "final_kappa_hat": final[:, 3].copy(),
        "saturated_length": saturated,
        "nan_free": ~non_finite & np.isfinite(final[:, :3]).all(1),
        "final_l": final_l,
    }
    reason = ["non_finite" if f else "completed" for f in non_finite]
    if interrupted:
        reason = [
            "interrupted" if a and r == "completed" else r
            for r, a in zip(reason, active, strict=True)
        ]
    cols = {nm: rec[j] for j, nm in enumerate(COLUMNS)}
    return RunResult(cols, record, stop_index, reason, summary, [[] for _ in range(n)])
