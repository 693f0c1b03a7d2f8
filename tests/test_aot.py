"""The ahead-of-time kernel (needlesim.loop.aot): numba's JIT build's bits, used only
when it is current and the arguments fit, and a run on it loads no numba, MuJoCo or
Rerun."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import needlesim
from needlesim.loop import aot, kernel


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory):
    """A fresh build from the current source (what setup.sh makes), in a tmp folder."""
    d = tmp_path_factory.mktemp("aot")
    aot.build(d)
    return d


def _cases():
    base = needlesim.load("paper_adaptive").replace(insertion={"length": 0.2})
    return {
        "dopri5": [base],
        "rk4": [base.replace(measurement={"integrator": "rk4"})],
        "sampled, noisy": [base.replace(measurement={"mode": "sampled", "noise": 2e-5})],
        "kallem_cowan": [needlesim.load("paper_baseline").replace(insertion={"length": 0.2})],
        "a batch of 3": [base.replace(needle={"kappa": k}) for k in (4.0, 6.0, 9.0)],
    }


def _run(cases, monkeypatch, directory):
    """simulate each case with the kernel build found in ``directory``; also returns
    the functions the driver was handed."""
    used = []
    pick = aot.serial_segment

    def spy(args):
        fn = pick(args)
        used.append(fn)
        return fn

    monkeypatch.setattr(aot, "BUILD_DIR", directory)
    monkeypatch.setattr(aot, "serial_segment", spy)
    out = {name: needlesim.simulate(ss) for name, ss in cases.items()}
    monkeypatch.undo()
    return out, used


def test_the_ahead_of_time_build_gives_the_jit_builds_bits(build_dir, tmp_path, monkeypatch):
    cases = _cases()
    ahead, used_a = _run(cases, monkeypatch, build_dir)
    jit, used_j = _run(cases, monkeypatch, tmp_path)  # an empty folder: no build there
    mod, _ = aot.load(build_dir)
    assert used_a and all(fn is mod.run_segment for fn in used_a)
    assert used_j and all(fn is kernel.run_segment for fn in used_j)
    for name in cases:
        for ra, rj in zip(ahead[name], jit[name], strict=True):
            for col in rj.columns:  # bit for bit, NaN where NaN
                assert np.array_equal(ra[col], rj[col], equal_nan=True), (name, col)
            assert ra.summary.to_dict() == rj.summary.to_dict(), name


def test_the_noise_block_is_the_same_ahead_of_time(build_dir, monkeypatch):
    from needlesim import noise

    seeds = np.array([0, 7, 2**40 + 3])
    monkeypatch.setattr(aot, "BUILD_DIR", build_dir)
    a = noise.standard_normal_compiled(seeds, 5, 300, 2)
    # the numpy form of the same Philox stream: an independent computation
    assert np.array_equal(a, noise.standard_normal(seeds, np.arange(5, 300), 2))


def test_a_stale_or_misfit_build_hands_over_to_the_jit(build_dir, tmp_path):
    stale = tmp_path / "stale"
    shutil.copytree(build_dir, stale)
    meta = stale / (aot.MODULE + ".json")
    d = json.loads(meta.read_text())
    d["source_hash"] = "0" * 64  # as after an edit of core.py
    meta.write_text(json.dumps(d))
    mod, why = aot.load(stale)
    assert mod is None and why.startswith("stale")
    assert aot.compiled("run_segment", kernel.run_segment, ()) is kernel.run_segment

    spec = ["a", "<f8", 2]
    ok = np.zeros((3, 4))
    assert aot.matches(ok, spec)
    assert not aot.matches(np.asfortranarray(ok), spec)  # layout
    assert not aot.matches(ok[:, ::2], spec)  # a strided view
    assert not aot.matches(ok.astype(np.float32), spec)  # dtype
    ro = ok.copy()
    ro.flags.writeable = False
    assert not aot.matches(ro, spec)
    assert aot.matches(True, ["b"]) and not aot.matches(True, ["i"])
    assert aot.matches(3, ["i"]) and aot.matches(np.int64(3), ["i"])


def test_a_run_loads_neither_numba_nor_mujoco_nor_rerun(tmp_path):
    mod, why = aot.load(aot.HERE)
    assert mod is not None, f"the package's kernel build: {why}; setup.sh makes it"
    code = (
        "import sys\n"
        "from needlesim import cli\n"
        f"rc = cli.main(['run', 'paper_adaptive', '--no-recording', '--out', {str(tmp_path)!r}])\n"
        "heavy = ('numba', 'mujoco', 'rerun', 'scipy.linalg', 'matplotlib')\n"
        "print([m for m in heavy if m in sys.modules])\n"
        "import needlesim\n"  # the sampled mode's observer hold needs scipy.linalg.expm
        "needlesim.simulate(needlesim.load('paper_adaptive', measurement={'mode': 'sampled',"
        " 'noise': 1e-5}))\n"
        "print([m for m in heavy[:3] if m in sys.modules])\n"
        "sys.exit(rc)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-2:] == ["[]", "[]"]
    assert (tmp_path / "trajectory.csv").exists() and (tmp_path / "summary.json").exists()
