"""A Dask ``distributed`` cluster behind the scheduler's :class:`Executor` calls.

``lsctl pipeline run-once --executor dask://HOST:PORT`` analyses the runs on
the workers of a Dask scheduler at ``tcp://HOST:PORT`` instead of the local
process pool; the journal, the commits and the runs table stay with the
coordinator (this process), so the exactly-once protocol of
:mod:`pipelines.scheduler.schedule` is unchanged. The workers must see the run store
and the output directory at the same paths as the coordinator (one machine,
or a shared file system), since a worker reads ``<run_id>.mcap`` and writes
its report into ``<out>/.work/`` itself; and they must run the same lsctl
version (the analysis function is sent by reference, imported there).

Crash handling maps onto the process pool's: a worker that dies mid-analysis
makes Dask retry the task elsewhere (``distributed.scheduler.allowed-failures``),
and a task that kills every worker it lands on ends as ``KilledWorker``,
which :class:`DaskExecutor` raises as ``BrokenProcessPool``: the scheduler
then retries that run alone and records it failed after ``max_attempts``.
``kill`` (a hung analysis) restarts the cluster's workers.

``dask`` and ``distributed`` are the optional extra ``lsctl[dask]``.
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from common.errors import LsctlError, ValidationError
from pipelines.scheduler.executors import limit_blas_threads

__all__ = ["DaskExecutor", "dask_address", "executor_factory"]


def dask_address(spec: str) -> str:
    """``dask://HOST:PORT`` (or ``tcp://HOST:PORT``) -> the scheduler address ``tcp://HOST:PORT``.

    Raises
    ------
    ValidationError
        ``spec`` is not of that form (``field`` = ``executor``).
    """
    for prefix in ("dask://", "tcp://"):
        if spec.startswith(prefix):
            rest = spec[len(prefix) :]
            host, _, port = rest.rpartition(":")
            if host and port.isdigit() and 0 < int(port) < 65536:
                return f"tcp://{host}:{port}"
    raise ValidationError(
        f"executor {spec!r} must be 'process' or dask://HOST:PORT (e.g. dask://127.0.0.1:8786)",
        field="executor",
    )


class _Future:
    """A Dask future whose ``result()`` fails as a process pool's would on a lost worker."""

    __slots__ = ("raw",)

    def __init__(self, raw: Any) -> None:
        self.raw = raw

    def result(self, timeout: float | None = None) -> Any:
        from distributed.scheduler import KilledWorker

        try:
            return self.raw.result(timeout=timeout)
        except (KilledWorker, cf.CancelledError) as err:
            # the worker died (or was restarted by kill()): the run is a crash suspect
            raise cf.process.BrokenProcessPool(f"dask worker lost: {err}") from err

    def done(self) -> bool:
        return bool(self.raw.done())


class DaskExecutor:
    """The :class:`pipelines.scheduler.executors.Executor` calls on a Dask cluster.

    Parameters
    ----------
    address : str or distributed.Client
        Scheduler address (``tcp://HOST:PORT``, or ``dask://HOST:PORT``), or a
        connected client (not closed by :meth:`shutdown`).
    timeout_s : float
        How long to wait for the scheduler when connecting [s].

    Raises
    ------
    LsctlError
        ``distributed`` is not installed (``pip install 'lsctl[dask]'``), or the
        scheduler does not answer within ``timeout_s``.
    """

    def __init__(self, address: Any, *, timeout_s: float = 10.0) -> None:
        try:
            from distributed import Client
        except ImportError as err:
            raise LsctlError(
                "the dask executor needs dask and distributed: pip install 'lsctl[dask]'",
                field="executor",
            ) from err
        if isinstance(address, str):
            addr = dask_address(address) if address.startswith("dask://") else address
            try:
                self._client = Client(addr, timeout=timeout_s, set_as_default=False)
            except (OSError, TimeoutError) as err:
                raise LsctlError(
                    f"no Dask scheduler at {addr} within {timeout_s:g} s: {err}", field="executor"
                ) from err
            self._owned = True
        else:
            self._client = address
            self._owned = False
        self._client.run(limit_blas_threads)  # as the process pool's workers

    @property
    def client(self) -> Any:
        """The ``distributed.Client``."""
        return self._client

    def submit(self, fn: Callable, /, *args: Any) -> _Future:
        # pure=False: a retried run must run again, not be served from Dask's cache
        return _Future(self._client.submit(fn, *args, pure=False))

    def map(self, fn: Callable, *iterables: Iterable) -> Iterator:
        futures = self._client.map(fn, *iterables, pure=False)
        return (_Future(f).result() for f in futures)

    def as_completed(self, futures: Iterable, timeout: float | None = None) -> Iterator:
        from distributed import as_completed

        wrapped = list(futures)
        by_key = {f.raw.key: f for f in wrapped}
        try:
            raws = [f.raw for f in wrapped]
            for raw in as_completed(raws, loop=self._client.loop, timeout=timeout):
                yield by_key[raw.key]
        except TimeoutError as err:  # distributed raises the builtin (or its own subclass)
            raise cf.TimeoutError(str(err)) from err

    def kill(self) -> None:
        # a hung analysis: restart every worker; the futures in flight are cancelled
        self._client.restart(wait_for_workers=False)

    def shutdown(self) -> None:
        if self._owned and self._client is not None:
            self._client.close()
        self._client = None if self._owned else self._client

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def executor_factory(spec: str | None) -> Callable[[int], Any] | None:
    """The ``run_once(executor_factory=...)`` for an ``--executor`` value.

    Parameters
    ----------
    spec : str or None
        ``None`` or ``"process"``: the default (a local process pool; None is
        returned, meaning "use run_once's default"); ``dask://HOST:PORT``: a
        :class:`DaskExecutor` per pass on that scheduler.

    Raises
    ------
    ValidationError
        Any other value.
    """
    if spec is None or spec in ("process", "local"):
        return None
    address = dask_address(spec)

    def factory(_workers: int) -> DaskExecutor:
        return DaskExecutor(address)

    return factory
