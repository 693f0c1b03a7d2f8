"""The baseline's linearised closed loop with the wrong kappa_nominal: its poles in closed
form, against a central-difference Jacobian of the engine's own closed-loop rates, and
the linear design's largest w3 demand; analysis.md."""

from __future__ import annotations

import numpy as np

from .. import control as ctl
from ..loop.compose import closed_loop_rates, scenario_layout
from .cases import CASES, load_case


def baseline_poles_state_feedback(kappa: float, kn: float, gains) -> np.ndarray:
    """Poles (1/m) of the baseline law with curvature value kn on the true-kappa plant,
    full state measured, linearised at p = 0.

    With w = W(p, kappa) and r = kappa / kn the law gives, exactly (not only linearised,
    while unsaturated and off the singular set), w3' = r v + kappa^2 (1/r - 1) w2 with
    v = -k1 w1 - k2 w2 - k3 w3 / r, hence the characteristic polynomial
        s^3 + k3 s^2 + (r k2 + kappa^2 (1 - 1/r)) s + r k1.
    """
    k1, k2, k3 = gains
    r = kappa / kn
    return np.roots([1.0, k3, r * k2 + kappa**2 * (1.0 - 1.0 / r), r * k1])


def baseline_output_feedback_matrix(kappa, kn, gains, a, eps) -> np.ndarray:
    """Linearisation at 0 of the output-feedback baseline, state (x, beta, gamma, w_hat).

    Linearised: x' = b, b' = kappa g, g' = -kappa b + u, the estimates
    (x^, b^, g^) = (w1^, w2^, w3^ / kn), u = (v + kn^2 w2^) / kn with v = -k . w^, and
    the observer's phi0 = -kn^2 w2^ + kn u = v.
    """
    k1, k2, k3 = gains
    h = np.asarray(a, float) / np.array([eps, eps**2, eps**3])
    # u = c . w_hat
    c = np.array([-k1, -k2 + kn * kn, -k3]) / kn
    v = np.array([-k1, -k2, -k3])
    M = np.zeros((6, 6))
    M[0, 1] = 1.0
    M[1, 2] = kappa
    M[2, 1] = -kappa
    M[2, 3:] = c
    M[3, 0], M[3, 3], M[3, 4] = h[0], -h[0], 1.0
    M[4, 0], M[4, 3], M[4, 5] = h[1], -h[1], 1.0
    M[5, 0], M[5, 3] = h[2], -h[2]
    M[5, 3:] += v
    return M


def baseline_poles_output_feedback(kappa, kn, gains, a, eps) -> np.ndarray:
    """Eigenvalues (1/m) of :func:`baseline_output_feedback_matrix`.

    As eps -> 0 three of them go to the observer's roots(a) / eps and the other three to
    the roots of s^3 + r k3 s^2 + (r k2 + kappa^2 (1 - 1/r)) s + r k1 (ideal observer:
    w^ = w carries the TRUE kappa, so k3 is scaled by r too, unlike in state feedback).
    """
    return np.linalg.eigvals(baseline_output_feedback_matrix(kappa, kn, gains, a, eps))


def closed_loop_jacobian(scenario, h: float = 1e-7) -> np.ndarray:
    """Central-difference Jacobian at p = 0 (and w_hat = 0) of the simulator's own
    continuous closed loop (:func:`needlesim.loop.compose.closed_loop_rates`).

    State (x, beta, gamma) plus w_hat when there is an observer; th is held at
    kappa_nominal (the baseline). y, z, alpha do not enter the reduced dynamics.
    """
    obs = scenario["observer"]["type"] == "high_gain"
    n = 6 if obs else 3
    th = scenario["controller"]["kappa_nominal"]
    rows = [0, 4, 5] + ([6, 7, 8] if obs else [])
    lay = scenario_layout(scenario)

    def f(d):
        state = np.zeros(lay.nx)
        state[[0, 4, 5]] = d[:3]
        if obs:
            state[6:9] = d[3:6]
        if lay.adapts:
            state[lay.o_c] = th
        return closed_loop_rates(scenario, state)[rows]

    J = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        J[:, j] = (f(e) - f(-e)) / (2 * h)
    return J


def numerical_poles(scenario) -> np.ndarray:
    return np.linalg.eigvals(closed_loop_jacobian(scenario))


def linear_analysis(overrides: dict | None = None) -> dict:
    """Poles of the baseline (state and output feedback), formula and Jacobian."""
    s = load_case(CASES["baseline"], overrides)
    c, o = s["controller"], s["observer"]
    kappa, kn = s["needle"]["kappa"], c["kappa_nominal"]
    gains = ctl.gains_from_poles(c["poles"])
    s_state = s.replace(measurement={"type": "state"}, observer={"type": "none"})
    return {
        "kappa": kappa,
        "kappa_nominal": kn,
        "design_poles": np.asarray(c["poles"], float),
        "state_formula": sort_poles(baseline_poles_state_feedback(kappa, kn, gains)),
        "state_jacobian": sort_poles(numerical_poles(s_state)),
        "state_true_kappa": sort_poles(baseline_poles_state_feedback(kappa, kappa, gains)),
        "output_formula": sort_poles(
            baseline_poles_output_feedback(kappa, kn, gains, o["a"], o["eps"])
        ),
        "output_jacobian": sort_poles(numerical_poles(s)),
        "observer_poles": sort_poles(np.roots([1.0, *o["a"]]) / o["eps"]),
    }


def sort_poles(z) -> np.ndarray:
    z = np.asarray(z, complex)
    return z[np.lexsort((z.imag, -z.real))]


def max_w3_demand(kappa_model: float, p0, poles, length: float = 1.0) -> float:
    """max |w3(l)| of the linear design w' = A w from w(0) = W(p0, kappa_model).

    The needle can deliver |w3| <= kappa cos(beta) only; a design whose response asks
    for more is infeasible from p0 (the law then saturates or crosses the singular set).
    """
    import scipy.linalg

    A = ctl.companion(ctl.gains_from_poles(poles))
    w = ctl.W(np.atleast_2d(np.asarray(p0, float)), kappa_model)[0]
    ls = np.linspace(0.0, length, 2001)
    E = scipy.linalg.expm(A * (ls[1] - ls[0]))
    peak, cur = abs(w[2]), w.copy()
    for _ in ls[1:]:
        cur = E @ cur
        peak = max(peak, abs(cur[2]))
    return float(peak)


def _fmt_poles(z) -> str:
    parts = []
    for p in z:
        if abs(p.imag) < 1e-4 * max(1.0, abs(p)):  # triple roots split by rounding
            parts.append(f"{p.real:.4g}")
        else:
            parts.append(f"{p.real:.4g}{p.imag:+.4g}j")
    return ", ".join(parts)


def analysis_markdown(an: dict) -> str:
    r = an["kappa"] / an["kappa_nominal"]
    return "\n".join(
        [
            "# Linearised closed loop of the baseline with the wrong kappa_nominal",
            "",
            f"kappa = {an['kappa']:g} 1/m, kappa_nominal = {an['kappa_nominal']:g} 1/m "
            f"(r = {r:.4g}), design poles {_fmt_poles(an['design_poles'])} 1/m.",
            "",
            "| loop | poles (1/m) |",
            "|---|---|",
            f"| state feedback, true kappa (design) | {_fmt_poles(an['state_true_kappa'])} |",
            f"| state feedback, wrong kn, formula | {_fmt_poles(an['state_formula'])} |",
            f"| state feedback, wrong kn, Jacobian | {_fmt_poles(an['state_jacobian'])} |",
            f"| output feedback, wrong kn, formula | {_fmt_poles(an['output_formula'])} |",
            f"| output feedback, wrong kn, Jacobian | {_fmt_poles(an['output_jacobian'])} |",
            f"| observer alone, roots(a)/eps | {_fmt_poles(an['observer_poles'])} |",
            "",
            "State-feedback formula: s^3 + k3 s^2 + (r k2 + kappa^2 (1 - 1/r)) s + r k1. "
            "Output-feedback formula: eigenvalues of the 6x6 linearisation "
            "(`paper.baseline_output_feedback_matrix`). Jacobian: central differences of "
            "`needlesim.loop.compose.closed_loop_rates` at p = 0.",
        ]
    )
