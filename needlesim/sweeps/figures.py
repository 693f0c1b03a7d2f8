"""A finished sweep's plots (matplotlib, imported only here)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import scenario as scn
from ..plots import save


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _save(plt, fig, path: Path, bottom: float = 0.17) -> Path:
    """A sweep plot to ``path`` (90 dpi), then closed. Fixed margins that fit the labels
    of these small figures: ``tight_layout`` drew each figure once more to measure them
    (~40 % of the plotting time)."""
    fig.subplots_adjust(left=0.15, right=0.96, bottom=bottom, top=0.9)
    save(fig, path, dpi=90)
    plt.close(fig)
    return path


def plot(table, spec, folder: Path) -> list[Path]:
    """Histograms of settle length, kappa_hat error, final |x|; settle length vs each key."""
    from ..plots import figures

    plt = figures()

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, label in (
        ("settle_length", "settle length (m)"),
        ("kappa_hat_error", "final kappa_hat - kappa (1/m)"),
        ("final_abs_x", "final |x| (m)"),
    ):
        x = np.asarray(table[key], float)
        x = x[np.isfinite(x)]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        nb = min(50, max(5, int(np.sqrt(x.size))))
        pos = x[x > 0]
        if key == "final_abs_x" and pos.size and pos.max() > 100 * pos.min():
            # log bins: with outliers a linear histogram is one bar
            ax.hist(pos, bins=np.geomspace(pos.min(), pos.max(), nb + 1))
            ax.set_xscale("log")
        elif x.size:
            ax.hist(x, bins=nb)
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.set_title(f"{key}: {x.size} of {table['run'].size} runs finite")
        paths.append(_save(plt, fig, folder / f"hist_{key}.png"))
    if "kappa" in table and "final_kappa_hat" in table:  # the estimate against the truth
        k, kh = np.asarray(table["kappa"], float), np.asarray(table["final_kappa_hat"], float)
        fig, ax = plt.subplots(figsize=(5, 3.8))
        ax.plot(k, kh, ".", ms=3, label="runs")
        lim = [np.nanmin([k.min(), np.nanmin(kh)]), np.nanmax([k.max(), np.nanmax(kh)])]
        ax.plot(lim, lim, "k--", lw=0.8, label=r"$\hat\kappa = \kappa$")
        ax.set_xlabel(r"true $\kappa$ (1/m)")
        ax.set_ylabel(r"final $\hat\kappa$ (1/m)")
        ax.legend(fontsize=7)
        paths.append(_save(plt, fig, folder / "kappa_hat_vs_kappa.png"))
    settle = np.asarray(table["settle_length"], float)
    for v in spec.varies:
        col = table[v.key]
        if col.dtype == object:  # strings or lists: one position per distinct value
            labels = sorted(set(col.tolist()))
            xs = np.array([labels.index(c) for c in col], float)
        else:
            labels, xs = None, np.asarray(col, float)
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ok = np.isfinite(settle)
        ax.plot(xs[ok], settle[ok], ".", ms=3, label="settled")
        if (~ok).any():
            top = np.nanmax(settle) if ok.any() else 1.0
            ax.plot(xs[~ok], np.full((~ok).sum(), top * 1.05), "x", ms=3, color="C3",
                    label="never settled")  # fmt: skip
            ax.legend(fontsize=7)
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, fontsize=7, rotation=20)
        unit = scn.field_spec(v.field).unit  # (v.key may carry an index: poles[1])
        ax.set_xlabel(f"{v.key} ({unit})" if unit else v.key)
        ax.set_ylabel("settle length (m)")
        paths.append(
            _save(
                plt,
                fig,
                folder / f"settle_vs_{_safe(v.key)}.png",
                bottom=0.17 if labels is None else 0.3,
            )
        )  # (rotated labels)
    return paths


def plot_somewhere(table, spec, folder: Path, pool) -> None:
    """:func:`plot` in a pool worker whose warm-up imported matplotlib (a forked one:
    see :func:`run_sweep`), while every chunk is done and the workers are idle: this
    process is spared matplotlib's import, ~0.35 s of a sweep's serial end. Here
    otherwise, or if the pool broke."""
    from concurrent.futures.process import BrokenProcessPool

    if pool is not None and pool.plots:
        try:
            pool.submit(plot, table, spec, folder.absolute()).result()
            return
        except BrokenProcessPool:
            pass
    plot(table, spec, folder)
