"""End-to-end test of `needlesim paper` and the linearised-pole analysis."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from needlesim import cli
from needlesim import control as ctl
from needlesim import paper_case as paper
from needlesim.loop.batch import Batch
from needlesim.loop.compose import closed_loop_rates
from needlesim.loop.result import read_trajectory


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
        ta = read_trajectory(paper_out / key / "trajectory.csv")
        tb = read_trajectory(run_dir / "trajectory.csv")
        for col in tb:
            np.testing.assert_array_equal(ta[col], tb[col])


def test_table_shows_summary_numbers(paper_out):
    table = (paper_out / "paper_table.md").read_text()
    for key in paper.CASES:
        s = json.loads((paper_out / key / "summary.json").read_text())
        assert f"{s['final_abs']['x'] * 1e3:.3f}" in table
        assert s["stopped_reason"] in table
    # Each of the three claims carries one verdict, and claims 1 and 2 carry the one the
    # summaries imply: the baseline "should not be acceptable" agrees iff it never
    # settles; the adaptive controller "brings all states near 0" agrees iff it settles.
    # (A word match: "DISAGREES" contains "AGREES".)
    import re

    lines = {n: ln for ln in table.splitlines() for n in "123" if ln.startswith(f"{n}. ")}
    assert set(lines) == {"1", "2", "3"}, table
    verdict = {n: re.findall(r"\b(AGREES|DISAGREES)\b", ln) for n, ln in lines.items()}
    assert all(len(v) == 1 for v in verdict.values()), verdict
    base, adapt = (json.loads((paper_out / k / "summary.json").read_text())
                   for k in ("baseline", "adaptive"))  # fmt: skip
    assert verdict["1"] == ["AGREES" if base["settle_length"] is None else "DISAGREES"]
    assert verdict["2"] == ["DISAGREES" if adapt["settle_length"] is None else "AGREES"]


def test_figures_exist_and_not_blank(paper_out):
    for name in ("fig2_baseline_states.png", "fig3_adaptive_states.png", "fig4_kappa_hat.png"):
        path = paper_out / name
        assert path.stat().st_size > 10_000
        assert _png_pixels_vary(path)


def _close(a, b, tol):
    a, b = paper.sort_poles(a), paper.sort_poles(b)
    return np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) < tol


@pytest.mark.parametrize("pole", [-15.0, -20.0, -25.0, -40.0])
@pytest.mark.parametrize("kn", [4.0, 6.0, 9.0])
def test_state_feedback_pole_formula_matches_jacobian(pole, kn):
    s = paper.load_case(
        "paper_baseline",
        {
            "controller.poles": [pole] * 3,
            "controller.kappa_nominal": kn,
            "measurement.type": "state",
            "observer.type": "none",
        },
    )
    formula = paper.baseline_poles_state_feedback(6.0, kn, ctl.gains_from_poles([pole] * 3))
    # Central differences with h = 1e-7 on rates of size ~1e4 per unit state leave
    # ~1e-6 relative error; a triple root splits by ~cbrt(1e-6) = 1e-2 relative, so
    # compare polynomial coefficients (well conditioned) tightly, and roots loosely.
    J = paper.closed_loop_jacobian(s)
    np.testing.assert_allclose(np.poly(J), np.poly(formula), rtol=1e-6)
    assert _close(np.linalg.eigvals(J), formula, 2e-2)


@pytest.mark.parametrize("eps", [2e-3, 5e-3])
def test_output_feedback_matrix_matches_jacobian(eps):
    s = paper.load_case("paper_baseline", {"observer.eps": eps})
    c = s["controller"]
    M = paper.baseline_output_feedback_matrix(
        6.0, c["kappa_nominal"], ctl.gains_from_poles(c["poles"]), s["observer"]["a"], eps
    )
    J = paper.closed_loop_jacobian(s)
    # Entries reach a3/eps^3 = 1.25e8; central differences at h = 1e-7 are exact to
    # rounding for the linear parts, ~1e-6 relative where sin/asin curve.
    np.testing.assert_allclose(J, M, rtol=1e-5, atol=1e-6 * np.abs(M).max())


def test_wrong_kn_state_feedback_stays_hurwitz():
    # the lead's claim: with r = 1.5 the baseline in state feedback is still stable
    p = paper.baseline_poles_state_feedback(6.0, 4.0, ctl.gains_from_poles([-20.0] * 3))
    assert np.all(p.real < 0)


def test_output_feedback_e_is_driven_by_innovation_only():
    """In output feedback z = W(x_hat, th) = w_hat, so e' = Lambda e + H (y - w1^)
    - e3 cos(b^) sin(g^) th': kappa - th enters e only through the innovation."""
    rng = np.random.default_rng(1)
    s = paper.load_case("paper_adaptive")
    params = ctl.ControlParams(None, None, np.array([s.controller.beta_max]),
                               np.array([s.controller.gamma_max]))  # fmt: skip
    b = Batch.from_scenarios([s])
    checked = 0
    for _ in range(100):
        p = np.array([[rng.normal() * 3e-3, rng.normal() * 0.1, rng.normal() * 0.4]])
        q = np.zeros((1, 6))
        q[0, [0, 4, 5]] = p[0]
        th = np.array([rng.uniform(3.0, 7.0)])
        w = ctl.W(p, 6.0) + rng.normal(size=(1, 3)) * np.array([1e-4, 0.01, 0.1])
        ph = ctl.W_inverse(w, th, params)
        if not np.allclose(ctl.W(ph, th), w, rtol=0, atol=1e-12):
            continue  # inverse map saturated: the identity holds only unsaturated
        zeta = w + rng.normal(size=(1, 3)) * 1e-3
        d = closed_loop_rates(s, np.concatenate([q[0], w[0], th, zeta[0]]))
        dw, dth, dzeta = d[6:9], d[9], d[10:13]
        e = (w - zeta)[0]
        innov = q[0, 0] - w[0, 0]
        H = ctl.HighGainObserver(b.col("observer.a"), b.col("observer.eps")).H[0]
        pred = b.params.lam[0] * e + H * innov
        pred[2] -= np.cos(ph[0, 1]) * np.sin(ph[0, 2]) * dth
        np.testing.assert_allclose(dw - dzeta, pred, rtol=1e-12, atol=1e-12)
        checked += 1
    assert checked > 50


def test_state_feedback_wrong_kn_is_exactly_linear_in_w():
    """w3' = r v + kappa^2 (1/r - 1) w2 with v = -k1 w1 - k2 w2 - k3 w3 / r, exactly
    (off the singular-set guard), w = W(p, kappa): the characteristic polynomial of
    baseline_poles_state_feedback holds globally there, not only at p = 0."""
    rng = np.random.default_rng(2)
    s = paper.load_case("paper_baseline", {"measurement.type": "state", "observer.type": "none"})
    b = Batch.from_scenarios([s])
    k1, k2, k3 = b.params.gains[0]
    kappa, kn = 6.0, 4.0
    r = kappa / kn
    for _ in range(100):
        x, be, g = rng.normal() * 3e-3, rng.normal() * 0.2, rng.normal() * 0.5
        if abs(np.cos(be) * np.cos(g)) <= b.params.c_min[0]:
            continue
        q = np.zeros((1, 6))
        q[0, [0, 4, 5]] = x, be, g
        d = closed_loop_rates(s, q[0])  # (no observer, th held at kappa_nominal = kn)
        db, dg = d[4], d[5]
        w3dot = kappa * (-np.sin(be) * np.sin(g) * db + np.cos(be) * np.cos(g) * dg)
        w1, w2, w3 = x, np.sin(be), kappa * np.cos(be) * np.sin(g)
        pred = r * (-k1 * w1 - k2 * w2 - k3 * w3 / r) + kappa**2 * (1 / r - 1) * w2
        assert abs(w3dot - pred) <= 1e-9 * (1 + abs(pred))
