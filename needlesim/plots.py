"""Figures without pyplot, saved whole or not at all; the standard figure of a run.

needlesim draws on :class:`matplotlib.figure.Figure` objects of its own: it never calls
``matplotlib.use`` (which would switch a notebook user's backend) and never registers a
figure with pyplot (a script's ``plt.show()`` does not show them; a notebook displays a
returned one). :func:`save` writes a PNG beside its target and renames it over it, so a
kill or a full disk leaves the old file or the new one (and a planted symlink is
replaced, not followed).
"""

from __future__ import annotations

from pathlib import Path

_PANELS = (
    ("x", "x_hat", 1e3, "x (mm)"),
    ("beta", "beta_hat", 1.0, "beta (rad)"),
    ("gamma", "gamma_hat", 1.0, "gamma (rad)"),
    ("kappa", "kappa_hat", 1.0, "kappa (1/m)"),
    ("u", None, 1.0, "u (rad/m)"),
)


class Figures:
    """The few pyplot names the plots use, on figures pyplot does not know."""

    def __init__(self):
        import matplotlib
        from matplotlib.patches import Circle, Rectangle

        self.rcParams, self.Circle, self.Rectangle = matplotlib.rcParams, Circle, Rectangle

    @staticmethod
    def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, **kw):
        from matplotlib.figure import Figure

        fig = Figure(figsize=figsize, layout=layout)
        return fig, fig.subplots(nrows, ncols, **kw)

    @staticmethod
    def close(fig) -> None:
        """Nothing to close: pyplot holds no reference to these figures."""


def figures() -> Figures:
    return Figures()


def save(fig, path: str | Path, dpi: int = 110) -> Path:
    """``fig`` as a PNG at ``path``, atomically (see the module's docstring)."""
    from ._io import atomic_open

    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return Path(path)


def run_figure(result, path: str | Path | None = None):
    """x, beta, gamma and kappa (true solid, estimate dashed) and u against l; a planar
    run has the insertion plane beside them (its plans dashed, the executed path)."""
    from matplotlib.figure import Figure

    cols = result.columns
    if cols is None:
        raise ValueError("Result.plot needs the trajectory (simulate with record=True)")
    planar = bool(result.plans)
    fig = Figure(figsize=(12 if planar else 7, 9))
    grid = fig.add_gridspec(len(_PANELS), 2 if planar else 1,
                            width_ratios=[1.4, 1] if planar else None)  # fmt: skip
    axes = [fig.add_subplot(grid[0, 0])]
    axes += [fig.add_subplot(grid[i, 0], sharex=axes[0]) for i in range(1, len(_PANELS))]
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    if planar:
        _plane_panel(fig.add_subplot(grid[:, 1]), result)
    l = cols["l"]
    for ax, (k, kh, scale, label) in zip(axes, _PANELS, strict=True):
        ax.plot(l, cols[k] * scale, "b-", lw=1.3, label="true")
        if kh is not None:
            ax.plot(l, cols[kh] * scale, "r--", lw=1.0, label="estimate")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    s = result.summary
    sc = result.scenario
    axes[0].set_title(f"{sc['name']} (seed {sc['seed']}, {sc.digest}): {s.stopped_reason} at "
                      f"l = {s.final_l:.3g} m")  # fmt: skip
    axes[-1].set_xlabel("insertion length l (m)")
    fig.tight_layout()
    if path is not None:
        save(fig, path)
    return fig


def _plane_panel(ax, result) -> None:
    """The insertion plane as plane.png draws it: obstacles, target, the first plan and
    replan, and the executed path."""
    from .api import planar_problem
    from .planning.report import draw_plane, plane_paths

    paths, executed = plane_paths(result)
    draw_plane(ax, planar_problem(result.scenario), paths, executed)
    ax.set_title(f"insertion plane: {len(result.plans)} plan(s) followed")
