"""Test-wide settings.

BLAS is pinned to one thread: on the project's shared 2-core machines threaded
OpenBLAS made small float32 products (covariance maps) 50x slower. This must
run before numpy is imported, which conftest does.

Open-loop streams (hil_sim.stream) that tests and the `prex hil` they start compute go to a
folder of the test session's, removed at its end, not to the user's cache.
"""

import atexit
import os
import shutil
import tempfile

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

if "PREX_STREAM_DIR" not in os.environ:
    os.environ["PREX_STREAM_DIR"] = tempfile.mkdtemp(prefix="prex-test-streams-")
    atexit.register(shutil.rmtree, os.environ["PREX_STREAM_DIR"], True)
