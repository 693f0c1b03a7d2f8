"""The batch engine: run i of a batch equals run i alone; the noise stream; engines agree."""

from __future__ import annotations

import numpy as np
import pytest

from needlesim import noise, scenario, sim

SCEN = scenario.bundled_dir()


def _scen(name="paper_adaptive", **over):
    sets = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return scenario.load(SCEN / f"{name}.toml", sets)


def _varied(name, mode, n, length, noisy):
    """n scenarios that differ in every number a batch may vary."""
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        over = dict(
            measurement__mode=mode,
            insertion__length=length,
            needle__kappa=float(rng.uniform(4, 8)),
            controller__kappa_nominal=float(rng.uniform(3, 7)),
            initial__x=float(rng.uniform(-2e-3, 2e-3)),
            initial__beta=float(rng.uniform(-0.3, 0.3)),
            initial__gamma=float(rng.uniform(-1, 1)),
            observer__eps=float(rng.uniform(0.004, 0.008)),
            seed=int(rng.integers(0, 2**62)),
        )
        if noisy:
            over["measurement__noise"] = float(rng.uniform(0, 2e-6)) if i else 0.0
        s = _scen(name, **over)
        s["controller"]["poles"] = [float(-rng.uniform(15, 35))] * 3
        out.append(s)
    return out


def _assert_same(a: sim.RunResult, i: int, b: sim.RunResult, j: int, rtol: float, atol: float):
    ca, cb = a.run_columns(i), b.run_columns(j)
    assert ca.keys() == cb.keys()
    for k in ca:
        np.testing.assert_allclose(ca[k], cb[k], rtol=rtol, atol=atol, err_msg=k)
    for k in a.summary:
        np.testing.assert_allclose(
            a.summary[k][i], b.summary[k][j], rtol=rtol, atol=atol, err_msg=k
        )
    assert a.stopped_reason[i] == b.stopped_reason[j]


CASES = [
    ("paper_adaptive", "sampled", True),
    ("paper_baseline", "sampled", True),
    ("paper_adaptive", "continuous", False),
    ("paper_baseline", "continuous", False),
]


@pytest.mark.parametrize(("name", "mode", "noisy"), CASES)
def test_kernel_batch_run_equals_single_run_bitwise(name, mode, noisy):
    # The kernel computes each run with the same scalar code from its own inputs,
    # so equality is exact (no tolerance).
    scens = _varied(name, mode, 6, 0.05, noisy)
    batch = sim.simulate(sim.Batch.from_scenarios(scens), engine="kernel")
    for i, s in enumerate(scens):
        alone = sim.simulate(sim.Batch.from_scenarios([s]), engine="kernel")
        _assert_same(batch, i, alone, 0, rtol=0, atol=0)


@pytest.mark.parametrize(("name", "mode", "noisy"), CASES)
def test_numpy_batch_run_equals_single_run(name, mode, noisy):
    # The numpy engine is vectorised over runs; numpy's SIMD transcendentals may take
    # a different code path for a length-1 array than for a longer one, so allow
    # 1e-12 (relative and absolute; the states are O(1), u is O(1e3) rad/m).
    scens = _varied(name, mode, 4, 0.02, noisy)
    batch = sim.simulate(sim.Batch.from_scenarios(scens), engine="numpy")
    for i in (0, 3):
        alone = sim.simulate(sim.Batch.from_scenarios([scens[i]]), engine="numpy")
        _assert_same(batch, i, alone, 0, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("name", "mode", "noisy"), CASES)
def test_kernel_agrees_with_numpy_engine(name, mode, noisy):
    # Same equations, different rounding (libm vs numpy SIMD, summation order). The
    # closed loop with a high-gain observer amplifies rounding, but over 0.02 m it
    # stays far below 1e-9: measured ~1e-13 on states; u carries 1/eps^3 ~ 1e7 gains.
    scens = _varied(name, mode, 3, 0.02, noisy)
    b = sim.Batch.from_scenarios(scens)
    k, n = sim.simulate(b, engine="kernel"), sim.simulate(b, engine="numpy")
    for i in range(len(scens)):
        _assert_same(k, i, n, i, rtol=1e-9, atol=1e-9)


def test_paper_case_unchanged_settle_and_estimate():
    # Reference values of the numpy engine before the kernel existed, on the paper case
    # with the parameters the scenario had then: settled 0.2312 m, kappa_hat 3.85545982.
    old = dict(
        controller__poles="[-25,-25,-25]",
        observer__eps=0.005,
        controller__gamma_max=1.3,
        controller__adaptation_gain=100.0,
        insertion__length=0.3,
    )
    r = sim.simulate(sim.Batch.from_scenarios([_scen(**old)]))
    assert r.summary["settle_length"][0] == pytest.approx(0.2312, abs=1e-12)
    assert r.summary["final_kappa_hat"][0] == pytest.approx(3.85545982, abs=5e-9)


def test_record_subset_and_streaming():
    scens = _varied("paper_adaptive", "sampled", 5, 0.03, True)
    b = sim.Batch.from_scenarios(scens)
    full = sim.simulate(b)
    none = sim.simulate(b, record=[])
    assert all(v.shape == (0, b.steps + 1) for v in none.columns.values())
    for k in full.summary:
        np.testing.assert_array_equal(full.summary[k], none.summary[k])
    got = []
    part = sim.simulate(b, record=[3, 1], on_rows=lambda a, z, c: got.append((a, z, c)), chunk=40)
    _assert_same(full, 3, part, 3, rtol=0, atol=0)
    assert got[0][0] == 0 and got[-1][1] == b.steps + 1
    assert all(g[1] == h[0] for g, h in zip(got, got[1:], strict=False))
    streamed = np.concatenate([c["x"] for _, _, c in got])
    np.testing.assert_array_equal(streamed, full.run_columns(3)["x"])


def test_custom_environment_uses_numpy_engine():
    class Layered(sim.Environment):
        extra_columns = ("layer",)

        def observe(self, step, R, p, active):
            return {"layer": np.zeros(len(active))}, []

    s = _scen(measurement__mode="sampled", insertion__length=0.02)
    b = sim.Batch.from_scenarios([s])
    r = sim.simulate(b, env=Layered(b.kappa))
    assert "layer" in r.columns
    with pytest.raises(ValueError):
        sim.simulate(b, env=Layered(b.kappa), engine="kernel")


# ----------------------------------------------------------------- noise stream


def test_philox_known_answers():
    # Random123 kat_vectors for philox4x32-10.
    cases = [
        ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
        ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
        (
            (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
            (0xA4093822, 0x299F31D0),
            (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1),
        ),
    ]
    for ctr, key, want in cases:
        assert tuple(int(v) for v in noise.philox4x32(*ctr, *key)) == want


def test_noise_same_stream_whatever_the_batch_or_block():
    seeds = np.array([0, 1, 12345, 2**40 + 3, 2**62 + 11])
    for gen in (
        lambda s, a, b: noise.standard_normal(s, np.arange(a, b, dtype=np.uint64)),
        noise.standard_normal_compiled,
    ):
        full = gen(seeds, 0, 300)
        # one run alone, any split of the draws into blocks, any order of runs
        for i, s in enumerate(seeds):
            alone = np.concatenate(
                [gen([s], a, b)[0] for a, b in ((0, 7), (7, 8), (8, 150), (150, 300))]
            )
            np.testing.assert_array_equal(alone, full[i])
        np.testing.assert_array_equal(gen(seeds[::-1], 0, 300)[::-1], full)
    # NoiseStream (the compiled generator) with different block sizes and batches
    sig = np.array([1.0, 2.0, 0.0, 0.5, 3.0])
    a = noise.NoiseStream(seeds, sig, block=13)
    b = noise.NoiseStream(seeds[[4, 1]], sig[[4, 1]], block=256)
    for d in range(0, 300, 17):
        np.testing.assert_array_equal(a.at(d), full[:, d] * sig)
        np.testing.assert_array_equal(b.at(d), full[[4, 1], d] * sig[[4, 1]])
    assert not a.at(5)[2]  # sigma 0 gives exact zero


def test_compiled_noise_is_the_numpy_reference():
    # Integer words: identical (Random123 known answers again, compiled).
    want = (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)
    ctr = (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344, 0xA4093822, 0x299F31D0)
    assert tuple(int(v) for v in noise.philox_words_nb(*ctr)) == want
    # Normals: numpy's SIMD log/cos and libm's may differ in the last bit or two, so
    # allow 1e-15 absolute on values of magnitude < 6 (a few ulp).
    seeds = np.array([0, 7, 2**62 + 11])
    ref = noise.standard_normal(seeds, np.arange(3, 5000, dtype=np.uint64))
    np.testing.assert_allclose(noise.standard_normal_compiled(seeds, 3, 5000), ref, rtol=0,
                               atol=1e-15)  # fmt: skip


def test_noise_is_standard_normal():
    z = noise.standard_normal(np.arange(20), np.arange(10_000, dtype=np.uint64)).ravel()
    # 2e5 samples: the standard error of the mean is 2.2e-3 and of the variance 3.2e-3;
    # 5 standard errors make a false failure ~1e-6 likely.
    assert abs(z.mean()) < 5 * 2.3e-3
    assert abs(z.var() - 1.0) < 5 * 3.2e-3
    assert abs(np.mean(np.abs(z) > 1.96) - 0.05) < 5 * 4.9e-4
    # different seeds are uncorrelated
    c = np.corrcoef(noise.standard_normal([1, 2], np.arange(50_000, dtype=np.uint64)))[0, 1]
    assert abs(c) < 5 / np.sqrt(50_000)


def test_noise_enters_the_loop_per_seed():
    # Same seed in two positions of a batch: same trajectory; another seed: not.
    s = _scen(measurement__mode="sampled", insertion__length=0.02, measurement__noise=1e-6)
    s2 = _scen(measurement__mode="sampled", insertion__length=0.02, measurement__noise=1e-6, seed=5)
    r = sim.simulate(sim.Batch.from_scenarios([s, s2, s]))
    np.testing.assert_array_equal(r.run_columns(0)["u"], r.run_columns(2)["u"])
    assert np.abs(r.run_columns(0)["u"] - r.run_columns(1)["u"]).max() > 0


def test_kernel_threads_give_the_same_numbers():
    scens = _varied("paper_adaptive", "sampled", 8, 0.02, True)
    b = sim.Batch.from_scenarios(scens)
    one, two = sim.simulate(b, engine="kernel"), sim.simulate(b, engine="kernel", threads=2)
    for i in range(len(scens)):
        _assert_same(one, i, two, i, rtol=0, atol=0)


class _StopRunZeroAt(sim.Environment):
    """Homogeneous tissue that raises an event for run 0 at one step (numpy engine)."""

    def __init__(self, kappa, step):
        super().__init__(kappa)
        self.step = step

    def observe(self, step, quat, p, active):
        return {}, ([(0, "test_stop")] if step == self.step else [])


def test_a_stopped_run_keeps_its_state_whatever_batch_it_is_in():
    scens = _varied("paper_adaptive", "sampled", 3, 0.1, True)
    alone = sim.simulate(
        sim.Batch.from_scenarios(scens[:1]),
        _StopRunZeroAt(np.array([scens[0]["needle"]["kappa"]]), 300),
    )
    b = sim.Batch.from_scenarios(scens)
    batch = sim.simulate(b, _StopRunZeroAt(b.kappa, 300))
    assert alone.stopped_reason[0] == batch.stopped_reason[0] == "test_stop"
    assert alone.stop_index[0] == batch.stop_index[0] == 300
    _assert_same(alone, 0, batch, 0, rtol=0, atol=0)  # summaries included: bit-identical
    # The frozen estimate is the one in the stop row.
    assert alone.summary["final_kappa_hat"][0] == alone.run_columns(0)["kappa_hat"][-1]


def test_settle_and_saturated_lengths_match_an_independent_count():
    s = _scen(measurement__mode="sampled", controller__u_max=40.0, insertion__length=0.4)
    r = sim.simulate(sim.Batch.from_scenarios([s]))
    c = r.run_columns(0)
    # Saturated length: the steps taken with |u| = u_max, each as long as the next step.
    steps = np.diff(c["l"])
    sat = np.abs(c["u"][:-1]) >= 40.0 * (1 - 1e-9)
    assert sat.any()
    assert r.summary["saturated_length"][0] == pytest.approx(steps[sat].sum(), rel=1e-12)
    # Settle length: the row after the last one outside the tolerance, if the tolerance
    # then holds for at least summary.settle_hold to the end.
    bad = (np.abs(c["x"]) > s["summary"]["settle_x_tol"]) | (
        np.maximum(np.abs(c["beta"]), np.abs(c["gamma"])) > s["summary"]["settle_angle_tol"]
    )
    last_bad = np.flatnonzero(bad).max()
    expected = c["l"][last_bad + 1] if last_bad + 1 < len(c["l"]) else np.nan
    if c["l"][-1] - expected < s["summary"]["settle_hold"]:
        expected = np.nan
    np.testing.assert_equal(r.summary["settle_length"][0], expected)
    assert np.isfinite(expected)
    # A hold longer than what is left after that point makes the same run "never settled".
    s2 = _scen(
        measurement__mode="sampled",
        controller__u_max=40.0,
        insertion__length=0.4,
        summary__settle_hold=float(c["l"][-1] - expected + 1e-3),
    )
    r2 = sim.simulate(sim.Batch.from_scenarios([s2]))
    assert np.isnan(r2.summary["settle_length"][0])


@pytest.mark.parametrize("engine, step", [("kernel", 1e-7), ("numpy", 1e-5)])
def test_ctrl_c_in_stop_mode_ends_every_run_on_a_finished_row(engine, step):
    import os
    import signal
    import threading

    # Long enough (seconds) that the signal, sent from another thread after 0.5 s,
    # lands mid-run; record=[] keeps memory small. The kernel only sees it between
    # segments, the numpy engine between steps.
    scens = _varied("paper_adaptive", "continuous", 2, 0.3, False)
    for s in scens:
        s["measurement"]["step"] = step
    b = sim.Batch.from_scenarios(scens)
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        r = sim.simulate(b, record=[], engine=engine, interrupt="stop")
    finally:
        timer.cancel()
    assert r.stopped_reason == ["interrupted", "interrupted"], r.stopped_reason
    k = int(r.stop_index[0])
    assert 0 < k < b.steps and (r.stop_index == k).all()
    assert r.summary["final_l"][0] == pytest.approx(k * step, rel=1e-12)
    # The summary is exactly that of the same runs inserted only that far.
    for s in scens:
        s["insertion"]["length"] = float(r.summary["final_l"][0])
    short = sim.simulate(sim.Batch.from_scenarios(scens), record=[], engine=engine)
    assert short.stop_index[0] == k
    for key in ("max_abs", "final_abs", "final_kappa_hat", "saturated_length", "final_l"):
        np.testing.assert_array_equal(r.summary[key], short.summary[key], err_msg=key)
