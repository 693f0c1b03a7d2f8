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
    planar = bool(result.plans) and result.planar_problem is not None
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
    paths, executed = plane_paths(result)
    draw_plane(ax, result.planar_problem, paths, executed)
    ax.set_title(f"insertion plane: {len(result.plans)} plan(s) followed")


def plane_paths(result) -> tuple[list, list]:
    """What a planar run's plane shows: its first plan and first replan [(label, (M, 2)
    y, z)], and its executed path."""
    import numpy as np

    plans = result.plans
    paths = [("plan", plans[0].plan.path)] if plans else []
    paths += [(f"replan at {l * 1e3:.0f} mm", p.path) for l, p in plans[1:2]]
    executed = []
    if result.columns is not None:
        executed = [("executed", np.column_stack([result["y"], result["z"]]))]
    return paths, executed


def draw_plane(ax, problem, paths, executed=()) -> None:
    """The insertion plane on ``ax`` (y right, z down as the needle goes in, mm):
    workspace, obstacles (with the margin dashed), start, target and its tolerance,
    planned paths [(label, (M, >=2) y, z)] and executed paths [(label, (M, 2))]."""
    import math

    import matplotlib
    import numpy as np
    from matplotlib.patches import Circle as Disc
    from matplotlib.patches import Rectangle

    from .planning.problem import Circle

    mm = 1e3
    lo, hi = np.asarray(problem.workspace_min), np.asarray(problem.workspace_max)
    ax.add_patch(Rectangle(lo * mm, *(hi - lo) * mm, fill=False, color="0.5", lw=1))
    for o in problem.obstacles:
        if isinstance(o, Circle):
            ax.add_patch(Disc(np.asarray(o.center) * mm, o.radius * mm, color="0.35"))
            ax.add_patch(Disc(np.asarray(o.center) * mm, (o.radius + problem.margin) * mm,
                              fill=False, ls="--", color="0.6"))  # fmt: skip
        else:
            a, b = np.asarray(o.min), np.asarray(o.max)
            ax.add_patch(Rectangle(a * mm, *(b - a) * mm, color="0.35"))
            grown = (b - a + 2 * problem.margin) * mm
            ax.add_patch(Rectangle((a - problem.margin) * mm, *grown, fill=False, ls="--",
                                   color="0.6"))  # fmt: skip
    ty, tz = problem.target
    ax.add_patch(Disc((ty * mm, tz * mm), problem.tolerance * mm, color="tab:green",
                      alpha=0.5))  # fmt: skip
    ax.plot([ty * mm], [tz * mm], "+", color="tab:green", ms=10, label="target")
    sy, sz, sh = problem.start
    ax.plot([sy * mm], [sz * mm], "o", color="tab:blue", label="start")
    ax.arrow(sy * mm, sz * mm, 8 * math.sin(sh), 8 * math.cos(sh), head_width=2,
             color="tab:blue")  # fmt: skip
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (label, pts) in enumerate(paths):
        pts = np.asarray(pts, float)
        if len(pts):
            ax.plot(pts[:, 0] * mm, pts[:, 1] * mm, "--", lw=1.2, color=colors[(j + 1) % 10],
                    label=label)  # fmt: skip
    for j, (label, pts) in enumerate(executed):
        pts = np.asarray(pts, float)
        color = "tab:red" if len(executed) == 1 else colors[(j + 1) % 10]
        if len(pts):
            ax.plot(pts[:, 0] * mm, pts[:, 1] * mm, "-", lw=1.8, color=color, label=label)
    ax.set_xlim(lo[0] * mm, hi[0] * mm)
    ax.set_ylim(hi[1] * mm, lo[1] * mm)  # depth downward
    ax.set_aspect("equal")
    ax.set_xlabel("y (mm)")
    ax.set_ylabel("z, depth (mm)")
    ax.legend(loc="lower left", fontsize=8)
