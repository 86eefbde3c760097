"""Session-wide test settings."""

import os

# The machines have two cores and run other work: BLAS threads for our small matrix
# products only contend (up to 30x slower), so tests use one, as the daemon does. The
# variables reach BLAS libraries loaded later (scipy's own OpenBLAS, which the F&F kernels
# call, and whose threaded sums round differently from the daemon's); threadpoolctl those
# already loaded.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

from threadpoolctl import threadpool_limits

_BLAS_LIMIT = threadpool_limits(limits=1)
import tempfile

# FFTW wisdom and other caches go to a scratch directory, not the user's home.
os.environ.setdefault("FFLOOP_CACHE", tempfile.mkdtemp(prefix="ffloop-test-cache-"))
