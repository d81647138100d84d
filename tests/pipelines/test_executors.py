"""``pipelines.scheduler.executors.limit_blas_threads``: one BLAS thread per worker."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipelines.scheduler.executors import ProcessExecutor, limit_blas_threads

pytest.importorskip("threadpoolctl")

CHILD = """
import numpy as np
from threadpoolctl import threadpool_info
from pipelines.scheduler.executors import limit_blas_threads
limit_blas_threads()
print(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
"""


def test_limit_blas_threads_leaves_one_thread_to_a_loaded_blas():
    # in a child process, so this one's BLAS keeps its threads
    out = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == "[1]"


def test_process_pool_workers_start_with_it():
    ex = ProcessExecutor(1)
    try:
        assert ex._pool._initializer is limit_blas_threads
    finally:
        ex.shutdown()
