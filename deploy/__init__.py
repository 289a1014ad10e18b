"""The deploy shell: command line, launcher, in-process engine, studies, recording, reports.

One BLAS thread per process (set before numpy loads in any process the command line starts; every
process it spawns inherits it): a run's processes already share the machine's cores, and OpenBLAS's
own threads, spinning against them, made an 81 × 81 product (ring20's shared filter, state 4N + 1) take
19.5–100 ms on 2 busy cores instead of about 1 ms. Below that size (65 × 65 still) OpenBLAS does not
thread, so nothing up to N = 16 computes differently. A caller's own setting wins.
"""
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
