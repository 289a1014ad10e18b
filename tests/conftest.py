"""Suite-wide set-up: one BLAS thread, the shared helpers importable, tests/system/ marked ``system``.

The helpers (``judge``, ``processes``, ``realtime_host``, ``synthetic_scan``, ``closed_loop``) and the
reference package (``reference``: tests only) stand in this folder; the tests import them by name from
tests/unit/<package>/ and tests/system/.
"""
import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")   # before numpy: see agent/__init__.py

import pytest

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))


def pytest_collection_modifyitems(config, items):
    """Every test under tests/system/ is a ``system`` test (the product whole); the unit files' tests that
    start processes say so themselves."""
    system = TESTS / "system"
    for item in items:
        if system in Path(item.fspath).resolve().parents:
            item.add_marker(pytest.mark.system)


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Compile the firmware's numba kernels once (a fresh checkout has no cache), before any test starts
    agent processes that would otherwise each compile them at once and miss their start deadlines."""
    from agent import kernels
    kernels.warm()
