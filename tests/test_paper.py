"""End-to-end test of `needlesim paper` and the linearised-pole analysis."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from needlesim import cli, paper, results, sim
from needlesim import control as ctl


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert cli.main(["paper", "--out", str(out)]) == 0
    return out


def _png_pixels_vary(path) -> bool:
    """True if a PNG file decodes to more than one distinct byte value (not blank)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat = 8, b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if kind == b"IDAT":
            idat += data[pos + 8 : pos + 8 + n]
        pos += 12 + n
    raw = zlib.decompress(idat)
    return len(set(raw[1000:])) > 10


def test_paper_numbers_equal_run(paper_out, tmp_path):
    for key, name in paper.CASES.items():
        run_dir = tmp_path / key
        assert cli.main(["run", name, "--out", str(run_dir)]) == 0
        a = json.loads((paper_out / key / "summary.json").read_text())
        b = json.loads((run_dir / "summary.json").read_text())
        assert a == b  # same code path: bit-identical floats
        ta = results.read_trajectory(paper_out / key / "trajectory.csv")
        tb = results.read_trajectory(run_dir / "trajectory.csv")
        for col in tb:
            np.testing.assert_array_equal(ta[col], tb[col])


def test_table_shows_summary_numbers(paper_out):
    table = (paper_out / "paper_table.md").read_text()
    for key in paper.CASES:
        s = json.loads((paper_out / key / "summary.json").read_text())
        assert f"{s['final_abs']['x'] * 1e3:.3f}" in table
        assert s["stopped_reason"] in table
    assert table.count("AGREES") + table.count("DISAGREES") >= 3


def test_figures_exist_and_not_blank(paper_out):
    for name in ("fig2_baseline_states.png", "fig3_adaptive_states.png", "fig4_kappa_hat.png"):
        path = paper_out / name
        assert path.stat().st_size > 10_000
        assert _png_pixels_vary(path)


def _close(a, b, tol):
    a, b = paper._sort(a), paper._sort(b)
    return np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) < tol


@pytest.mark.parametrize("pole", [-15.0, -20.0, -25.0, -40.0])
@pytest.mark.parametrize("kn", [4.0, 6.0, 9.0])
def test_state_feedback_pole_formula_matches_jacobian(pole, kn):
    s = paper.load_case(
        "paper_baseline",
        [
            f"controller.poles=[{pole},{pole},{pole}]",
            f"controller.kappa_nominal={kn}",
            "measurement.type=state",
            "observer.type=none",
        ],
    )
    b = sim.Batch.from_scenarios([s])
    formula = paper.baseline_poles_state_feedback(6.0, kn, ctl.gains_from_poles([pole] * 3))
    # Central differences with h = 1e-7 on rates of size ~1e4 per unit state leave
    # ~1e-6 relative error; a triple root splits by ~cbrt(1e-6) = 1e-2 relative, so
    # compare polynomial coefficients (well conditioned) tightly, and roots loosely.
    J = paper.closed_loop_jacobian(b)
    np.testing.assert_allclose(np.poly(J), np.poly(formula), rtol=1e-6)
    assert _close(np.linalg.eigvals(J), formula, 2e-2)


@pytest.mark.parametrize("eps", [2e-3, 5e-3])
def test_output_feedback_matrix_matches_jacobian(eps):
    s = paper.load_case("paper_baseline", [f"observer.eps={eps}"])
    b = sim.Batch.from_scenarios([s])
    c = s["controller"]
    M = paper.baseline_output_feedback_matrix(
        6.0, c["kappa_nominal"], ctl.gains_from_poles(c["poles"]), s["observer"]["a"], eps
    )
    J = paper.closed_loop_jacobian(b)
    # Entries reach a3/eps^3 = 1.25e8; central differences at h = 1e-7 are exact to
    # rounding for the linear parts, ~1e-6 relative where sin/asin curve.
    np.testing.assert_allclose(J, M, rtol=1e-5, atol=1e-6 * np.abs(M).max())


def test_wrong_kn_state_feedback_stays_hurwitz():
    # the lead's claim: with r = 1.5 the baseline in state feedback is still stable
    p = paper.baseline_poles_state_feedback(6.0, 4.0, ctl.gains_from_poles([-20.0] * 3))
    assert np.all(p.real < 0)
