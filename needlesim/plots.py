"""The standard figure of a run (matplotlib, Agg backend: files, no window)."""

from __future__ import annotations

from pathlib import Path

_PANELS = (
    ("x", "x_hat", 1e3, "x (mm)"),
    ("beta", "beta_hat", 1.0, "beta (rad)"),
    ("gamma", "gamma_hat", 1.0, "gamma (rad)"),
    ("kappa", "kappa_hat", 1.0, "kappa (1/m)"),
    ("u", None, 1.0, "u (rad/m)"),
)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run_figure(result, path: str | Path | None = None):
    """x, beta, gamma and kappa (true solid, estimate dashed) and u against l."""
    plt = pyplot()
    cols = result.columns
    if cols is None:
        raise ValueError("Result.plot needs the trajectory (simulate with record=True)")
    fig, axes = plt.subplots(len(_PANELS), 1, figsize=(7, 9), sharex=True)
    l = cols["l"]
    for ax, (k, kh, scale, label) in zip(axes, _PANELS, strict=True):
        ax.plot(l, cols[k] * scale, "b-", lw=1.3, label="true")
        if kh is not None:
            ax.plot(l, cols[kh] * scale, "r--", lw=1.0, label="estimate")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    s = result.summary
    axes[0].set_title(f"{result.scenario['name']}: {s.stopped_reason} at l = {s.final_l:.3g} m")
    axes[-1].set_xlabel("insertion length l (m)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
