"""Shared test plumbing.

* ``smoke_run``: one uninterrupted run of the smoke DAG (tests/test_smoke_dag.py compares its tables with the
  paper's layout, tests/test_chunked_smoke.py its bytes with a run in chunks).
* ``pytest --device cuda``: run the tests with CUDA as torch's default device (benchmarks/gpu_check.sh).
  Tensors the tests create without a device then live on the GPU, so the models run their tensor-op paths
  there. Tests that exercise the fused CPU kernels themselves (a ``backend``/``TRANSNET_KERNELS`` of "fused",
  or the numba-specific tests in test_kernels.py) are skipped on CUDA. The default, ``--device cpu``, changes
  nothing.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RADISH = ROOT.parent / "shared" / "radish"


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", choices=["cpu", "cuda"],
                     help="torch default device for the tests (cuda: benchmarks/gpu_check.sh)")


def pytest_configure(config):
    if config.getoption("--device") == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise pytest.UsageError("--device cuda: torch sees no CUDA device")
        torch.set_default_device("cuda")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--device") != "cuda":
        return
    skip = pytest.mark.skip(reason="fused CPU kernels: CPU only")
    for item in items:
        params = getattr(item, "callspec", None)
        fused_param = params is not None and params.params.get("backend") == "fused"
        if fused_param or item.nodeid.startswith("tests/test_kernels.py") and "fused" in item.name:
            item.add_marker(skip)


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
