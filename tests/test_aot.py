"""The ahead-of-time kernel (built by needlesim.loop.aot, loaded by needlesim._compiled):
numba's JIT build's bits, used only
when it is current and the arguments fit, and a run on it loads no numba, MuJoCo or
Rerun."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import needlesim
from needlesim import _compiled
from needlesim.loop import aot, compose


@pytest.fixture(scope="session")
def build_dir(tmp_path_factory):
    """A build of the current source (what setup.sh makes), in a tmp folder: a copy of
    the package's build when that is current (setup.sh has just made it: the kernel is
    built once per session, ~25 s), else a fresh one."""
    d = tmp_path_factory.mktemp("aot")
    if _compiled.load(_compiled.HERE)[0] is not None:
        for f in _compiled.HERE.glob(_compiled.MODULE + "*"):
            shutil.copy2(f, d / f.name)
        return d
    aot.build(d, cache_dir=tmp_path_factory.mktemp("numba-cache"))
    return d


def _segment_args():
    """(estimator kernel, controller kernel, the arguments) the driver passes
    run_segment on a short paper run."""
    got = []
    pick = compose.serial_segment

    def spy(est, ctrl, args):
        got.append((est, ctrl, args))
        return pick(est, ctrl, args)

    compose.serial_segment = spy
    try:
        needlesim.simulate(needlesim.load("paper_adaptive").replace(insertion={"length": 0.01}))
    finally:
        compose.serial_segment = pick
    return got[0]


def _cases():
    base = needlesim.load("paper_adaptive").replace(insertion={"length": 0.2})
    return {
        "dopri5": [base],
        "rk4": [base.replace(measurement={"integrator": "rk4"})],
        "rodas4, stiff": [
            base.replace(measurement={"integrator": "rodas4"}, observer={"eps": 1e-4})
        ],  # fmt: skip
        "sampled, noisy": [base.replace(measurement={"mode": "sampled", "noise": 2e-5})],
        "kallem_cowan": [needlesim.load("paper_baseline").replace(insertion={"length": 0.2})],
        "a batch of 3": [base.replace(needle={"kappa": k}) for k in (4.0, 6.0, 9.0)],
    }


def _run(cases, monkeypatch, directory):
    """simulate each case with the kernel build found in ``directory``; also returns
    the functions the driver was handed."""
    used = []
    pick = compose.serial_segment

    def spy(est, ctrl, args):
        fn = pick(est, ctrl, args)
        used.append((fn, est, ctrl))
        return fn

    monkeypatch.setattr(_compiled, "BUILD_DIR", directory)
    monkeypatch.setattr(compose, "serial_segment", spy)
    out = {name: needlesim.simulate(ss) for name, ss in cases.items()}
    monkeypatch.undo()
    return out, used


@pytest.mark.slow
def test_the_ahead_of_time_build_gives_the_jit_builds_bits(build_dir, tmp_path, monkeypatch):
    cases = _cases()
    ahead, used_a = _run(cases, monkeypatch, build_dir)
    jit, used_j = _run(cases, monkeypatch, tmp_path)  # an empty folder: no build there
    mod, _ = _compiled.load(build_dir)
    assert used_a and all(fn is getattr(mod, compose.name(e, c)) for fn, e, c in used_a)
    assert used_j and all(fn is compose.module(e, c).run_segment for fn, e, c in used_j)
    assert len({compose.name(e, c) for _, e, c in used_a}) == 2  # two combinations
    for name in cases:
        for ra, rj in zip(ahead[name], jit[name], strict=True):
            for col in rj.columns:  # bit for bit, NaN where NaN
                assert np.array_equal(ra[col], rj[col], equal_nan=True), (name, col)
            assert ra.summary.to_dict() == rj.summary.to_dict(), name


@pytest.mark.slow
def test_the_noise_block_is_the_same_ahead_of_time(build_dir, monkeypatch):
    from needlesim import noise

    used = []
    pick = _compiled.compiled

    def spy(name, jitted, args):
        used.append(pick(name, jitted, args))
        return used[-1]

    seeds = np.array([0, 7, 2**40 + 3])
    monkeypatch.setattr(_compiled, "BUILD_DIR", build_dir)
    monkeypatch.setattr(_compiled, "compiled", spy)
    a = noise.standard_normal_compiled(seeds, 5, 300, 2)
    assert used == [_compiled.load(build_dir)[0].normal_block]  # the extension's, not the JIT's
    # the numpy form of the same Philox stream: an independent computation
    assert np.array_equal(a, noise.standard_normal(seeds, np.arange(5, 300), 2))


def _copy_build(build_dir, dest, **meta_changes):
    shutil.copytree(build_dir, dest)
    meta = dest / (_compiled.MODULE + ".json")
    d = json.loads(meta.read_text())
    d.update(meta_changes)
    meta.write_text(json.dumps(d))
    return dest


@pytest.mark.slow
def test_a_stale_foreign_or_unreadable_build_hands_over_to_the_jit(build_dir, tmp_path,
                                                                   monkeypatch):  # fmt: skip
    est, ctrl, args = _segment_args()
    monkeypatch.setattr(_compiled, "BUILD_DIR", build_dir)
    built = getattr(_compiled.load(build_dir)[0], compose.name(est, ctrl))
    assert compose.serial_segment(est, ctrl, args) is built  # the control
    cases = {
        "stale": _copy_build(build_dir, tmp_path / "a", source_hash="0" * 64),  # an edit
        "built for a CPU": _copy_build(
            build_dir, tmp_path / "b", cpu_flags=["no_such_instruction_set"]
        ),  # fmt: skip
        "unreadable record": _copy_build(build_dir, tmp_path / "c"),
    }
    (tmp_path / "c" / (_compiled.MODULE + ".json")).write_text('{"source_hash": "ab')  # truncated
    for why, d in cases.items():
        mod, reason = _compiled.load(d)
        assert mod is None and reason.startswith(why), (why, reason)
        monkeypatch.setattr(_compiled, "BUILD_DIR", d)
        assert compose.serial_segment(est, ctrl, args) is compose.module(est, ctrl).run_segment, why

    spec = ["a", "<f8", 2]
    ok = np.zeros((3, 4))
    assert _compiled.matches(ok, spec)
    assert not _compiled.matches(np.asfortranarray(ok), spec)  # layout
    assert not _compiled.matches(ok[:, ::2], spec)  # a strided view
    assert not _compiled.matches(ok.astype(np.float32), spec)  # dtype
    assert not _compiled.matches(ok.astype(">f8"), spec)  # byte order
    ro = ok.copy()
    ro.flags.writeable = False
    assert not _compiled.matches(ro, spec)
    assert _compiled.matches(True, ["b"]) and not _compiled.matches(True, ["i"])
    assert _compiled.matches(3, ["i"]) and _compiled.matches(np.int64(3), ["i"])


@pytest.mark.slow
def test_the_build_compiles_the_source_not_numbas_cache(tmp_path):
    """numba's cache is checked against a function's own file only: a kernel cached
    before an edit of core.py still holds the old core. The build must not use it."""
    pkg = tmp_path / "pkg"
    skip = shutil.ignore_patterns("__pycache__", "_kernel_aot*", "_composed")
    shutil.copytree(_compiled.HERE.parent, pkg / "needlesim", ignore=skip)
    repo = _compiled.HERE.parent.parent  # the bundled scenarios and models, as the wheel has them
    for data in ("scenarios", "models"):
        shutil.copytree(repo / data, pkg / "needlesim" / data, ignore=skip)
    env = dict(os.environ, PYTHONPATH=str(pkg))
    run = (
        "import sys, numpy as np, needlesim\n"
        "from needlesim import _compiled as aot\n"
        "assert needlesim.__file__.startswith(sys.argv[2]), needlesim.__file__\n"
        "if sys.argv[1] == 'jit': aot.BUILD_DIR = aot.HERE / 'none'\n"
        "s = needlesim.load('paper_adaptive').replace(insertion={'length': 0.05})\n"
        "print(repr(float(np.max(np.abs(needlesim.simulate(s)['u'])))), "
        "aot.load()[0] is not None)\n"
    )

    def go(*argv, cache="cache"):
        e = dict(env, NUMBA_CACHE_DIR=str(tmp_path / cache))
        p = subprocess.run([sys.executable, *argv], env=e, cwd=tmp_path, capture_output=True,
                           text=True, timeout=300)  # fmt: skip
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout.split()

    before, used = go("-c", run, "jit", str(pkg))  # fills this copy's numba cache
    assert used == "False"
    core = pkg / "needlesim" / "core.py"
    law = "    return clip((v + th * th * sb) / (th * den), -u_max, u_max)"
    assert law in core.read_text()
    core.write_text(core.read_text().replace(law, law.replace("return", "return 0.5 *")))
    go("-m", "needlesim.loop.aot")
    after, used = go("-c", run, "aot", str(pkg))
    assert used == "True"
    truth, _ = go("-c", run, "jit", str(pkg), cache="cache2")  # JIT from an empty cache
    assert after == truth != before  # the edited law (to the bit), not the cached one


def test_a_run_loads_neither_numba_nor_mujoco_nor_rerun(tmp_path):
    mod, why = _compiled.load(_compiled.HERE)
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


def test_numba_placeholders_pickle_probe_and_swap_like_dispatchers():
    """needlesim._jit: before numba loads, a compiled function pickles by name, answers
    attribute probes (IPython's _repr_*_) without loading numba, and a module imported
    after numba loaded gets numba's prange, not the placeholder (which numba cannot type)."""
    code = (
        "import pickle, sys\n"
        "import needlesim.core as c\n"
        "assert type(c.wrap).__name__ == 'Lazy' and 'numba not loaded' in repr(c.wrap)\n"
        "assert pickle.loads(pickle.dumps(c.wrap)) is c.wrap\n"
        "assert getattr(c.wrap, '_repr_html_', None) is None\n"
        "assert 'numba' not in sys.modules\n"
        "assert c.wrap(4.0) == 4.0 - 2 * 3.141592653589793\n"  # numba loads here
        "import numba\n"
        "from needlesim.loop import kernel\n"  # imported after the load
        "assert kernel.prange is numba.prange, kernel.prange\n"
        "assert pickle.loads(pickle.dumps(c.wrap)) is c.wrap\n"
        "print('ok')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]
