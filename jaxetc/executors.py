"""Where independent pieces of work run: one protocol, four implementations.

The driver (`stats.driver`), the sweep and the tune hand their chunks or points to an `Executor`; they never
ask what is behind it. An executor says how many workers it has and how many XLA devices each of them uses,
maps a function over work items (results as they finish, in any order) and cancels what has not started.

- `InProcess`: this process, one item after another (what runs when no executor is given);
- `Futures`: a `concurrent.futures.Executor` (a process pool, `Client.get_executor()` of Dask);
- `Processes`: `workers` processes of this machine, spawned (each its own Python and JAX), each first running
  `initializer(index, workers)` (its devices, its cores); an interrupted map ends them at once;
- `Dask`: a `dask.distributed.Client` (the optional extra `jaxetc[cluster]`): the shared argument is sent to
  every worker once (`scatter`), a chunk of a worker that dies is recomputed (`retries`).

A new implementation is one class with `workers`, `devices_per_worker`, `map_unordered` and `cancel` (and
`persistent_workers` where its workers are this machine's and stay).
`as_executor(x)` accepts an `Executor`, a `concurrent.futures.Executor` or a Dask client, and refuses anything
else with a one-line error naming the argument. This module imports nothing of jaxetc but its errors.
"""

from __future__ import annotations

import abc
import concurrent.futures as cf
import os
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import InputError

__all__ = ["Executor", "InProcess", "Futures", "Processes", "Dask", "as_executor"]


class Executor(abc.ABC):
    """Runs `fn(shared, item)` for work items, wherever its workers are (the base class to extend)."""

    #: how many items run at once (a chunk size is chosen from it)
    workers: int = 1
    #: XLA devices each worker uses for a chunk (None: all of the worker's own)
    devices_per_worker: int | None = None
    #: whether the workers stay for the whole map (this machine's processes, which do not come and go): a task may
    #: then run long (optimize runs each worker's trials to the budget), else it is cut into batches
    persistent_workers: bool = False

    @abc.abstractmethod
    def map_unordered(self, fn: Callable[[Any, Any], Any], shared: Any, items: Iterable[Any]) -> Iterator[Any]:
        """`fn(shared, item)` for each item; yields the results as they finish (any order).

        Arguments:
            fn: a module-level function (picklable for executors in other processes).
            shared: the argument common to every item (sent once where the executor can).
            items: the per-item arguments.

        Returns:
            An iterator of the results. Closing it early (an exception in the consumer, Ctrl-C) cancels
            what has not started.
        """

    def cancel(self) -> None:  # noqa: B027 (optional: an executor with nothing queued has nothing to cancel)
        """Cancel what has not started (the default: nothing to cancel)."""


class InProcess(Executor):
    """This process, one item after another."""

    persistent_workers = True

    def map_unordered(self, fn, shared, items):
        for item in items:
            yield fn(shared, item)


class Futures(Executor):
    """A `concurrent.futures.Executor`: a process pool, a thread pool, Dask's `Client.get_executor()`."""

    def __init__(self, pool: cf.Executor, workers: int | None = None, devices_per_worker: int | None = None):
        self.pool = pool
        self.workers = max(1, int(workers or getattr(pool, "_max_workers", None) or 1))
        self.devices_per_worker = devices_per_worker
        self._futures: list[cf.Future] = []

    def map_unordered(self, fn, shared, items):
        futs = self._futures = [self.pool.submit(fn, shared, item) for item in items]
        try:
            for f in cf.as_completed(futs):
                yield f.result()
        finally:
            self.cancel()

    def cancel(self) -> None:
        for f in self._futures:
            f.cancel()


def _gone(p) -> bool:
    """Whether the worker process `p` has ended. Its exit code may stay unknown here: the pool's own thread may
    reap it first (`Process.is_alive` then says True until that thread records the code), so a process whose pid
    no longer exists has ended too. Reading `exitcode` reaps a child that has exited."""
    if p.exitcode is not None:
        return True
    try:
        os.kill(p.pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # it exists (not ours to signal)
        return False
    return False


def _wait_gone(procs, seconds: float) -> None:
    """Wait up to `seconds` until every process of `procs` has ended (`_gone` reaps those that are ours)."""
    deadline = time.monotonic() + seconds
    while not all(_gone(p) for p in procs) and time.monotonic() < deadline:
        time.sleep(0.01)


def _process_init(counter, workers, initializer):
    """The first thing a `Processes` worker runs: Ctrl-C is the parent's to handle (it ends the workers), then
    the caller's initializer with this worker's index."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    if initializer is not None:
        initializer(index, workers)


class Processes(Futures):
    """`workers` spawned processes of this machine. `initializer(index, workers)` (a module-level function) runs
    first in each, before anything imports JAX there: it sets the worker's XLA devices and its cores. Closing a map
    early (an exception, Ctrl-C in the parent) cancels what has not started and ends the workers (terminated, not
    waited for); `close()` ends them after a complete run."""

    persistent_workers = True

    def __init__(self, workers: int, initializer: Callable[[int, int], None] | None = None, devices_per_worker=1):
        import multiprocessing as mp
        import sys
        from multiprocessing import resource_tracker

        self.workers = max(1, int(workers))
        # the pool's queues are semaphores, which the resource tracker (a process of its own) cleans up after a
        # run cut short by Ctrl-C, with a warning on stderr: it is started with warnings off
        sys.warnoptions.append("ignore")
        try:
            resource_tracker.ensure_running()
        finally:
            sys.warnoptions.remove("ignore")
        ctx = mp.get_context("spawn")
        pool = cf.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=ctx,
            initializer=_process_init,
            initargs=(ctx.Value("i", 0), self.workers, initializer),
        )
        super().__init__(pool, self.workers, devices_per_worker)

    def map_unordered(self, fn, shared, items):
        try:
            yield from super().map_unordered(fn, shared, items)
        except BaseException:  # GeneratorExit included: a map closed early
            self.stop()
            raise

    def stop(self) -> None:
        """Cancel what has not started and end the worker processes now (Ctrl-C must not leave them running, nor
        make the exit wait for the work they are doing). The processes are taken before `shutdown`, which forgets
        them."""
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            try:
                p.terminate()
            except Exception:  # already gone
                pass
        # SIGTERM first; what is left after 3 s is killed, and waited for until it is gone
        _wait_gone(procs, 3.0)
        for p in procs:
            if not _gone(p):
                try:
                    p.kill()
                except Exception:  # already gone
                    pass
        _wait_gone(procs, 10.0)

    def close(self) -> None:
        """End the workers once their work is done."""
        self.pool.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, kind, *_):
        self.stop() if kind is not None else self.close()


class Dask(Executor):
    """A `dask.distributed.Client`: every worker process runs items on its own devices."""

    def __init__(self, client, devices_per_worker: int | None = None, retries: int = 3):
        self.client = client
        self.devices_per_worker = devices_per_worker
        self.retries = retries
        self._futures: list = []

    @property
    def workers(self) -> int:  # type: ignore[override]  # the cluster may grow or shrink
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def map_unordered(self, fn, shared, items):
        from distributed import as_completed  # the optional extra

        items = list(items)
        if not items:
            return
        # hash=False: a key of its own each map. Data scattered again under the key of data just released (the
        # same shared argument, one map after another: optimize's rounds) races with its release in the scheduler
        # and can hang the scatter for good (dask/distributed#8576; seen here: 47 min in a test until killed)
        remote = self.client.scatter(shared, broadcast=True, hash=False)
        self._futures = self.client.map(fn, [remote] * len(items), items, pure=False, retries=self.retries)
        try:
            for f in as_completed(self._futures):
                yield f.result()
        finally:
            self.cancel()

    def cancel(self) -> None:
        for f in self._futures:
            f.cancel()


def _is_dask_client(x) -> bool:
    return type(x).__module__.startswith("distributed") and hasattr(x, "scatter") and hasattr(x, "map")


def as_executor(x, what: str = "executor") -> Executor | None:
    """An `Executor` for `x`: None, an `Executor`, a `concurrent.futures.Executor` or a Dask client."""
    if x is None or isinstance(x, Executor):
        return x
    if isinstance(x, cf.Executor):
        return Futures(x)
    if _is_dask_client(x):
        return Dask(x, devices_per_worker=getattr(x, "_jaxetc_devices", None))
    raise InputError(
        f"{what}: expected a jaxetc.executors.Executor, a concurrent.futures.Executor or a "
        f"dask.distributed.Client, got {type(x).__name__} {x!r}"[:240]
    )
