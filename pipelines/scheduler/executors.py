"""Executors for the scheduled analysis: one interface, a process pool, an in-process one.

:class:`Executor` is what :mod:`pipelines.scheduler.schedule` calls (``submit``, ``map``,
``as_completed``, ``kill``, ``shutdown``); a Dask ``distributed.Client`` offers
the same calls (``kill`` = restart the workers) and can be wrapped to replace
the process pool.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

from common.errors import ValidationError

__all__ = ["Executor", "ProcessExecutor", "SerialExecutor", "limit_blas_threads"]


class Executor(Protocol):
    """What the scheduler needs from an executor (process pool, Dask client, ...)."""

    def submit(self, fn: Callable, /, *args: Any) -> Any:
        """Schedule ``fn(*args)``; return a future with ``result()``."""

    def map(self, fn: Callable, *iterables: Iterable) -> Iterator:
        """``fn`` over the iterables, results in order."""

    def as_completed(self, futures: Iterable, timeout: float | None = None) -> Iterator:
        """The futures as they finish; ``TimeoutError`` after ``timeout`` seconds."""

    def kill(self) -> None:
        """Stop the workers now (a hung analysis); their futures fail."""

    def shutdown(self) -> None:
        """Release the workers (idempotent)."""


def limit_blas_threads() -> None:
    """Give this worker process one BLAS thread (each worker of a pool, local or Dask).

    An analysis makes many small matrix products: BLAS threads of several workers
    on the same cores would only contend. Without ``threadpoolctl`` nothing changes.
    threadpoolctl limits only the BLAS libraries loaded when it is called, so numpy
    (and with it the BLAS) is imported first: a fresh (spawned) worker has not
    imported it yet, and would otherwise keep every BLAS thread.
    """
    import numpy  # noqa: F401  (loads the BLAS that is then limited)

    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")
    except ImportError:  # pragma: no cover - optional speed-up
        pass


class ProcessExecutor:
    """A ``concurrent.futures.ProcessPoolExecutor`` behind the :class:`Executor` calls.

    Parameters
    ----------
    workers : int
        Worker processes (≥ 1).
    start_method : str
        ``"spawn"`` by default: workers never inherit a forked copy of the
        parent's sockets or threads (a Zenoh session must never be forked).
    """

    def __init__(self, workers: int, start_method: str = "spawn") -> None:
        if workers < 1:
            raise ValidationError(f"workers {workers} must be >= 1", field="workers")
        ctx = multiprocessing.get_context(start_method)
        self._pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=limit_blas_threads)

    def submit(self, fn: Callable, /, *args: Any) -> cf.Future:
        return self._pool.submit(fn, *args)

    def map(self, fn: Callable, *iterables: Iterable) -> Iterator:
        return self._pool.map(fn, *iterables)

    def as_completed(self, futures: Iterable, timeout: float | None = None) -> Iterator:
        return cf.as_completed(list(futures), timeout=timeout)

    def kill(self) -> None:
        # the pool has no public way to stop a running task: kill its processes, which
        # breaks the pool (BrokenProcessPool on every pending future)
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            proc.kill()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ProcessExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


class _LazyFuture:
    """A call run on first ``result()`` (so work starts only when it is waited for)."""

    def __init__(self, fn: Callable, args: tuple) -> None:
        self._call = (fn, args)
        self._done = False
        self._value: Any = None
        self._error: BaseException | None = None

    def result(self, timeout: float | None = None) -> Any:
        if not self._done:
            fn, args = self._call
            try:
                self._value = fn(*args)
            except Exception as err:  # delivered through result(), as a pool would
                self._error = err
            self._done = True
        if self._error is not None:
            raise self._error
        return self._value


class SerialExecutor:
    """Runs each call in the calling process, when waited for (no crash isolation)."""

    def submit(self, fn: Callable, /, *args: Any) -> _LazyFuture:
        return _LazyFuture(fn, args)

    def map(self, fn: Callable, *iterables: Iterable) -> Iterator:
        return map(fn, *iterables)

    def as_completed(self, futures: Iterable, timeout: float | None = None) -> Iterator:
        for fut in list(futures):
            with contextlib.suppress(Exception):  # the caller's result() raises it again
                fut.result()
            yield fut

    def kill(self) -> None:
        pass

    def shutdown(self) -> None:
        pass
