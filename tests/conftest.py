"""Fixtures shared by test files: one uninterrupted run of the smoke DAG (tests/test_smoke_dag.py compares
its tables with the paper's layout, tests/test_chunked_smoke.py its bytes with a run in chunks)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RADISH = ROOT.parent / "shared" / "radish"


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """Working directory of `snakemake -j2 --configfile workflow/configs/smoke.yaml` (results/smoke/ in it)."""
    if not RADISH.is_dir():
        pytest.skip(f"{RADISH} not found: the realistic maps need the shared Radish images")
    work = tmp_path_factory.mktemp("smoke")
    cmd = [sys.executable, "-m", "snakemake", "-j2", "--snakefile", str(ROOT / "Snakefile"), "--directory", str(work),
           "--configfile", str(ROOT / "workflow" / "configs" / "smoke.yaml"), "--config", f"radish_dir={RADISH}",
           "--show-failed-logs"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    return work
