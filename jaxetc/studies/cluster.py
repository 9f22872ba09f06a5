"""Scale out on a Dask cluster (the optional extra `jaxetc[cluster]`: dask.distributed).

Nothing of the kernel is rewritten for the cluster: each worker process runs the same JAX engine on its own
devices (its cores or its GPUs) for the chunks it is given (`stats.driver.run_chunk`), and the client merges
their partial results exactly, in chunk order (`stats.driver`). Fault tolerance is the engine's: the
scheduler recomputes the chunks of a worker that dies.

- `connect("tcp://host:8786")`: a running scheduler (any Dask deployment: `dask scheduler` and `dask worker`
  on each machine, dask-jobqueue on SLURM, dask-kubernetes); `connect("local:N")`: a `LocalCluster` of N
  worker processes started here (each with `cores // N` XLA host devices, pinned to as many cores of
  its own) and stopped at the end.
- `cluster_client(address)`: the same as a `jaxetc.executors.Dask` executor, for the driver, the sweep, the tune.
"""

from __future__ import annotations

import contextlib
import os

from ..errors import InputError
from ..executors import Dask
from ..sim.jaxconf import cores, xla_flags

__all__ = ["connect", "cluster_client", "require"]


def require(what: str = "--cluster"):
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError(f"{what}: needs the optional extra jaxetc[cluster] (pip install 'jaxetc[cluster]')") from None


def _worker_env(n: int) -> dict:
    """The environment of the workers of a local cluster of `n` processes: each sees `cores // n` XLA host
    devices (this process's device count replaced) and is pinned to as many cores of its own
    (`cluster_worker.PinCores`): two unpinned workers on two cores, or with two devices each, were slower
    than one process at 1e5 conditions; pinned, with one device each, a little faster (README "Scaling
    out: a Dask cluster" has the measurements)."""
    return {"XLA_FLAGS": xla_flags(_devices_of_worker(n)), "JAXETC_WORKER": "1"}


def _devices_of_worker(n: int) -> int:
    return 1 if os.environ.get("JAXETC_NO_HOST_DEVICES") else max(1, cores() // n)


def _block_sigint() -> bool:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        return False
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    return True


def _unblock_sigint(blocked: bool) -> None:
    if blocked:
        import signal

        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


class _IgnoringSigint:
    """`with _IgnoringSigint():` the processes multiprocessing spawns meanwhile (Dask's workers and nannies, the
    resource tracker) start with SIGINT ignored: their interpreter is run through a two-line shell script that sets
    the disposition before it execs Python (an ignored signal stays ignored across exec, and Python started so installs
    no KeyboardInterrupt). Blocking SIGINT here was not enough: the workers are spawned from Dask's loop thread, with
    its signal mask, and a Ctrl-C to the process group while they imported printed their tracebacks. This process's
    own handling of Ctrl-C is unchanged."""

    def __enter__(self):
        import shlex
        import tempfile
        from multiprocessing import spawn

        self.exe = spawn.get_executable()
        self.dir = None
        if os.name != "posix" or not os.path.exists("/bin/sh"):
            return self
        self.dir = tempfile.mkdtemp(prefix="jaxetc-worker-")
        path = os.path.join(self.dir, "python")
        with open(path, "w") as f:
            # the resource tracker, interrupted with the workers still starting, cleans up their semaphores: its
            # warning that it does so ("leaked semaphore objects") is noise after a Ctrl-C
            f.write(
                f"#!/bin/sh\ntrap '' INT\nexec {shlex.quote(os.fsdecode(self.exe))} "
                f'-W ignore::UserWarning:multiprocessing.resource_tracker "$@"\n'
            )
        os.chmod(path, 0o700)
        spawn.set_executable(path)
        return self

    def __exit__(self, *exc):
        import shutil
        from multiprocessing import spawn

        spawn.set_executable(self.exe)
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
        return False


class _Local:
    """A LocalCluster and its client, closed together."""

    def __init__(self, n: int):
        from distributed import Client, LocalCluster

        from ..sim.jaxconf import worker_cores
        from .cluster_worker import PinCores

        self.client = None
        # the workers do not take Ctrl-C: a terminal sends it to the whole process group, and a worker or its
        # nanny process interrupted that way printed its tracebacks beside ours (the client stops them). SIGINT
        # is blocked in this thread while the cluster starts: the threads and processes started meanwhile
        # inherit the mask (the plugin ignores it in workers started later); a Ctrl-C pressed meanwhile is
        # delivered here when the block ends
        blocked = _block_sigint()
        try:
            with _IgnoringSigint():
                self.cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    env=_worker_env(n),
                    silence_logs=40,
                )
        finally:
            _unblock_sigint(blocked)
        try:
            self.client = Client(self.cluster)
            # the cores of each worker, from this process's: a worker pinned already never splits its own again
            self.client.register_plugin(PinCores({i: worker_cores(i, n) for i in range(n)}))
        except BaseException:
            self.close()
            raise

    def close(self, fast: bool = False):
        """Stop the workers and the scheduler; `fast` (an interrupted run): the worker processes are killed
        first, so that the process ends within a second or two instead of waiting for them to finish a chunk."""
        if fast:
            import signal

            for nanny in list(getattr(self.cluster, "workers", {}).values()):
                pid = getattr(nanny, "pid", None)
                if pid:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except OSError:
                        pass
        import logging

        if fast:  # what Dask logs of the workers killed here ("Batched Comm Closed" and its traceback) is noise
            logging.disable(logging.CRITICAL)
        try:
            if self.client is not None:
                self.client.close(**({"timeout": 5} if fast else {}))
        finally:
            try:
                self.cluster.close(**({"timeout": 5} if fast else {}))
            finally:
                if fast:
                    logging.disable(logging.NOTSET)


@contextlib.contextmanager
def cluster_client(address):
    """`with cluster_client(address) as executor:` a `jaxetc.executors.Dask` on a client for `address` (None when
    `address` is empty; its `client` is the Dask client), and the local cluster it started closed at the end. Each
    worker of a local cluster sees `cores // N` devices of its own, which is what a chunk uses there."""
    if not address:
        yield None
        return
    client, owned = connect(address)
    fast = True
    try:
        yield Dask(client)
        fast = False
    finally:
        if owned is not None:
            owned.close(fast=fast)  # fast where the body raised (Ctrl-C, an error): nothing more is needed of them


CONNECT_S = 20.0  # the scheduler must answer within this


def connect(address: str):
    """`(client, owned)`: a Dask client for `address`, and what to close afterwards (None for a cluster that
    was already running)."""
    require()
    from .. import checks

    address = checks.cluster_address(address)
    if address.startswith("local:"):
        loc = _Local(checks.positive_int(address.split(":", 1)[1].strip(), "--cluster local:N"))
        return loc.client, loc
    import threading

    from distributed import Client

    box = {}

    def make():
        try:
            box["client"] = Client(address, timeout=f"{CONNECT_S:g}s")
        except BaseException as exc:  # noqa: BLE001 (reported below, in the caller's thread)
            box["error"] = exc

    # Dask's own timeout does not cover a peer that accepts the connection and never answers as a scheduler
    # (an HTTP server: the handshake waits for ever), nor one whose reply is not Dask's (a frame length of
    # 3 EiB: MemoryError); both are "no scheduler there"
    t = threading.Thread(target=make, name="jaxetc-connect", daemon=True)
    t.start()
    t.join(1.5 * CONNECT_S)
    if t.is_alive():
        raise InputError(f"--cluster: no Dask scheduler answered at {address} within {1.5 * CONNECT_S:g} s")
    exc = box.get("error")
    if exc is not None:
        if isinstance(exc, KeyboardInterrupt):
            raise exc
        why = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}" if str(exc) else type(exc).__name__
        raise InputError(f"--cluster: cannot reach a Dask scheduler at {address} ({why})") from None
    return box["client"], None
