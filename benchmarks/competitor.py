"""What a user would write instead of needlesim: the baseline of every benchmark here.

No needlesim import: the closed loop of docs/model.md written directly from a
scenario's numbers (a plain dict, e.g. ``Scenario.to_dict()`` or the JSON file below),
the way someone with numpy and scipy would write it:

- continuous mode: a scalar right-hand side in plain Python floats (``math``, no
  arrays inside) and one ``scipy.integrate.solve_ivp`` call per run;
- sampled mode: a plain-float Python loop over control steps (the exact arc of the
  plant with a 3x3 rotation matrix, the observer's zero-order hold from one
  ``scipy.linalg.expm``, the adaptive step), as a user would write the sampled loop.

Covered: the high-gain observer with the adaptive or the Kallem-Cowan controller and
measurement type "x" (the paper's cases). The benchmarks check that these equations
give needlesim's numbers before they time anything.

Run alone, it is the whole-process competitor (imports included)::

    python benchmarks/competitor.py SCENARIOS.json [--rtol 1e-8] [--method RK45]
"""

from __future__ import annotations

import functools
import math
import random

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp


def constants(d: dict) -> dict:
    """The loop's constants as plain floats, from a scenario's fields."""
    c, o = d["controller"], d["observer"]
    if o["type"] != "high_gain" or c["type"] not in ("adaptive", "kallem_cowan"):
        raise ValueError(
            "the competitor covers the high-gain observer with the adaptive "
            "or Kallem-Cowan controller"
        )
    if d["measurement"]["type"] != "x":
        raise ValueError("the competitor measures x only")
    poly = np.real(np.poly(c["poles"]))  # s^3 + k3 s^2 + k2 s + k1
    eps = o["eps"]
    lam = [float(v) for v in c["lambda_poles"]]
    P = scipy.linalg.solve_continuous_lyapunov(np.diag(lam), -np.diag(c["q"]))
    return dict(
        adaptive=c["type"] == "adaptive",
        kappa=float(d["needle"]["kappa"]),
        k=(float(poly[3]), float(poly[2]), float(poly[1])),
        H=tuple(float(a) / eps**i for i, a in enumerate(o["a"], 1)),
        a=[float(v) for v in o["a"]],
        eps=float(eps),
        sb_max=math.sin(c["beta_max"]),
        sg_max=math.sin(c["gamma_max"]),
        c_min=math.cos(c["beta_max"]) * math.cos(c["gamma_max"]),
        u_max=float(c["u_max"]),
        gam=float(c["adaptation_gain"]),
        lam=lam,
        P=[[float(v) for v in row] for row in 0.5 * (P + P.T)],
        kmin=float(c["kappa_min"]),
        kmax=float(c["kappa_max"]),
        th0=float(c["kappa_nominal"]),
        q0=[float(d["initial"][k]) for k in ("x", "y", "z", "alpha", "beta", "gamma")],
        length=float(d["insertion"]["length"]),
        dl=float(d["insertion"]["speed"]) / float(d["measurement"]["rate"]),
        noise=float(d["measurement"]["noise"]),
    )


def _estimate(w0, w1, w2, th, sb_max, sg_max):
    """Saturated inverse of w = (x, sin b, th cos b sin g): (x, sb, cb, sg, cg)."""
    sb = min(max(w1, -sb_max), sb_max)
    cb = math.sqrt(1.0 - sb * sb)
    sg = min(max(w2 / (th * cb), -sg_max), sg_max)
    return w0, sb, cb, sg, math.sqrt(1.0 - sg * sg)


def _law(x, sb, cb, sg, cg, th, k1, k2, k3, c_min, u_max):
    v = -(k1 * x + k2 * sb + k3 * th * cb * sg)
    c = cb * cg
    den = math.copysign(max(abs(c), c_min), c) if c != 0.0 else c_min
    return min(max((v + th * th * sb) / (th * den), -u_max), u_max)


def _adapt(x, sb, cb, sg, cg, th, z0, z1, z2, u, gam, lam, P, kmin, kmax):
    e0, e1, e2 = x - z0, sb - z1, th * cb * sg - z2
    g11, g12 = cb * sg, -th * sb
    pe1 = P[1][0] * e0 + P[1][1] * e1 + P[1][2] * e2
    pe2 = P[2][0] * e0 + P[2][1] * e1 + P[2][2] * e2
    dth = gam * (g11 * pe1 + g12 * pe2)
    if (th <= kmin and dth < 0.0) or (th >= kmax and dth > 0.0):
        dth = 0.0
    return (
        dth,
        sb - lam[0] * e0,
        g11 * th - lam[1] * e1,
        th * cb * cg * u + g12 * th + g11 * dth - lam[2] * e2,
    )


def make_rhs(c: dict):
    """d/dl of (x, y, z, alpha, beta, gamma, w_hat (3), th, zeta (3)), plain floats."""
    kappa, (k1, k2, k3), (H0, H1, H2) = c["kappa"], c["k"], c["H"]
    sb_max, sg_max, c_min, u_max = c["sb_max"], c["sg_max"], c["c_min"], c["u_max"]
    gam, lam, P, kmin, kmax, adaptive = (
        c["gam"],
        c["lam"],
        c["P"],
        c["kmin"],
        c["kmax"],
        c["adaptive"],
    )

    def rhs(_l, s):
        x, _y, _z, a, b, g, w0, w1, w2, th, z0, z1, z2 = s.tolist()
        xh, sbh, cbh, sgh, cgh = _estimate(w0, w1, w2, th, sb_max, sg_max)
        u = _law(xh, sbh, cbh, sgh, cgh, th, k1, k2, k3, c_min, u_max)
        sb, cb, sg, cg = math.sin(b), math.cos(b), math.sin(g), math.cos(g)
        innov = x - w0
        phi = -th * th * sbh + th * cbh * cgh * u
        if adaptive:
            dth, dz0, dz1, dz2 = _adapt(
                xh, sbh, cbh, sgh, cgh, th, z0, z1, z2, u, gam, lam, P, kmin, kmax
            )
        else:
            dth = dz0 = dz1 = dz2 = 0.0
        return [
            sb,
            -cb * math.sin(a),
            math.cos(a) * cb,
            kappa * cg / cb,
            kappa * sg,
            -kappa * cg * sb / cb + u,
            w1 + H0 * innov,
            w2 + H1 * innov,
            phi + H2 * innov,
            dth,
            dz0,
            dz1,
            dz2,
        ]

    return rhs


def initial_state(c: dict) -> list[float]:
    """The observer starts at the first measurement (w2 = w3 = 0), zeta(0) = W(p_hat(0))."""
    x0 = c["q0"][0]
    return c["q0"] + [x0, 0.0, 0.0, c["th0"], x0, 0.0, 0.0]


def solve(d: dict, rtol=1e-8, atol=None, method="RK45", dense=False):
    """One solve_ivp call over the whole insertion; atol defaults to rtol / 100."""
    c = constants(d)
    return solve_ivp(
        make_rhs(c),
        (0.0, c["length"]),
        initial_state(c),
        method=method,
        rtol=rtol,
        atol=rtol / 100 if atol is None else atol,
        dense_output=dense,
    )


# ---------------------------------------------------------------- sampled mode


def _zoh(c: dict, h: float):
    """Observer over h with y and phi0 held: w <- Ad w + by y + bphi phi0 (one expm,
    cached: the runs of a sweep mostly share their observer, as needlesim exploits)."""
    return _zoh_cached(tuple(c["H"]), h)


@functools.lru_cache(maxsize=256)
def _zoh_cached(H: tuple, h: float):
    M = np.zeros((5, 5))
    M[0, 1] = M[1, 2] = 1.0
    M[:3, 0] -= H
    M[:3, 3] = H
    M[2, 4] = 1.0
    E = scipy.linalg.expm(M * h)
    return E[:3, :3].tolist(), E[:3, 3].tolist(), E[:3, 4].tolist()


def sampled_loop(d: dict, rows: bool = False, seed: int = 0):
    """The sampled-data loop in plain floats. Returns (x, beta, gamma, th) of the last
    row, or every row's (l, x, beta, gamma, u, th) with ``rows``."""
    c = constants(d)
    kappa, (k1, k2, k3), adaptive = c["kappa"], c["k"], c["adaptive"]
    sb_max, sg_max, c_min, u_max = c["sb_max"], c["sg_max"], c["c_min"], c["u_max"]
    gam, lam, P, kmin, kmax = c["gam"], c["lam"], c["P"], c["kmin"], c["kmax"]
    L, dl, sigma = c["length"], c["dl"], c["noise"]
    K = max(1, math.ceil(L / dl - 1e-9))
    zoh_dl = zoh_last = _zoh(c, dl)
    h_last = L - (K - 1) * dl
    if abs(h_last - dl) > 1e-9 * dl:  # a shorter final step
        zoh_last = _zoh(c, h_last)
    gauss = random.Random(seed).gauss
    x, y, z, a, b, g = c["q0"]
    # R = Rx(a) Ry(b) Rz(g), rows as lists
    ca, sa, cb, sb, cg, sg = (
        math.cos(a),
        math.sin(a),
        math.cos(b),
        math.sin(b),
        math.cos(g),
        math.sin(g),
    )
    R = [
        [cb * cg, -cb * sg, sb],
        [ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb],
        [sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb],
    ]
    th = c["th0"]
    out = []
    w = zeta = None
    for k in range(K + 1):
        l = min(k * dl, L)
        beta = math.asin(min(max(R[0][2], -1.0), 1.0))
        gamma = math.atan2(-R[0][1], R[0][0])
        ym = x + (sigma * gauss(0.0, 1.0) if sigma else 0.0)
        if w is None:
            w = [ym, 0.0, 0.0]
        xh, sbh, cbh, sgh, cgh = _estimate(w[0], w[1], w[2], th, sb_max, sg_max)
        if zeta is None:
            zeta = [xh, sbh, th * cbh * sgh]
        u = _law(xh, sbh, cbh, sgh, cgh, th, k1, k2, k3, c_min, u_max)
        if rows:
            out.append((l, x, beta, gamma, u, th))
        if k == K:
            break
        h = min((k + 1) * dl, L) - l
        # plant: exact arc, R <- R exp(h hat(kappa, 0, u)), p <- p + R V (0, 0, h)
        wx, wz = kappa * h, u * h
        t2 = wx * wx + wz * wz
        t = math.sqrt(t2)
        if t < 1e-4:
            A, B, C = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
        else:
            A, B, C = math.sin(t) / t, (1.0 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t)
        d0, d1, d2 = C * wx * wz * h, -B * wx * h, (1.0 - C * wx * wx) * h
        x += R[0][0] * d0 + R[0][1] * d1 + R[0][2] * d2
        y += R[1][0] * d0 + R[1][1] * d1 + R[1][2] * d2
        z += R[2][0] * d0 + R[2][1] * d1 + R[2][2] * d2
        # exp(hat(phi)) = I + A K + B K^2 with phi = (wx, 0, wz)
        E = [
            [1.0 - B * wz * wz, -A * wz, B * wx * wz],
            [A * wz, 1.0 - B * t2, -A * wx],
            [B * wx * wz, A * wx, 1.0 - B * wx * wx],
        ]
        R = [[r[0] * E[0][j] + r[1] * E[1][j] + r[2] * E[2][j] for j in range(3)] for r in R]
        # observer: exact zero-order hold
        Ad, by, bphi = zoh_last if k == K - 1 else zoh_dl
        phi = -th * th * sbh + th * cbh * cgh * u
        w = [
            Ad[r][0] * w[0] + Ad[r][1] * w[1] + Ad[r][2] * w[2] + by[r] * ym + bphi[r] * phi
            for r in range(3)
        ]
        if adaptive:  # zeta by the exact ZOH of its linear part, th by a clipped Euler step
            dth, *dz = _adapt(
                xh, sbh, cbh, sgh, cgh, th, zeta[0], zeta[1], zeta[2], u, gam, lam, P, kmin, kmax
            )
            zeta = [
                math.exp(lam[j] * h) * zeta[j]
                + math.expm1(lam[j] * h) / lam[j] * (dz[j] - lam[j] * zeta[j])
                for j in range(3)
            ]
            th = min(max(th + h * dth, kmin), kmax)
    return out if rows else (x, beta, gamma, th)


def main(argv=None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", help="JSON file: one scenario dict or a list of them")
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--method", default="RK45")
    args = ap.parse_args(argv)
    with open(args.scenarios) as fh:
        ds = json.load(fh)
    for d in ds if isinstance(ds, list) else [ds]:
        if d["measurement"]["mode"] == "continuous":
            sol = solve(d, args.rtol, method=args.method)
            x, beta, gamma = sol.y[0, -1], sol.y[4, -1], sol.y[5, -1]
        else:
            x, beta, gamma, _ = sampled_loop(d)
        print(f"{x:.6e} {beta:.6e} {gamma:.6e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
