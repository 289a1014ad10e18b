"""Reference implementations that only tests import: the paper's per-robot Algorithms 1-2 (estimator)
and the numpy twins of the firmware's compiled kernels. Nothing in agent/, world/, protocol/ or deploy/
imports this package (tests/test_architecture.py).
"""
