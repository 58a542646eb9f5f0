"""The DBC files: cantools reads them, and the C code the stability-controller ECU builds from them compiles."""
from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from estimator.dbc import ESTIMATOR_DBC, VEHICLE_DBC

DBCS = [VEHICLE_DBC, ESTIMATOR_DBC]


@pytest.mark.parametrize("dbc", DBCS, ids=lambda p: p.name)
def test_cantools_dump_passes(dbc):
    result = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert "Cycle time" in result.stdout


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed (apt package gcc)")
@pytest.mark.parametrize("dbc", DBCS, ids=lambda p: p.name)
def test_generated_c_source_compiles_without_warnings(dbc, tmp_path):
    subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", "--output-directory", str(tmp_path),
                    str(dbc)], check=True, capture_output=True, timeout=60)
    sources = sorted(tmp_path.glob("*.c"))
    assert sources, "cantools generated no C file"
    for source in sources:
        result = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-c", str(source), "-o",
                                 str(source.with_suffix(".o"))], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
