"""``pytest --device cuda``: run the tests with CUDA as torch's default device (benchmarks/gpu_check.sh).

Tensors the tests create without a device then live on the GPU, so the models run their tensor-op paths
there. Tests that exercise the fused CPU kernels themselves (a ``backend``/``TRANSNET_KERNELS`` of "fused",
or the numba-specific tests in test_kernels.py) are skipped on CUDA. The default, ``--device cpu``, changes
nothing.
"""

from __future__ import annotations

import pytest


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
