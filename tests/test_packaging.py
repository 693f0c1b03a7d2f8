"""A wheel of needlesim, installed outside the checkout, lists and runs every bundled
scenario and the README's API example, with no MUJOCO_GL set."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


#: Building and installing the wheel takes ~30 s here: the whole module is slow.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The wheel, built without network access and installed into a folder of its own
    (its dependencies are the test environment's)."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q",
         "-w", str(tmp / "dist"), str(ROOT)],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    (wheel,) = (tmp / "dist").glob("needlesim-*.whl")
    site = tmp / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
         str(wheel)],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["PYTHONPATH"] = str(site)
    work = tmp / "elsewhere"
    work.mkdir()
    return site, env, work


def _py(installed, *args, timeout=600):
    site, env, work = installed
    return subprocess.run([sys.executable, *args], cwd=work, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


def test_the_installed_package_is_the_wheel_and_lists_every_scenario(installed):
    site = installed[0]
    r = _py(installed, "-c", "import needlesim; print(needlesim.__file__)")
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()).is_relative_to(site)
    r = _py(installed, "-m", "needlesim.cli", "list")
    assert r.returncode == 0, r.stderr
    names = [line.split()[0] for line in r.stdout.splitlines()]
    want = sorted(p.relative_to(ROOT / "scenarios").with_suffix("").as_posix()
                  for p in (ROOT / "scenarios").rglob("*.toml"))  # fmt: skip
    assert sorted(names) == want and "INVALID" not in r.stdout


def test_every_bundled_scenario_runs_from_the_wheel(installed):
    code = (
        "import needlesim\n"
        "for name in needlesim.list_scenarios():\n"
        "    s = needlesim.load(name, insertion={'length': 0.01})\n"
        "    r = needlesim.simulate(s)\n"
        "    assert r.summary.nan_free and r.summary.final_l > 0, name\n"
        "    print(name, r.summary.stopped_reason)\n"
    )
    r = _py(installed, "-c", code)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) == len(list((ROOT / "scenarios").rglob("*.toml")))


def test_the_readme_example_is_the_example_file_and_runs_from_the_wheel(installed):
    readme = (ROOT / "README.md").read_text()
    example = (ROOT / "examples" / "quickstart.py").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    body = example.split('"""', 2)[2].lstrip("\n")
    assert any(b.strip() == body.strip() for b in blocks), "README's example != examples/"
    script = installed[2] / "quickstart.py"
    script.write_text(example)
    r = _py(installed, str(script))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("completed 0.") and lines[1].startswith("final x:")
    assert "success rate" in lines[-1]
    assert (installed[2] / "out" / "quickstart" / "summary.json").is_file()


def test_an_empty_scenario_folder_is_an_error_not_a_silent_exit(installed, tmp_path):
    # A broken installation (package data missing) must say so.
    site = installed[0]
    data = site / "needlesim" / "scenarios"
    hidden = tmp_path / "hidden"
    data.rename(hidden)
    try:
        r = _py(installed, "-m", "needlesim.cli", "list")
    finally:
        hidden.rename(data)
    assert r.returncode == 2
    assert "no bundled scenario found" in r.stderr and "Traceback" not in r.stderr
