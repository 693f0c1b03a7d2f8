"""paper_table.md: the two runs' summaries side by side, and the paper's three claims
judged from the numbers."""

from __future__ import annotations

import numpy as np


def _mm(v):
    return "never" if v is None else f"{v * 1e3:.3f}"


def _f(v, fmt=".4g"):
    return "never" if v is None else format(v, fmt)


def _settled(s: dict) -> bool:
    return s["settle_length"] is not None


def kappa_hat_converged(
    kh: np.ndarray, l: np.ndarray, frac: float = 0.25, rel: float = 1e-3
) -> tuple[bool, float]:
    """(converged, spread): kappa_hat moved by less than rel * |kappa_hat| over the
    last ``frac`` of the run."""
    tail = kh[l >= l[-1] * (1.0 - frac)]
    spread = float(tail.max() - tail.min())
    return spread <= rel * abs(float(kh[-1])), spread


def claims(
    summaries: dict, adaptive_cols: dict, kappa: float, kn: float, true_tol: float = 0.05
) -> list[str]:
    """The paper's three claims, each judged from the numbers (one paragraph each)."""
    b, a = summaries["baseline"], summaries["adaptive"]
    L = b["final_l"]
    out = []
    fb = b["final_abs"]
    if _settled(b):
        verdict = (
            f"the baseline settles at l = {b['settle_length']:.4g} m (final |x| = "
            f"{_mm(fb['x'])} mm, |beta| = {fb['beta']:.3g}, |gamma| = {fb['gamma']:.3g} rad)"
        )
        if _settled(a):
            ratio = b["settle_length"] / a["settle_length"]
            verdict += f", {ratio:.3g} times the adaptive controller's settle length"
        verdict += ": DISAGREES - in this simulation the baseline with the wrong kappa converges."
    else:
        verdict = (
            f"the baseline does not settle within {L:.4g} m (final |x| = {_mm(fb['x'])} mm, "
            f"|beta| = {fb['beta']:.3g}, |gamma| = {fb['gamma']:.3g} rad): AGREES."
        )
    out.append('1. Baseline "should not be acceptable": ' + verdict)

    fa = a["final_abs"]
    near = _settled(a)
    out.append(
        '2. Adaptive "brings all states near 0": final |x| = '
        f"{_mm(fa['x'])} mm, |beta| = {fa['beta']:.3g}, |gamma| = {fa['gamma']:.3g} rad, "
        f"settle length {_f(a['settle_length'])} m: "
        + ("AGREES." if near else f"DISAGREES - not settled within {a['final_l']:.4g} m.")
    )

    kh = adaptive_cols["kappa_hat"]
    conv, spread = kappa_hat_converged(kh, adaptive_cols["l"])
    khf = float(kh[-1])
    off = abs(khf - kappa) / kappa
    toward = abs(khf - kappa) < abs(kn - kappa)
    txt = (
        f"kappa_hat goes {kn:g} -> {khf:.4g} 1/m (true {kappa:g}); it "
        + ("has converged" if conv else "has not converged")
        + f" (spread {spread:.2g} 1/m over the last quarter of the run), "
        + f"{off * 100:.1f} % from the true value, having moved "
        + ("towards" if toward else "AWAY from")
        + " it: "
    )
    if conv and off > true_tol:
        txt += "AGREES (converges, not to the true value)"
        if not toward:
            txt += "; but it moved away from the truth, which the paper does not report."
        else:
            txt += "."
    elif conv:
        txt += "DISAGREES - it converges to the true value."
    else:
        txt += "DISAGREES - it does not converge."
    out.append('3. "kappa_hat converges, but not to the true value": ' + txt)
    return out


def paper_table(summaries: dict, adaptive_cols: dict, kappa: float, kn: float) -> str:
    """Markdown: summary numbers side by side, then the claims in words."""
    rows = [
        ("settle length (m)", lambda s: _f(s["settle_length"])),
        ("max \\|x\\| (mm)", lambda s: _mm(s["max_abs"]["x"])),
        ("final \\|x\\| (mm)", lambda s: _mm(s["final_abs"]["x"])),
        ("max \\|beta\\| (rad)", lambda s: _f(s["max_abs"]["beta"])),
        ("final \\|beta\\| (rad)", lambda s: _f(s["final_abs"]["beta"])),
        ("max \\|gamma\\| (rad)", lambda s: _f(s["max_abs"]["gamma"])),
        ("final \\|gamma\\| (rad)", lambda s: _f(s["final_abs"]["gamma"])),
        ("final kappa_hat (1/m)", lambda s: _f(s["final_kappa_hat"])),
        ("saturated length (m)", lambda s: _f(s["saturated_length"])),
        ("nan_free", lambda s: str(s["nan_free"])),
        ("stopped_reason", lambda s: s["stopped_reason"]),
        ("final l (m)", lambda s: _f(s["final_l"])),
    ]
    b, a = summaries["baseline"], summaries["adaptive"]
    lines = [
        "# The paper's case: baseline against adaptive",
        "",
        f"True kappa {kappa:g} 1/m, nominal / initial estimate {kn:g} 1/m. "
        "Numbers from baseline/summary.json and adaptive/summary.json; "
        "settle rule: " + b["settle_rule"] + ".",
        "",
        "| quantity | baseline | adaptive |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {fn(b)} | {fn(a)} |" for name, fn in rows]
    lines += ["", "## The paper's claims against this simulation", ""]
    lines += [c + "\n" for c in claims(summaries, adaptive_cols, kappa, kn)]
    return "\n".join(lines)
