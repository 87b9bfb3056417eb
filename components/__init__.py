"""(Importing :mod:`common` first sets one BLAS thread per process before numpy loads; see there.)"""

import common  # noqa: F401
