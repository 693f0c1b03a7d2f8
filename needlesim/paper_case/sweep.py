"""sweep.md: both paper cases over triple poles x observer eps, and the adaptive one over
Gamma in output and in state feedback, batched."""

from __future__ import annotations

import numpy as np

from ..simulation import simulate
from .analysis import max_w3_demand
from .cases import CASES, load_case

SWEEP_POLES = (-10.0, -15.0, -20.0, -25.0, -30.0, -40.0, -60.0)
SWEEP_EPS = (1e-3, 2e-3, 3e-3, 5e-3, 10e-3)
SWEEP_GAMMA = (1e2, 1e3, 1e4, 1e5, 1e6)


def classify(summary: dict, i: int) -> str:
    """settled / bounded (not settled, final |x| below its max) / runaway."""
    if np.isfinite(summary["settle_length"][i]):
        return "settled"
    if not summary["nan_free"][i]:
        return "non-finite"
    mx, fx = summary["max_abs"][i, 0], summary["final_abs"][i, 0]
    return "runaway" if fx >= 0.999 * mx else "not settled"


def _batch_summary(name: str, overrides_list: list[dict]) -> dict:
    """Summaries of one case under each overrides dict, as arrays over the list."""
    results = simulate([load_case(name, o) for o in overrides_list], record=False)
    sm = [r.summary for r in results]
    return {
        "settle_length": np.array([x.settle_length for x in sm]),
        "nan_free": np.array([x.nan_free for x in sm]),
        "max_abs": np.array([x.max_abs for x in sm]),
        "final_abs": np.array([x.final_abs for x in sm]),
        "final_kappa_hat": np.array([x.final_kappa_hat for x in sm]),
    }


def sweep(poles=SWEEP_POLES, eps=SWEEP_EPS, gammas=SWEEP_GAMMA) -> dict:
    """Batched runs of both paper scenarios over triple poles x eps, and of the
    adaptive one over Gamma in output and in state feedback. Returns the raw data."""
    grid = [(p, e) for p in poles for e in eps]
    ovr = [{"controller.poles": [p, p, p], "observer.eps": e} for p, e in grid]
    res = {"grid": grid, "poles": poles, "eps": eps, "gammas": gammas}
    for key, name in CASES.items():
        res[key] = _batch_summary(name, ovr)
    state = {"measurement.type": "state", "observer.type": "none"}
    g_ovr = [{"controller.adaptation_gain": g} for g in gammas]
    res["gamma_output"] = _batch_summary(CASES["adaptive"], g_ovr)
    res["gamma_state"] = _batch_summary(CASES["adaptive"], [o | state for o in g_ovr])
    base = load_case(CASES["baseline"])
    res["demand"] = {
        p: (
            max_w3_demand(base["controller"]["kappa_nominal"], _p0(base), [p] * 3),
            base["controller"]["kappa_nominal"] * np.cos(base["initial"]["beta"]),
        )
        for p in poles
    }
    return res


def _p0(s) -> list[float]:
    return [s["initial"]["x"], s["initial"]["beta"], s["initial"]["gamma"]]


def sweep_markdown(res: dict) -> str:
    lines = [
        "# Sweep: triple controller pole x observer eps (paper scenarios, other fields "
        "as in the scenario files)",
        "",
    ]
    short = {"not settled": "n", "runaway": "R", "non-finite": "NaN"}
    for key in CASES:
        s = res[key]
        lines += [
            f"## {key}: settle length (m) or class; final |x| (mm); final kappa_hat",
            "",
            "Each cell: the settle length (m) where the run settled, else n (bounded but not "
            "settled) or R (runaway: its final |x| is its maximum); then its final |x| (mm) "
            "and final kappa_hat (1/m).",
            "",
            "| pole (1/m) | " + " | ".join(f"eps {e * 1e3:g} mm" for e in res["eps"]) + " |",
            "|---" * (len(res["eps"]) + 1) + "|",
        ]
        for p in res["poles"]:
            cells = []
            for e in res["eps"]:
                i = res["grid"].index((p, e))
                c = classify(s, i)
                st = s["settle_length"][i]
                head = f"{st:.3f}" if c == "settled" else short[c]
                cells.append(
                    f"{head}; {s['final_abs'][i, 0] * 1e3:.2f}; {s['final_kappa_hat'][i]:.3f}"
                )
            lines.append(f"| {p:g} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "## Linear design demand from X0 (nominal kappa)",
        "",
        "max |w3| of the linear response w' = A w from W(X0, kappa_nominal), against "
        "what the nominal needle can deliver, kappa_nominal cos(beta0).",
        "",
        "| pole (1/m) | max \\|w3\\| demanded (1/m) | available (1/m) | feasible |",
        "|---|---|---|---|",
    ]
    for p, (d, avail) in res["demand"].items():
        lines.append(f"| {p:g} | {d:.3f} | {avail:.3f} | {'yes' if d <= avail else 'no'} |")
    lines += [
        "",
        "## Adaptation gain Gamma (adaptive scenario), output vs state feedback",
        "",
        "| Gamma | output fb: class | final kappa_hat | state fb: class | final kappa_hat |",
        "|---|---|---|---|---|",
    ]
    for i, g in enumerate(res["gammas"]):
        so, ss = res["gamma_output"], res["gamma_state"]
        lines.append(
            f"| {g:g} | {classify(so, i)} | {so['final_kappa_hat'][i]:.4g} | "
            f"{classify(ss, i)} | {ss['final_kappa_hat'][i]:.4g} |"
        )
    return "\n".join(lines)
