"""CI's subset of the fuzz corpus (benchmarks/fuzz.py; the full run is documented
there): malformed inputs derived from the bundled scenarios give one-line errors, valid
random scenarios over every structure run, and "completed" means finite."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

FUZZ = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz.py"


@pytest.mark.slow
def test_the_fuzz_subset_finds_no_traceback_hang_crash_or_non_finite_completed(capsys):
    spec = importlib.util.spec_from_file_location("needlesim_fuzz", FUZZ)
    fuzz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fuzz)
    rc = fuzz.main(["--malformed", "80", "--valid", "40", "--seed", "3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "inputs 80" in out and "valid 40" in out and "tracebacks 0" in out
