"""Suite-wide set-up."""
import pytest


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Compile the firmware's numba kernels once (a fresh checkout has no cache), before any test starts
    agent processes that would otherwise each compile them at once and miss their start deadlines."""
    from agent import kernels
    kernels.warm()
