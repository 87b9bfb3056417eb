"""One BLAS thread per process, set before numpy loads (here, as every entry point imports this package first).

Our matrices are small (at most a few hundred rows), where OpenBLAS's threads only cost synchronisation,
and on a 2-core machine shared by four components or a pool of workers they made a 1 ms re-solve take a
second now and then (measured). A value the user set stays.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
