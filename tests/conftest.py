"""Suite-wide set-up."""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")   # before numpy: see agent/__init__.py

import pytest


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Compile the firmware's numba kernels once (a fresh checkout has no cache), before any test starts
    agent processes that would otherwise each compile them at once and miss their start deadlines."""
    from agent import kernels
    kernels.warm()
