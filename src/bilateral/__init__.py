"""bilateral: a real-time controller for sampled-data bilateral teleoperation."""

import os

# numpy/scipy's OpenBLAS starts worker threads that spin after every call; on a 2-core RT PC
# they compete with the control loop.  Nothing here needs threaded BLAS (2x2 matrices), so
# unless the user chose otherwise, use one thread.  Effective only before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
