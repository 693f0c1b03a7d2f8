"""The per-step driver: a Python loop over control steps, in the order of
:mod:`needlesim.loop.drivers`, calling the parts' batched Python methods (a MuJoCo scene,
imaging, the EKF, a planner-following controller)."""

from __future__ import annotations

import numpy as np

from .. import core, sensors
from .._jit import jit as njit
from ..control import angles
from ..kinematics import euler_array, step, wrap
from .batch import Batch
from .columns import COLUMNS, INDEX
from .drivers import (
    Output,
    RowsCallback,
    StopFlag,
    _every,
    _keep_columns,
    _slots,
    _stopping,
    _stream,
    _take_events,
)


@njit(cache=True, error_model="numpy")
def _summarise_all(active, l, x, beta, gamma, th, u, h, x_tol, angle_tol, u_sat, max_abs,
                   final, last_bad_l, final_l, saturated, sumsq):  # fmt: skip
    """core.summarise of every active run's row (the arrays one by one, not the Params
    and Stats bundles: numba types a namedtuple argument in Python at every call,
    ~5 % of a scene step)."""
    for i in range(active.shape[0]):
        if active[i]:
            core.summarise(i, l, x[i], beta[i], gamma[i], th[i], u[i], h[i], x_tol[i],
                           angle_tol[i], u_sat[i], max_abs, final, last_bad_l, final_l,
                           saturated, sumsq)  # fmt: skip


def run_steps(b: Batch, env, est, ctrl, record, on_rows: RowsCallback | None, chunk: int,
              stop: StopFlag) -> Output:  # fmt: skip
    """The per-step driver: a Python loop over steps, the parts' batched methods inside."""
    n, K = b.n, b.steps
    record, slot = _slots(n, record)
    rec = np.full((len(COLUMNS), record.size, K + 1), np.nan)
    extra = {k: np.full((record.size, K + 1), np.nan) for k in env.extra_columns}
    S, M = b.initial_state(), b.initial_stats()
    quat, pos = S.quat, S.pos
    sensor = sensors.build(b, env)
    active, stop_index, non_finite = np.ones(n, bool), np.full(n, K), np.zeros(n, bool)
    reasons = ["completed"] * n
    events: list[list] = [[] for _ in range(n)]
    lengths = b.lengths
    flushed = 0
    row = np.empty((len(COLUMNS), n))
    every = _every(n, record)
    for k in range(K + 1):
        l = lengths[k]
        ang = euler_array(quat)
        q = env.query(k, quat, pos, active)
        m = sensor.measure(k, pos, ang, active)
        if k == 0:
            est.initial(m)
        else:
            est.update(m, active)
        ctrl.begin(k, l, m, est)
        step_events = [*q.events, *ctrl.events()]  # the scene's, then the controller's
        th = np.array(ctrl.kappa_value(est.kappa_hat()), float)
        th_s = ctrl.bevel_sign() * th  # the curvature value in the regulation frame
        t = est.estimate(th_s)
        if k == 0:
            ctrl.initial(t, th_s)
        u = ctrl.command(t, th_s)
        row[INDEX["step"]], row[INDEX["l"]] = k, l
        row[INDEX["x"] : INDEX["x"] + 3] = pos.T
        row[INDEX["alpha"] : INDEX["alpha"] + 3] = ang.T
        row[INDEX["u"]], row[INDEX["kappa"]], row[INDEX["kappa_hat"]] = u, q.kappa, th
        angles(t, out=row[INDEX["x_hat"] : INDEX["x_hat"] + 3].T)  # (straight into the row)
        row[INDEX["w_hat_1"] : INDEX["w_hat_1"] + 3] = est.record().T
        row[INDEX["zeta_1"] : INDEX["zeta_1"] + 3] = ctrl.record().T
        keep = active[record]
        _keep_columns(rec, row, k, keep, record, every)
        _keep_columns(extra, q.columns, k, keep, record, every)
        h = lengths[k + 1] - l if k < K else 0.0
        finite = np.isfinite(pos).all(1) & np.isfinite(ang).all(1) & np.isfinite(u)
        finite &= np.isfinite(th)
        # An active run's reason changes only here (a run is inactive once it has one).
        ended = False
        if not finite[active].all():
            for i in np.flatnonzero(active & ~finite):
                non_finite[i] = True
                reasons[i] = "non_finite"
            ended = True
        ended |= _take_events(step_events, active, k, l, events, reasons)
        # Row k is complete (recorded) and nothing has advanced yet: the one place a
        # Ctrl-C in "stop" mode ends the runs, consistently.
        stopping = _stopping(active, reasons, ended, stop)
        if stopping is None:
            stopping = np.zeros(n, bool)
        # The settle test and max |gamma| are about the bevel the controller holds
        # (gamma - pi after a flip); a stopping run takes no next step (h = 0).
        sign = ctrl.bevel_sign()
        g_reg = ang[:, 2] if sign.min() > 0 else np.where(sign > 0, ang[:, 2],
                                                            wrap(ang[:, 2] - np.pi))  # fmt: skip
        h_run = np.where(stopping, 0.0, h)
        P = b.params
        _summarise_all(active, l, pos[:, 0], ang[:, 1], g_reg, th, u, h_run, P.settle_x_tol,
                       P.settle_angle_tol, P.u_sat, *M)  # fmt: skip
        stop_index[stopping] = k
        if stopping.any():
            env.stopped(k, stopping)  # e.g. a camera frame at the stop
        active &= ~stopping
        done = k == K or not active.any()
        if (
            on_rows is not None
            and record.size
            and (k + 1 - flushed >= chunk or done or not active[record[0]])
        ):
            end = min(k + 1, int(stop_index[record[0]]) + 1)  # (none after its stop)
            if end > flushed:
                _stream(on_rows, rec, extra, record, flushed, end)
            flushed = k + 1
        if done:
            break
        # ---- advance over [l, l + h]: u held, or the controller's pieces ----------
        # (a duty-cycled or flipping bevel spins over parts of the step; the estimator
        # and the controller advance piece by piece with the input applied).
        pieces = ctrl.pieces(l, h, u)
        for j, (hp, up, spin, flips) in enumerate(pieces):
            if up is None:  # the law again, on the estimate predicted to this point
                up = ctrl.command(t, th_s)
            quat_new, pos_new = step(quat, pos, q.kappa, up, hp)
            quat = np.where(active[:, None], quat_new, quat)
            pos = np.where(active[:, None], pos_new, pos)
            est.predict(up, hp, active, spin)
            ctrl.advance(t, th_s, up, hp, active, spin)
            if flips:  # the bevel now points the other way: the regulation frame changes
                ctrl.flip(active)
            if j + 1 < len(pieces):
                th = np.array(ctrl.kappa_value(est.kappa_hat()), float)
                th_s = ctrl.bevel_sign() * th
                t = est.estimate(th_s)
    return Output(rec, slot, extra, stop_index, reasons, events, M, non_finite,
                  est.kappa_std(), env.summary(), ctrl.report())  # fmt: skip
