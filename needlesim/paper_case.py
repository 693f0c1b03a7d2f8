"""The paper's simulation case (Motaharifar et al., ACC 2012): figures, table, analysis.

Returns data and writes files; never prints (``needlesim paper`` in cli.py does).

- :func:`write_figures`   fig2/fig3 (states against l, estimates dashed), fig4 (kappa_hat),
                          the baseline against the adaptive run (settle points, band).
- :func:`paper_table`     the summaries side by side and the paper's three claims,
                          judged from the numbers.
- :func:`baseline_poles_state_feedback`, :func:`baseline_poles_output_feedback`
                          linearised closed-loop poles of the baseline with the wrong
                          kappa_nominal, in closed form; :func:`numerical_poles` checks
                          them against a central-difference Jacobian of the engine's own
                          closed-loop rates (:func:`needlesim.loop.compose.closed_loop_rates`).
- :func:`sweep`           poles x eps (and a Gamma sweep), batched, to DIR/sweep.md.

Units: l in m, x in mm on figures and in tables (SI m in the CSV/JSON), angles in rad,
curvatures in 1/m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import control as ctl
from ._io import write_atomic
from .loop.compose import closed_loop_rates, scenario_layout
from .scenario import load_named as load
from .simulation import simulate

CASES = {"baseline": "paper_baseline", "adaptive": "paper_adaptive"}

# ----------------------------------------------------------------- linear analysis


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


def load_case(name: str, overrides: dict | None = None):
    """A paper case with Python-value overrides ({"observer.eps": 0.002, ...})."""
    return load(name, overrides or {})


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
        "state_formula": _sort(baseline_poles_state_feedback(kappa, kn, gains)),
        "state_jacobian": _sort(numerical_poles(s_state)),
        "state_true_kappa": _sort(baseline_poles_state_feedback(kappa, kappa, gains)),
        "output_formula": _sort(baseline_poles_output_feedback(kappa, kn, gains, o["a"], o["eps"])),
        "output_jacobian": _sort(numerical_poles(s)),
        "observer_poles": _sort(np.roots([1.0, *o["a"]]) / o["eps"]),
    }


def _sort(z) -> np.ndarray:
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


# ----------------------------------------------------------------- figures


def _plt():
    from .plots import pyplot

    return pyplot()


def states_figure(path: Path, cols: dict, title: str) -> None:
    """x (mm), beta, gamma (rad) against l (m); observer estimates dashed."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True, layout="constrained")
    l = cols["l"]
    spec = [
        ("x", "x_hat", 1e3, r"$x$ (mm)"),
        ("beta", "beta_hat", 1.0, r"$\beta$ (rad)"),
        ("gamma", "gamma_hat", 1.0, r"$\gamma$ (rad)"),
    ]
    for ax, (k, kh, scale, label) in zip(axes, spec, strict=True):
        ax.plot(l, cols[k] * scale, "b-", lw=1.4, label="true")
        ax.plot(l, cols[kh] * scale, "r--", lw=1.1, label="estimate")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(title)
    axes[-1].set_xlabel(r"insertion length $l$ (m)")
    fig.align_ylabels(axes)  # constrained layout keeps every label inside the figure
    fig.savefig(path, dpi=110)
    plt.close(fig)


def kappa_figure(path: Path, cols: dict, kappa: float, kn: float) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6), layout="constrained")
    ax.plot(cols["l"], cols["kappa_hat"], "b-", lw=1.5, label=r"$\hat\kappa$")
    ax.axhline(kappa, color="g", ls="--", label=rf"true $\kappa$ = {kappa:g} 1/m")
    ax.axhline(kn, color="0.4", ls=":", label=f"nominal / initial = {kn:g} 1/m")
    ax.set_xlabel(r"insertion length $l$ (m)")
    ax.set_ylabel("curvature (1/m)")
    ax.set_title(
        rf"Fig. 4: curvature estimate of the adaptive controller ($\kappa$ = {kappa:g} 1/m)"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(out: Path, runs: dict) -> list[Path]:
    """runs: {"baseline"|"adaptive": Result}. Returns the PNG paths."""
    out = Path(out)
    cb = runs["baseline"].columns
    sa, ca = runs["adaptive"].scenario, runs["adaptive"].columns
    paths = [
        out / "fig2_baseline_states.png",
        out / "fig3_adaptive_states.png",
        out / "fig4_kappa_hat.png",
        out / "overlay_baseline_adaptive.png",
    ]
    kap, kn = sa["needle"]["kappa"], sa["controller"]["kappa_nominal"]
    where = rf"($\kappa$ = {kap:g} 1/m, $\kappa_n$ = {kn:g} 1/m)"
    states_figure(paths[0], cb, f"Fig. 2: baseline (Kallem-Cowan)\n{where}")
    states_figure(paths[1], ca, f"Fig. 3: adaptive output feedback (Motaharifar et al.)\n{where}")
    kappa_figure(paths[2], ca, kap, kn)
    overlay_figure(paths[3], runs, where)
    return paths


def overlay_figure(path: Path, runs: dict, where: str) -> None:
    """x of the baseline and the adaptive run on one axis, each one's settle point
    marked and the settle tolerance +-summary.settle_x_tol shaded."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.8), layout="constrained")
    tol = runs["adaptive"].scenario["summary"]["settle_x_tol"]
    ax.axhspan(
        -tol * 1e3, tol * 1e3, color="0.85", label=rf"settle tolerance $\pm${tol * 1e3:g} mm"
    )
    for key, color in (("baseline", "C0"), ("adaptive", "C3")):
        r = runs[key]
        ax.plot(r["l"], r["x"] * 1e3, color=color, lw=1.4, label=key)
        ls = r.summary.settle_length
        if ls is not None and np.isfinite(ls):
            ax.axvline(ls, color=color, ls="--", lw=1.0, label=f"{key} settles, $l$ = {ls:.4g} m")
    ax.set_xlabel(r"insertion length $l$ (m)")
    ax.set_ylabel(r"$x$ (mm)")
    ax.set_title(f"Baseline against adaptive {where}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------- table and claims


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


def run_case(out: Path, sinks=None, warn=None, do_sweep: bool = False) -> dict:
    """Both controllers of the paper's case into out/<case> (as ``needlesim run``
    writes them; ``sinks``: Rerun flags, None records nothing), then the figures and
    tables (:func:`write_outputs`). Returns {"results": {case: Result}, "summaries":
    {case: summary dict}, "paths": {what: Path}}."""
    from ._io import make_folder
    from .runner import run
    from .scenario import load_named

    out = make_folder(Path(out))
    runs, summaries = {}, {}
    for key, name in CASES.items():
        result = run(load_named(name), out / key, sinks=sinks, warn=warn)
        runs[key], summaries[key] = result, result.summary.to_dict()
    paths = write_outputs(out, runs, summaries, do_sweep=do_sweep)
    return {"results": runs, "summaries": summaries, "paths": paths}


def write_outputs(out: Path, runs: dict, summaries: dict, do_sweep: bool = False) -> dict:
    """Figures, paper_table.md, analysis.md (and sweep.md). Returns {what: path}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sa, ca = runs["adaptive"].scenario, runs["adaptive"].columns
    kappa, kn = sa["needle"]["kappa"], sa["controller"]["kappa_nominal"]
    paths = dict(zip(("fig2", "fig3", "fig4", "overlay"), write_figures(out, runs), strict=True))
    table = paper_table(summaries, ca, kappa, kn)
    paths["table"] = out / "paper_table.md"
    write_atomic(paths["table"], table + "\n")
    paths["analysis"] = out / "analysis.md"
    write_atomic(paths["analysis"], analysis_markdown(linear_analysis()) + "\n")
    if do_sweep:
        paths["sweep"] = out / "sweep.md"
        write_atomic(paths["sweep"], sweep_markdown(sweep()) + "\n")
    return paths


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


# ----------------------------------------------------------------- sweep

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
    short = {"settled": "S", "not settled": "n", "runaway": "R", "non-finite": "NaN"}
    for key in CASES:
        s = res[key]
        lines += [
            f"## {key}: settle length (m) or class; final |x| (mm); final kappa_hat",
            "",
            "S = settled, n = bounded but not settled, R = runaway (final |x| is its maximum).",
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
