"""The one closed loop: both drivers, batches, streaming, stops and the noise stream."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

import needlesim
from needlesim import noise
from needlesim.loop.environment import Homogeneous, Query


def _scen(name="paper_adaptive", **over):
    return needlesim.load(name, over)


def _varied(name, mode, n, length, noisy):
    """n scenarios that differ in every number a batch may vary."""
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        over = {
            "measurement.mode": mode,
            "insertion.length": length,
            "needle.kappa": float(rng.uniform(4, 8)),
            "controller.kappa_nominal": float(rng.uniform(3, 7)),
            "initial.x": float(rng.uniform(-2e-3, 2e-3)),
            "initial.beta": float(rng.uniform(-0.3, 0.3)),
            "initial.gamma": float(rng.uniform(-1, 1)),
            "observer.eps": float(rng.uniform(0.004, 0.008)),
            "controller.poles": [float(-rng.uniform(15, 35))] * 3,
            "seed": int(rng.integers(0, 2**62)),
        }
        if noisy:
            over["measurement.noise"] = float(rng.uniform(0, 2e-6)) if i else 0.0
        out.append(needlesim.load(name, over))
    return out


def assert_same(a: needlesim.Result, b: needlesim.Result, rtol=0.0, atol=0.0):
    """Columns and summary equal (exactly, by default)."""
    assert a.columns.keys() == b.columns.keys()
    for k in a.columns:
        np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=atol, err_msg=k)
    da, db = a.summary.to_dict(), b.summary.to_dict()
    assert da.keys() == db.keys()
    for k in da:
        va, vb = da[k], db[k]
        if isinstance(va, dict):  # max_abs, final_abs, rms: floats by state
            assert va.keys() == vb.keys(), k
            for j in va:
                if va[j] is None or vb[j] is None:  # (NaN: a run that turned non-finite)
                    assert va[j] is vb[j] is None, (k, j)
                else:
                    np.testing.assert_allclose(va[j], vb[j], rtol=rtol, atol=atol, err_msg=k)
        elif isinstance(va, float):
            np.testing.assert_allclose(va, vb, rtol=rtol, atol=atol, err_msg=k)
        else:  # strings, flags, events, None: equal whatever the tolerance
            assert va == vb, k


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
    batch = needlesim.simulate(scens, engine="kernel")
    for s, r in zip(scens, batch, strict=True):
        assert_same(r, needlesim.simulate(s, engine="kernel"))


def test_rodas4_batch_run_equals_single_run_bitwise():
    # The same for the stiff integrator, whose runs in a batch take different steps
    # (each its own Jacobian, factorisation and step sizes).
    scens = [s.replace(measurement={"integrator": "rodas4"})
             for s in _varied("paper_adaptive", "continuous", 4, 0.05, False)]  # fmt: skip
    batch = needlesim.simulate(scens, engine="kernel")
    for s, r in zip(scens, batch, strict=True):
        assert_same(r, needlesim.simulate(s, engine="kernel"))


@pytest.mark.parametrize(("name", "noisy"), [("paper_adaptive", True), ("paper_baseline", True)])
def test_the_two_drivers_give_bit_identical_runs(name, noisy):
    # Both drivers call the same compiled equations (needlesim.core) in the same order,
    # so a sampled run is the same to the last bit on either (no tolerance). The
    # per-step driver is the one that runs scenes, the EKF and latency.
    scens = _varied(name, "sampled", 3, 0.03, noisy)
    kern = needlesim.simulate(scens, engine="kernel")
    steps = needlesim.simulate(scens, engine="steps")
    for a, b in zip(kern, steps, strict=True):
        assert_same(a, b)
    for s, b in zip(scens, steps, strict=True):  # and batched = alone on the per-step driver
        assert_same(b, needlesim.simulate(s, engine="steps"))


def test_paper_case_unchanged_settle_and_estimate():
    # Reference values of the first engine (numpy, before the kernel existed) on the
    # paper case with the parameters the scenario had then: settled 0.2312 m, kappa_hat
    # 3.85545982. The settle point is a grid row, so it is exact; kappa_hat moved only by
    # rounding through the rewrites (measured 4e-12), 5e-9 leaves room for libm. That
    # engine was fixed-step RK4; the error-controlled default settles one row later,
    # 0.2313 m, and ends at kappa_hat 3.8553798, as RK4 does at 2.5e-6 m (settling at
    # 0.231205, kappa_hat 3.8553791): RK4 at 1e-4 m is 8e-5 off in kappa_hat.
    old = {
        "measurement.integrator": "rk4",
        "controller.poles": [-25, -25, -25],
        "observer.eps": 0.005,
        "controller.gamma_max": 1.3,
        "controller.adaptation_gain": 100.0,
        "insertion.length": 0.3,
    }
    r = needlesim.simulate(_scen().replace(old))
    assert r.summary.settle_length == pytest.approx(0.2312, abs=1e-12)
    assert r.summary.final_kappa_hat == pytest.approx(3.85545982, abs=5e-9)


@pytest.mark.parametrize(
    "engine, stop_at", [("kernel", None), ("steps", None), ("kernel", 55), ("steps", 55)]
)
def test_record_subset_and_streaming(engine, stop_at):
    # stop_at: a Python environment that stops run 0 at that row (mid-chunk), so the
    # kernel runs one step per call (its streaming, stop and record subset paths); the
    # streamed rows end at run 0's stop, with the other runs still going
    scens = _varied("paper_adaptive", "sampled", 5, 0.03, True)
    kappas = np.array([s.needle.kappa for s in scens])

    def simulate(**kw):
        env = None if stop_at is None else _StopRunZeroAt(kappas, stop_at)
        return needlesim.simulate(scens, engine=engine, environment=env, **kw)

    full = simulate()
    none = simulate(record=False)
    assert all(r.columns is None for r in none)
    for a, b in zip(full, none, strict=True):
        assert a.summary.to_dict() == b.summary.to_dict()
    got = []
    # the streamed rows as they were when streamed (copies: the callback gets views),
    # so a column converted after streaming (the kernel's estimate angles) would show
    part = simulate(record=[3, 0], chunk=40,
                    on_rows=lambda a, z, c: got.append(
                        (a, z, {k: v.copy() for k, v in c.items()})))  # fmt: skip
    assert [r.columns is not None for r in part] == [True, False, False, True, False]
    assert_same(full[3], part[3])
    assert_same(full[0], part[0])
    n_rows = len(full[0]["l"])
    assert n_rows == (56 if stop_at else len(full[1]["l"]))
    assert got[0][0] == 0 and got[-1][1] == n_rows
    assert all(g[1] == h[0] for g, h in zip(got, got[1:], strict=False))
    for col in full[0].columns:
        streamed = np.concatenate([c[col] for _, _, c in got])
        np.testing.assert_array_equal(streamed, full[0][col], err_msg=col)


class _StopRunZeroAt(Homogeneous):
    """Homogeneous tissue that raises an event for run 0 at one step: a Python
    environment, so the kernel runs it one step per call (or the per-step driver)."""

    compiled = False

    def __init__(self, kappa, step):
        super().__init__(kappa)
        self.step = step

    def query(self, k, quat, pos, active):
        return Query(self.kappa, {}, [(0, "test_stop")] if k == self.step else [])


def test_a_custom_environment_runs_and_a_stopped_run_keeps_its_state_in_any_batch():
    scens = _varied("paper_adaptive", "sampled", 3, 0.1, True)
    kappas = np.array([s.needle.kappa for s in scens])
    alone = needlesim.simulate(scens[0], environment=_StopRunZeroAt(kappas[:1], 300))
    batch = needlesim.simulate(scens, environment=_StopRunZeroAt(kappas, 300))
    assert alone.summary.stopped_reason == batch[0].summary.stopped_reason == "test_stop"
    assert len(alone["l"]) == len(batch[0]["l"]) == 301
    assert alone.summary.events == (needlesim.Event(300, float(alone["l"][-1]), "test_stop"),)
    assert_same(alone, batch[0])  # summaries included: bit-identical
    # The others completed, unaffected: the same as without the custom environment.
    assert_same(batch[1], needlesim.simulate(scens[1]))
    # The frozen estimate is the one in the stop row.
    assert alone.summary.final_kappa_hat == alone["kappa_hat"][-1]
    # The kernel one step per call (the default here) and the per-step driver: the same
    # bits, the stopped run and the others; with some runs recorded only.
    for record in (True, [2, 0]):
        kern = needlesim.simulate(scens, environment=_StopRunZeroAt(kappas, 300),
                                  engine="kernel", record=record)  # fmt: skip
        steps = needlesim.simulate(scens, environment=_StopRunZeroAt(kappas, 300),
                                   engine="steps", record=record)  # fmt: skip
        for a, b in zip(kern, steps, strict=True):
            if a.columns is None:
                assert b.columns is None and a.summary.to_dict() == b.summary.to_dict()
            else:
                assert_same(a, b)
    # A run stopped on a saturated row takes no step after it: its saturated length
    # counts the steps before the stop row only (an independent count of the rows).
    from needlesim.loop.batch import SAT_REL

    sat = [s.replace(controller={"u_max": 0.3}) for s in scens]
    for engine in ("kernel", "steps"):
        r = needlesim.simulate(sat, environment=_StopRunZeroAt(kappas, 3), engine=engine)[0]
        assert len(r["l"]) == 4 and np.abs(r["u"]).min() >= 0.3 * (1 - SAT_REL)  # all saturated
        assert r.summary.saturated_length == pytest.approx(3 * (r["l"][1] - r["l"][0]), rel=1e-12)
    # The kernel has no EKF: engine="kernel" is refused for it.
    ekf = scens[0].replace(observer={"type": "ekf"}, measurement={"type": "position"},
                           controller={"type": "kallem_cowan"})  # fmt: skip
    with pytest.raises(ValueError, match="kernel"):
        needlesim.simulate(ekf, environment=_StopRunZeroAt(kappas[:1], 3), engine="kernel")


class _Travel(Homogeneous):
    """Homogeneous tissue with an extra column: each tip's travel since the last step,
    from the position array it was given last time, kept as given (not copied)."""

    compiled = False
    extra_columns = ("travel",)

    def __init__(self, kappa):
        super().__init__(kappa)
        self.prev = None

    def query(self, k, quat, pos, active):
        travel = (
            np.zeros(len(pos)) if self.prev is None else np.linalg.norm(pos - self.prev, axis=1)
        )
        self.prev = pos
        return Query(self.kappa, {"travel": travel}, [])


def test_an_environment_may_keep_the_pose_arrays_it_is_given():
    # The kernel advances its state in place; the environment gets copies, as from the
    # per-step driver, so a kept array still holds the pose it was given. Run 1 only is
    # recorded: the extra column through the record subset.
    scens = _varied("paper_adaptive", "sampled", 3, 0.02, True)
    kappas = np.array([s.needle.kappa for s in scens])
    kern, steps = (needlesim.simulate(scens, environment=_Travel(kappas), engine=e, record=[1])
                   for e in ("kernel", "steps"))  # fmt: skip
    assert_same(kern[1], steps[1])
    dl = kern[1]["l"][1] - kern[1]["l"][0]
    # the chord of an arc of length dl: dl (1 - (kappa dl)^2 / 24), within 1e-8 of dl here
    np.testing.assert_allclose(kern[1]["travel"][1:], dl, rtol=1e-6)


class _NonFiniteKappaAt(Homogeneous):
    """Homogeneous tissue whose curvature turns NaN for run 1 from one step on, with no
    event: the run's next pose is not finite, and both drivers must stop it there."""

    compiled = False

    def __init__(self, kappa, step):
        super().__init__(kappa)
        self.step = step

    def query(self, k, quat, pos, active):
        kappa = self.kappa.copy()
        if k >= self.step:
            kappa[1] = np.nan
        return Query(kappa, {}, [])


def test_a_run_that_turns_non_finite_stops_alike_on_both_engines():
    scens = _varied("paper_adaptive", "sampled", 3, 0.1, True)
    kappas = np.array([s.needle.kappa for s in scens])
    kern = needlesim.simulate(scens, environment=_NonFiniteKappaAt(kappas, 200), engine="kernel")
    steps = needlesim.simulate(scens, environment=_NonFiniteKappaAt(kappas, 200), engine="steps")
    assert [r.summary.stopped_reason for r in kern] == ["completed", "non_finite", "completed"]
    assert len(kern[1]["l"]) == 202  # row 201, the first with a NaN pose, is the last
    for a, b in zip(kern, steps, strict=True):
        assert_same(a, b)


def test_settle_and_saturated_lengths_match_an_independent_count():
    s = _scen(**{"measurement": {"mode": "sampled"}, "controller": {"u_max": 40.0},
                 "insertion": {"length": 0.4}})  # fmt: skip
    r = needlesim.simulate(s)
    c = r.columns
    # Saturated length: the steps taken with |u| = u_max, each as long as the next step.
    steps = np.diff(c["l"])
    sat = np.abs(c["u"][:-1]) >= 40.0 * (1 - 1e-9)
    assert sat.any()
    assert r.summary.saturated_length == pytest.approx(steps[sat].sum(), rel=1e-12)
    # Settle length: the row after the last one outside the tolerance, if the tolerance
    # then holds for at least summary.settle_hold to the end.
    bad = (np.abs(c["x"]) > s.summary.settle_x_tol) | (
        np.maximum(np.abs(c["beta"]), np.abs(c["gamma"])) > s.summary.settle_angle_tol
    )
    last_bad = np.flatnonzero(bad).max()
    expected = c["l"][last_bad + 1] if last_bad + 1 < len(c["l"]) else np.nan
    if c["l"][-1] - expected < s.summary.settle_hold:
        expected = np.nan
    np.testing.assert_equal(r.summary.settle_length, expected)
    assert np.isfinite(expected)
    # A hold longer than what is left after that point makes the same run "never settled".
    s2 = s.replace(summary={"settle_hold": float(c["l"][-1] - expected + 1e-3)})
    assert not needlesim.simulate(s2).summary.settled


@pytest.mark.slow
def test_kernel_threads_give_the_same_numbers():
    import numba

    scens = _varied("paper_adaptive", "sampled", 8, 0.02, True)
    one = needlesim.simulate(scens, engine="kernel")
    before = numba.get_num_threads()
    two = needlesim.simulate(scens, engine="kernel", threads=2)
    assert numba.get_num_threads() == before  # the caller's setting is restored
    for a, b in zip(one, two, strict=True):
        assert_same(a, b)


def test_the_default_kernel_runs_from_several_python_threads():
    # threads=1 uses the serial build: no numba threading layer, so concurrent calls
    # from Python threads (a Dask worker with nthreads > 1) are safe, and so is a fork.
    import threading

    scens = _varied("paper_adaptive", "continuous", 4, 0.02, False)
    ref = needlesim.simulate(scens)
    got, errors = [], []

    def go():
        try:
            for _ in range(5):
                got.append(needlesim.simulate(scens))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    ts = [threading.Thread(target=go) for _ in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors and len(got) == 15
    for rs in got:
        for a, b in zip(ref, rs, strict=True):
            assert_same(a, b)


@pytest.mark.parametrize(
    "engine, mode, step, python_env",
    [
        ("kernel", "continuous", 1e-7, False),
        ("steps", "sampled", 1e-5, False),
        ("kernel", "sampled", 1e-5, True),
    ],
)
def test_ctrl_c_in_stop_mode_ends_every_run_on_a_finished_row(engine, mode, step, python_env):
    # Long enough (seconds) that the signal, sent from another thread after 0.5 s, lands
    # mid-run; record=False keeps memory small. The kernel sees it between segments,
    # the per-step driver between steps, and the kernel in a Python environment (one
    # step per call) between calls.
    rate = 1e-3 / step  # sampled: the control step is speed / rate
    # (continuous: fixed-step RK4, whose steps are the rows; an error-controlled run's
    # steps depend on where it ends, so a shorter run differs from it by its tolerance)
    scens = [
        s.replace(measurement={"step": step, "rate": rate, "integrator": "rk4"})
        for s in _varied("paper_adaptive", mode, 2, 0.3 if mode == "continuous" else 3.0, False)
    ]
    kappas = np.array([s.needle.kappa for s in scens])
    env = _StopRunZeroAt(kappas, -1) if python_env else None  # (an event never raised)
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        r = needlesim.simulate(scens, record=False, engine=engine, interrupt="stop",
                               environment=env)  # fmt: skip
    finally:
        timer.cancel()
    assert [x.summary.stopped_reason for x in r] == ["interrupted"] * 2
    final_l = r[0].summary.final_l
    assert 0 < final_l < scens[0].insertion.length and r[1].summary.final_l == final_l
    k = round(final_l / step)
    assert final_l == pytest.approx(k * step, rel=1e-12)
    # The summary is exactly that of the same runs inserted only that far.
    short = needlesim.simulate([s.replace(insertion={"length": final_l}) for s in scens],
                               record=False, engine=engine)  # fmt: skip
    for a, b in zip(r, short, strict=True):
        da, db = a.summary.to_dict(), b.summary.to_dict()
        for key in ("max_abs", "final_abs", "final_kappa_hat", "saturated_length", "final_l"):
            assert da[key] == db[key], key


def test_the_kernel_rows_after_a_stop_are_nan_and_before_it_equal_a_full_run():
    # The kernel's row buffer is not pre-filled: it writes every row up to a run's stop,
    # and the driver sets the rows after it to NaN. A stop flag raised before the run
    # stops both runs after the first segment (chunk rows: rows 0 .. chunk - 1 kept).
    from needlesim.loop import compose
    from needlesim.loop.batch import Batch
    from needlesim.loop.drivers import StopFlag, run_kernel

    scens = _varied("paper_adaptive", "continuous", 2, 0.02, False)
    b = Batch.from_scenarios(scens)
    parts = compose.parts(b)
    full = run_kernel(b, parts, None, None, 256, 1, StopFlag(False))
    stop = StopFlag(False)
    stop.raised = True
    chunk = 50
    o = run_kernel(b, parts, None, lambda *_: None, chunk, 1, stop)
    assert o.reasons == ["interrupted"] * 2 and list(o.stop_index) == [chunk - 1] * 2
    assert np.isnan(o.rec[:, :, chunk:]).all()
    assert np.array_equal(o.rec[:, :, :chunk], full.rec[:, :, :chunk])
    assert not np.isnan(full.rec).any()  # a run that did not stop: every row written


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
    s = _scen(**{"measurement": {"mode": "sampled", "noise": 1e-6}, "insertion": {"length": 0.02}})
    r = needlesim.simulate([s, s.replace(seed=5), s])
    np.testing.assert_array_equal(r[0]["u"], r[2]["u"])
    assert np.abs(r[0]["u"] - r[1]["u"]).max() > 0
