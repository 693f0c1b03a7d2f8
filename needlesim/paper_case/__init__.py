"""The paper's simulation case (Motaharifar et al., ACC 2012): figures, table, analysis.

Returns data and writes files; never prints (``needlesim paper``, needlesim/cli/paper.py, does).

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

from .._io import write_atomic
from .analysis import (
    analysis_markdown,
    baseline_output_feedback_matrix,
    baseline_poles_output_feedback,
    baseline_poles_state_feedback,
    closed_loop_jacobian,
    linear_analysis,
    max_w3_demand,
    numerical_poles,
    sort_poles,
)
from .cases import CASES, load_case
from .figures import kappa_figure, overlay_figure, states_figure, write_figures
from .sweep import SWEEP_EPS, SWEEP_GAMMA, SWEEP_POLES, classify, sweep, sweep_markdown
from .table import claims, kappa_hat_converged, paper_table

__all__ = [
    "CASES",
    "SWEEP_EPS",
    "SWEEP_GAMMA",
    "SWEEP_POLES",
    "analysis_markdown",
    "baseline_output_feedback_matrix",
    "baseline_poles_output_feedback",
    "baseline_poles_state_feedback",
    "claims",
    "classify",
    "closed_loop_jacobian",
    "kappa_figure",
    "kappa_hat_converged",
    "linear_analysis",
    "load_case",
    "max_w3_demand",
    "numerical_poles",
    "sort_poles",
    "overlay_figure",
    "paper_table",
    "run_case",
    "states_figure",
    "sweep",
    "sweep_markdown",
    "write_figures",
    "write_outputs",
]


def run_case(out: Path, sinks=None, warn=None, do_sweep: bool = False) -> dict:
    """Both controllers of the paper's case into out/<case> (as ``needlesim run``
    writes them; ``sinks``: Rerun flags, None records nothing), then the figures and
    tables (:func:`write_outputs`). Returns {"results": {case: Result}, "summaries":
    {case: summary dict}, "paths": {what: Path}}."""
    from .._io import make_folder
    from ..runner import run
    from ..scenario import load_named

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
