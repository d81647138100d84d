"""``pipelines.scheduler.executors.limit_blas_threads``: one BLAS thread per worker."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipelines.scheduler.executors import ProcessExecutor, limit_blas_threads

pytest.importorskip("threadpoolctl")

CHILD = """
from threadpoolctl import threadpool_info
from pipelines.scheduler.executors import limit_blas_threads
limit_blas_threads()
import numpy  # the analysis imports it after the worker's initialiser ran
print(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
"""


def test_limit_blas_threads_leaves_one_blas_thread_in_a_fresh_process():
    # in a child process that has not imported numpy (as a spawned pool worker), so
    # this one's BLAS keeps its threads; on a 1-core machine the BLAS starts with one
    # thread anyway and the test cannot tell, hence the OPENBLAS_NUM_THREADS=2 below
    out = subprocess.run(
        [sys.executable, "-c", CHILD],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"},
    )
    assert out.stdout.strip() == "[1]"


def test_process_pool_workers_start_with_it():
    ex = ProcessExecutor(1)
    try:
        assert ex._pool._initializer is limit_blas_threads
    finally:
        ex.shutdown()
