"""The paper's Figs. 2-4 (states, kappa_hat) and the baseline against the adaptive run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import save


def _plt():
    from ..plots import figures

    return figures()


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
    save(fig, path, dpi=110)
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
    save(fig, path, dpi=110)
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
    save(fig, path, dpi=110)
    plt.close(fig)
