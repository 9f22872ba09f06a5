"""The executor protocol: a new implementation is one class, and the driver gives it the same results.

Chunks run through an executor in this process (the same arithmetic, the same devices) must give results
identical to the driver's own loop, bit for bit, at the same chunk size; executors elsewhere are compared in
test_cluster with the bounds of another batch width.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import jaxetc
from jaxetc.executors import Executor, Futures, InProcess, as_executor

N, CHUNK, H = 96, 32, 2.0


class Reversed(Executor):
    """A user's executor: runs the items in reverse order (the driver merges in chunk order whatever the order)."""

    workers = 3

    def __init__(self):
        self.seen = []

    def map_unordered(self, fn, shared, items):
        for item in reversed(list(items)):
            self.seen.append(item)
            yield fn(shared, item)


def _run(**kw):
    return jaxetc.monte_carlo("paper-21b", samples=N, horizon=H, seed=3, chunk_size=CHUNK, **kw)


@pytest.fixture(scope="module")
def reference():
    return _run()


def _same(a, b):
    assert a.rows.keys() == b.rows.keys()
    for k in a.rows:
        np.testing.assert_array_equal(a.rows[k], b.rows[k], err_msg=k)
    assert a.figures == b.figures


@pytest.mark.parametrize(
    "make", [Reversed, InProcess, lambda: Futures(ThreadPoolExecutor(2))], ids=["user", "inprocess", "threads"]
)
def test_an_executor_gives_the_drivers_results(reference, make):
    ex = make()
    r = _run(executor=ex)
    _same(reference, r)
    if isinstance(ex, Reversed):
        assert ex.seen == [2, 1, 0]  # its own order; merged in chunk order all the same
    if isinstance(ex, Futures):
        ex.pool.shutdown()


def test_the_chunk_size_follows_the_executors_workers():
    r = jaxetc.monte_carlo("paper-21b", samples=N, horizon=0.2, executor=Reversed())
    from jaxetc.stats.driver import cluster_chunk

    assert r.meta["chunk_size"] == cluster_chunk(N, Reversed.workers)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"executor": "x"}, r"executor: expected a jaxetc\.executors\.Executor"),
        ({"client": "tcp://127.0.0.1:8786"}, r"client: expected a jaxetc\.executors\.Executor"),
        ({"executor": 3}, r"executor: expected .* got int 3"),
        ({"max_steps": 0}, r"max_steps: expected a positive integer"),
    ],
)
def test_api_misuse_is_one_input_error(kw, match):
    with pytest.raises(jaxetc.InputError, match=match):
        jaxetc.monte_carlo("paper-21b", samples=8, horizon=0.2, **kw)


def test_as_executor_passes_executors_through():
    ex = InProcess()
    assert as_executor(ex) is ex and as_executor(None) is None
    pool = ThreadPoolExecutor(2)
    try:
        f = as_executor(pool)
        assert isinstance(f, Futures) and f.workers == 2
    finally:
        pool.shutdown()


def _index_and_pid(_shared, item):
    import os

    return item, int(os.environ["JAXETC_TEST_WORKER"]), os.getpid()


def _set_index(index, workers):
    import os

    os.environ["JAXETC_TEST_WORKER"] = f"{index}"


def _sleep_then_pid(_shared, item):
    import os
    import time

    if item:
        time.sleep(60)
    return os.getpid()


def test_processes_run_their_initializer_once_each_with_its_index():
    from jaxetc.executors import Processes

    with Processes(2, _set_index) as ex:
        got = sorted(ex.map_unordered(_index_and_pid, None, range(6)))
    assert [g[0] for g in got] == list(range(6))
    assert {g[1] for g in got} <= {0, 1}  # an index of its own per process, 0 and 1
    by_pid = {}
    for _, index, pid in got:
        by_pid.setdefault(pid, set()).add(index)
    assert all(len(v) == 1 for v in by_pid.values()) and len({min(v) for v in by_pid.values()}) == len(by_pid)


def test_processes_are_ended_at_once_when_the_consumer_stops():
    import os
    import time

    from jaxetc.executors import Processes

    ex = Processes(2)
    it = ex.map_unordered(_sleep_then_pid, None, [0, 1, 1])
    pid = next(it)  # one task finished; two sleep for a minute
    procs = list(ex.pool._processes.values())
    t0 = time.perf_counter()
    it.close()  # as an exception or Ctrl-C in the consumer does
    assert time.perf_counter() - t0 < 20

    def gone(p):  # its exit code known, or its pid gone (the pool's thread may have reaped it first)
        if p.exitcode is not None:
            return True
        try:
            os.kill(p.pid, 0)
        except ProcessLookupError:
            return True
        return False

    assert all(gone(p) for p in procs) and pid != os.getpid()


def _echo(shared, item):
    return item


@pytest.mark.slow  # a spawned worker imports jaxetc and solves two designs
def test_a_sweep_leaves_the_callers_executor_open():
    """A study given an executor leaves it open (the caller's to close): a `Processes` of the caller runs more
    work after the sweep (closed, it would refuse new work)."""
    from jaxetc.executors import Processes
    from jaxetc.studies import sweep as S

    with Processes(1) as ex:
        rows = S.sweep("donkers2012", [(1.0, 1.0, 1.0, 0.0), (1.0, 0.0, 0.0, 1e4)], samples=8, horizon=0.5, executor=ex)
        assert len(rows) == 2
        assert list(ex.map_unordered(_echo, None, [7])) == [7]


def test_persistent_workers_is_what_the_executor_says():
    # optimize runs a task to the budget on workers that stay, in batches elsewhere (studies/optimize/runners.py)
    assert InProcess().persistent_workers and not Reversed().persistent_workers
    assert not Futures(ThreadPoolExecutor(1)).persistent_workers
