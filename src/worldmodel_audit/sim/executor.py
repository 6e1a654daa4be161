"""Where independent simulator jobs run (build units, verify replays): in this process, on a local process pool,
or on a Ray cluster. Each maps a top-level function over items and yields results as they finish.

Every worker process keeps one simulator env per task (the CPU physics backend allows one env per process), so
results never depend on the executor: a Ray build has the content hash of a local one.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from worldmodel_audit.core.defaults import EXECUTORS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.threads import limit_threads


class LocalExecutor:
    """In-process with one worker; otherwise a spawn-started process pool (results unordered). A worker that ends
    without a result (killed, out of memory, os._exit) is an AuditError, never a wait without end."""

    def __init__(self, workers: int = 1):
        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> LocalExecutor:
        if self.workers > 1:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=limit_threads)
        return self

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        if self._pool is None:
            yield from map(fn, items)
            return
        futures = [self._pool.submit(fn, item) for item in items]
        try:
            for done in as_completed(futures):
                yield done.result()
        except BrokenProcessPool as exc:
            raise AuditError("a worker process ended without returning its result (killed, out of memory, or code "
                             "in it called os._exit); the run stops here") from exc

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        if self._pool is None:
            return
        if exc_type is not None:  # stop at once: cancel what has not started and end the workers
            processes = getattr(self._pool, "_processes", None) or {}  # Python 3.14: pool.terminate_workers()
            for process in list(processes.values()):
                process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=exc_type is not None)


def _ray_call(fn: Callable[[Any], Any], item: Any) -> Any:
    limit_threads()
    return fn(item)


class RayExecutor:
    """Ray tasks, one CPU each: an existing cluster (`address`, e.g. "auto") or a local instance of `workers` CPUs.

    Ray reuses its worker processes, so each keeps its simulator envs across tasks, as a pool worker does.
    """

    def __init__(self, workers: int = 1, address: str | None = None):
        self.workers = max(1, int(workers))
        self.address = address
        self._started = False

    def __enter__(self) -> RayExecutor:
        try:
            import ray
        except ImportError as exc:
            raise AuditError("the Ray executor needs Ray: pip install 'worldmodel-audit[ray]'") from exc
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"address": self.address} if self.address else {"num_cpus": self.workers}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kwargs)
            self._started = True
        self._remote = ray.remote(num_cpus=1)(_ray_call)
        return self

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        import ray

        pending = [self._remote.remote(fn, item) for item in items]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])

    def __exit__(self, *exc: object) -> None:
        if self._started:
            import ray

            ray.shutdown()


def make_executor(kind: str = "local", workers: int = 1, address: str | None = None) -> LocalExecutor | RayExecutor:
    """An executor by name: `local` (process pool) or `ray`."""
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(workers, address)
    raise AuditError(f"unknown executor {kind!r}; choose from {', '.join(EXECUTORS)}")
