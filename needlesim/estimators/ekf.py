"""Extended Kalman filter on the 6-DOF needle model with the curvature as a state.

State (per run, batched with a leading run axis N)

    s = (x, y, z, alpha, beta, gamma, kappa)        m, m, m, rad, rad, rad, 1/m

Process, per unit insertion length l (model.md section 1 divided by u1):

    (x, y, z, alpha, beta, gamma)' = euler_rates(s, kappa, 1, u)
    kappa' = 0 + white noise        (a random walk: it can follow a layer change)

with u = u2/u1 (rad/m) the commanded spin, which is known. The roll gamma is
integrated from u, so unlike the paper's x-only observer (principal-branch inverse
of w) there is no mirror ambiguity when |gamma| passes pi/2.

Measurement: the tip position z = (x, y, z) + v, v ~ N(0, R), R = sigma^2 I
(stereo imaging, [R11]); H = [I3 0].

Prediction
    mean:       exact SE(3) exponential (:func:`needlesim.kinematics.step`) from the
                pose of s, read back to Euler angles (angles therefore wrapped onto
                (-pi, pi], beta onto [-pi/2, pi/2]); kappa held.
    covariance: P <- F P F' + Qd, F = I + A dl + (A dl)^2 / 2 with A = df/ds the
                analytic Jacobian (:func:`jacobian`) at the start of the step, i.e.
                exp(A dl) with A frozen over the step: first-order accurate in dl as a
                transition matrix (the true one also has dA/ds f terms at second
                order; the quadratic term buys no accuracy and is harmless).
                Qd = diag(0, 0, 0, qa^2, qa^2, qa^2, qk^2) dl (continuous white noise
                of intensity qa^2 on each angle rate and qk^2 on kappa', integrated
                over dl to first order).
Update: standard EKF gain, Joseph form P <- (I - KH) P (I - KH)' + K R K' (stays
    symmetric positive semi-definite under rounding); angles wrapped afterwards.
    kappa is then projected onto [kappa_min, kappa_max] (the controller divides by
    it; the bounds are the controller's own projection bounds).

Singularity: the Euler rows divide by cos(beta). The mean never does (it is
propagated on SE(3)); in the Jacobian cos(beta) is replaced by
sign(cos b) max(|cos b|, COS_BETA_MIN) with COS_BETA_MIN = 1e-3 (|beta| within
1e-3 rad of pi/2), which keeps F finite; the needle of a plane-stabilising loop is
nowhere near there (|beta| < 0.3 in every scenario).

Initialisation (:meth:`EKF.initial`): position = first measurement with std sigma;
angles = the scenario's initial pose (the entry direction set by the needle guide)
with std ``angle_std`` (default 0.1 rad); kappa = kappa_nominal with std
``kappa_rel_std * kappa_nominal`` (default 50 %). All uncorrelated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kinematics as kin
from ..errors import ScenarioError
from ..fields import float_field, list3_field
from ..kinematics import wrap
from .base import EstimatorBase

#: Largest roll (rad) of one covariance sub-step while the bevel spins.
SPIN_SUBSTEP = 0.2

#: Lower bound on |cos(beta)| in the Jacobian (see the module doc).
COS_BETA_MIN = 1e-3

_H = np.hstack([np.eye(3), np.zeros((3, 4))])


def rates(s: np.ndarray, u) -> np.ndarray:
    """f(s, u) = ds/dl, (N, 7): the Euler rows at u1 = 1 and kappa' = 0."""
    s = np.atleast_2d(s)
    out = np.zeros_like(s)
    out[:, :6] = kin.euler_rates(s[:, :6], s[:, 6], 1.0, u)
    return out


def jacobian(s: np.ndarray, u=None) -> np.ndarray:
    """Analytic A = df/ds, (N, 7, 7), of :func:`rates` (u enters f additively, so A
    does not depend on it). cos(beta) is clipped as described in the module doc."""
    s = np.atleast_2d(np.asarray(s, float))
    a, b, g, k = s[:, 3], s[:, 4], s[:, 5], s[:, 6]
    sa, ca, sb, sg, cg = np.sin(a), np.cos(a), np.sin(b), np.sin(g), np.cos(g)
    cb = np.cos(b)
    cb = np.where(cb >= 0.0, 1.0, -1.0) * np.maximum(np.abs(cb), COS_BETA_MIN)
    tb = sb / cb
    A = np.zeros((s.shape[0], 7, 7))
    # x' = sin b
    A[:, 0, 4] = cb
    # y' = -cos b sin a
    A[:, 1, 3] = -cb * ca
    A[:, 1, 4] = sb * sa
    # z' = cos a cos b
    A[:, 2, 3] = -sa * cb
    A[:, 2, 4] = -ca * sb
    # alpha' = k cos g / cos b
    A[:, 3, 4] = k * cg * sb / cb**2
    A[:, 3, 5] = -k * sg / cb
    A[:, 3, 6] = cg / cb
    # beta' = k sin g
    A[:, 4, 5] = k * cg
    A[:, 4, 6] = sg
    # gamma' = -k cos g tan b + u
    A[:, 5, 4] = -k * cg / cb**2
    A[:, 5, 5] = k * sg * tb
    A[:, 5, 6] = -cg * tb
    return A


def mean_step(s: np.ndarray, u, dl) -> np.ndarray:
    """Exact SE(3) step of the state's pose over dl (kappa held); (N, 7)."""
    quat, p = kin.pose_from_coordinates(s[:, :6])
    quat, p = kin.step(quat, p, s[:, 6], u, dl)
    return np.column_stack([kin.coordinates_from_pose(quat, p), s[:, 6]])


@dataclass(frozen=True)
class EKF:
    """Filter parameters, each (N,) (per run).

    position_std : measurement noise sigma assumed by the filter, m.
    kappa_walk : random-walk intensity of kappa, 1/m per sqrt(m).
    angle_walk : random-walk intensity on alpha, beta, gamma, rad per sqrt(m).
    angle_std : initial std of the angles, rad.
    kappa_rel_std : initial std of kappa as a fraction of the initial kappa.
    kappa_min, kappa_max : projection bounds on kappa, 1/m.
    """

    position_std: np.ndarray
    kappa_walk: np.ndarray
    angle_walk: np.ndarray
    angle_std: np.ndarray
    kappa_rel_std: np.ndarray
    kappa_min: np.ndarray
    kappa_max: np.ndarray

    @classmethod
    def build(
        cls,
        n,
        position_std,
        kappa_walk,
        angle_walk,
        angle_std=0.1,
        kappa_rel_std=0.5,
        kappa_min=0.0,
        kappa_max=np.inf,
    ) -> EKF:
        def arr(v):
            return np.broadcast_to(np.asarray(v, float), (n,)).copy()

        return cls(
            *(
                arr(v)
                for v in (
                    position_std,
                    kappa_walk,
                    angle_walk,
                    angle_std,
                    kappa_rel_std,
                    kappa_min,
                    kappa_max,
                )
            )
        )

    def R(self) -> np.ndarray:
        """(N, 3, 3) measurement covariance sigma^2 I."""
        return self.position_std[:, None, None] ** 2 * np.eye(3)

    def initial(self, z, angles, kappa0) -> tuple[np.ndarray, np.ndarray]:
        """(s, P) from the first measurement z (N, 3), prior angles (N, 3), kappa0 (N,)."""
        z = np.atleast_2d(z)
        n = z.shape[0]
        kappa0 = np.broadcast_to(np.asarray(kappa0, float), (n,))
        s = np.column_stack([z, wrap(np.atleast_2d(angles)), kappa0])
        var = np.column_stack(
            [
                np.repeat(self.position_std[:, None] ** 2, 3, 1),
                np.repeat(self.angle_std[:, None] ** 2, 3, 1),
                (self.kappa_rel_std * kappa0) ** 2,
            ]
        )
        P = np.zeros((n, 7, 7))
        P[:, np.arange(7), np.arange(7)] = var
        return s, P

    def predict(self, s, P, u, dl) -> tuple[np.ndarray, np.ndarray]:
        """Propagate (s, P) over an insertion dl (m) with spin u (rad/m) held."""
        n = s.shape[0]
        u = np.broadcast_to(np.asarray(u, float), (n,))
        Adl = jacobian(s, u) * dl
        F = np.eye(7) + Adl + 0.5 * Adl @ Adl
        q = np.zeros((n, 7))
        q[:, 3:6] = self.angle_walk[:, None] ** 2
        q[:, 6] = self.kappa_walk**2
        P_new = F @ P @ np.swapaxes(F, 1, 2)
        P_new[:, np.arange(7), np.arange(7)] += q * dl
        P_new = 0.5 * (P_new + np.swapaxes(P_new, 1, 2))
        return mean_step(s, u, dl), P_new

    def update(self, s, P, z, Rm=None) -> tuple[np.ndarray, np.ndarray]:
        """Measurement update with tip positions z (N, 3); Joseph form.

        Rm (N, 3, 3) defaults to :meth:`R`. Returns new (s, P).
        """
        Rm = self.R() if Rm is None else Rm
        innov = np.asarray(z, float) - s[:, :3]
        S = P[:, :3, :3] + Rm
        PHt = P[:, :, :3]  # P H'
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, 1, 2)), 1, 2)  # (N, 7, 3)
        s_new = s + np.einsum("nij,nj->ni", K, innov)
        s_new[:, 3:6] = wrap(s_new[:, 3:6])
        s_new[:, 6] = np.clip(s_new[:, 6], self.kappa_min, self.kappa_max)
        IKH = np.eye(7) - K @ _H
        P_new = IKH @ P @ np.swapaxes(IKH, 1, 2) + K @ Rm @ np.swapaxes(K, 1, 2)
        P_new = 0.5 * (P_new + np.swapaxes(P_new, 1, 2))
        return s_new, P_new


class EKFEstimator(EstimatorBase):
    """The EKF behind the estimator interface (observer.type = "ekf").

    It corrects with step k's measurement before the controller acts (so ``update``
    is the Kalman update and ``predict`` the propagation with the applied u), and it
    gives the controller its curvature estimate.
    """

    kernel = None  # numpy code: the per-step driver runs it
    measurements = ("position",)
    needs = "the tip position"
    estimates_kappa = True
    latency_ok = False  # it fuses each frame as current
    #: observer.ekf_*: its section's fields (the schema is assembled from every part's).
    OPTIONS = {
        "ekf_position_std": float_field(
            4e-4,
            "EKF: std of the position measurement noise the filter assumes, m (each coordinate).",
            lo=1e-7,
            lo_open=False,
            hi=0.1,
            why="0.1 um to 10 cm: far below any imaging's accuracy (1e-300 made the "
            "innovation covariance singular)",
        ),
        "ekf_kappa_walk": float_field(
            5.0,
            "EKF: random-walk intensity of kappa, 1/m per sqrt(m) (lets the "
            "estimate follow a layer change; 0 holds kappa constant).",
            lo=0.0,
            hi=1e3,
            why="1e3 1/m per sqrt(m): beyond it kappa is not a state worth estimating",
        ),
        "ekf_angle_walk": float_field(
            0.05,
            "EKF: random-walk intensity on alpha, beta, gamma, rad per sqrt(m) "
            "(model error: tissue forces, torsion).",
            lo=0.0,
            hi=10.0,
            why="10 rad per sqrt(m): beyond it the angles are noise",
        ),
        "ekf_angle_std": float_field(
            0.1,
            "EKF: initial std of the angles about the scenario's initial pose "
            "(the needle guide's entry direction), rad.",
            lo=0.0,
            lo_open=True,
            hi=3.2,
            why="pi: an angle's std beyond a half turn says nothing",
        ),
        "ekf_kappa_rel_std": float_field(
            0.5,
            "EKF: initial std of kappa as a fraction of controller.kappa_nominal.",
            lo=0.0,
            lo_open=True,
            hi=10.0,
            why="10: a tenfold relative std says nothing",
        ),
        "ekf_prior_error": list3_field(
            [0.0, 0.0, 0.0],
            "EKF: error of the prior mean of (alpha, beta, gamma) about the true initial "
            "pose, rad (a misaligned needle guide); the prior std stays ekf_angle_std.",
            lo=-1.0,
            hi=1.0,
            why="1 rad: beyond it the filter's linearisation is meaningless",
        ),
    }

    @classmethod
    def check(cls, s, file: str) -> None:
        super().check(s, file)
        c = s["controller"]
        if s["measurement"]["mode"] != "sampled":
            raise ScenarioError(
                "observer 'ekf' runs at the measurement rate; allowed: 'sampled'",
                file=file,
                field="measurement.mode",
            )
        from ..registry import CONTROLLERS

        if CONTROLLERS[c["type"]].estimates_kappa:
            others = ", ".join(repr(k) for k, v in CONTROLLERS.items() if not v.estimates_kappa)
            raise ScenarioError(
                f"observer 'ekf' estimates kappa itself; allowed: {others}",
                file=file,
                field="controller.type",
            )
        from ..controllers.base import check_initial_kappa

        check_initial_kappa(s, file, "the EKF's initial kappa")

    def __init__(self, ekf: EKF, prior_angles: np.ndarray, kappa0: np.ndarray):
        self.ekf = ekf
        self.prior_angles = prior_angles
        self.kappa0 = kappa0
        self.s = self.P = None

    @classmethod
    def from_batch(cls, batch):
        """The prior mean of the angles is the scenario's initial pose, or for a planar
        scenario the planned entry (alpha = -heading, beta = gamma = 0: an out-of-plane
        start is a misaligned guide the filter does not know of), plus
        observer.ekf_prior_error."""
        ekf = EKF.build(
            batch.n,
            *(batch.col(f"observer.ekf_{k}") for k in ("position_std", "kappa_walk", "angle_walk",
                                                        "angle_std", "kappa_rel_std")),
            batch.col("controller.kappa_min"),
            batch.col("controller.kappa_max"),
        )  # fmt: skip
        prior = batch.q0[:, 3:6].copy()
        if batch.scenarios[0]["planar"]:  # the guide points along the planned entry
            prior[:] = (-batch.scenarios[0]["planar"]["start"].get("heading", 0.0), 0.0, 0.0)
        prior += batch.col("observer.ekf_prior_error")
        return cls(ekf, prior, batch.kappa_nominal)

    def initial(self, m) -> None:
        self.s, self.P = self.ekf.initial(m.position, self.prior_angles, self.kappa0)

    def update(self, m, active) -> None:
        s, P = self.ekf.update(self.s, self.P, m.position)
        self._keep(active, s, P)

    def _keep(self, active, s, P) -> None:
        self.s = np.where(active[:, None], s, self.s)
        self.P = np.where(active[:, None, None], P, self.P)

    def estimate(self, th) -> np.ndarray:
        from ..control import trig

        return trig(self.s[:, [0, 4, 5]])

    def kappa_hat(self) -> np.ndarray:
        return self.s[:, 6].copy()

    def predict(self, u, h, active, spin=False) -> None:
        """Propagate over h with u held. The covariance uses the Jacobian at the start
        of a step, so a spinning piece is split into sub-steps of at most
        SPIN_SUBSTEP rad of roll (the mean is exact either way)."""
        u = np.broadcast_to(np.asarray(u, float), (self.s.shape[0],))
        n_sub = np.ones(u.shape[0], int)
        if spin:  # per run, so that a run's numbers never depend on its batch
            n_sub = np.maximum(1, np.ceil(np.abs(u) * h / SPIN_SUBSTEP).astype(int))
        for n in np.unique(n_sub):
            runs = active & (n_sub == n)
            for _ in range(int(n)):
                s, P = self.ekf.predict(self.s, self.P, u, h / n)
                self._keep(runs, s, P)

    def pose(self) -> np.ndarray:
        """(N, 6) estimated (x, y, z, alpha, beta, gamma)."""
        return self.s[:, :6].copy()

    def record(self) -> np.ndarray:
        return np.full((self.s.shape[0], 3), np.nan)

    def kappa_std(self) -> np.ndarray:
        return np.sqrt(self.P[:, 6, 6])
