"""shoreline's world package."""
# One BLAS thread per process, set before numpy is first imported. The firmware's matrices are small
# (at most 4N + 1 = 81 rows at N = 20): OpenBLAS's thread pool gains nothing there and, with N agent
# processes on 2 cores, its spinning threads made an 81 x 81 product 22x slower (19.5 ms instead of
# 0.9 ms, measured under load). Single-threaded BLAS also keeps a run's arithmetic the same whatever
# the host's core count. A caller's own setting wins.
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
