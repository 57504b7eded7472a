"""The environment of the simulator's worker processes: single-threaded BLAS.

The workers (the open-loop stream's, ``prex hil``'s per-setting runs) already take one core
each; a threaded OpenBLAS in each would put several threads on every core for products as
small as the controller's covariance maps, which on a shared 2-core machine made them up to
50x slower (the test suite pins BLAS for the same reason, tests/conftest.py). BLAS reads its
thread count when numpy is first imported, so the count is set in the environment the
*spawned* workers inherit; a value the user set is kept.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

#: The variables the BLAS builds numpy may use read for their thread count.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def single_threaded_blas_workers() -> Iterator[None]:
    """Within the block, processes started (spawned) get one BLAS thread unless the user chose."""
    saved = {name: os.environ.get(name) for name in BLAS_THREAD_VARIABLES}
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
