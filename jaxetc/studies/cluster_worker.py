"""What runs in the worker processes of a local cluster (`studies.cluster`, `--cluster local:N`); imported
only where dask.distributed is installed (the optional extra jaxetc[cluster])."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin


class PinCores(WorkerPlugin):
    """In a local worker: ignores Ctrl-C (the client stops the workers, `studies.cluster._Local`), and keeps
    the threads of worker `name` (0..n-1) on the cores `cores[name]` (computed by the client from its own
    cores, `sim.jaxconf.worker_cores`; None: not pinned). Registered before any chunk runs, so XLA's
    threads, which the first chunk starts, inherit it; the scheduler gives it to a worker that the nanny
    restarted after a crash too. Without it (or with `JAXETC_NO_PIN=1`) each worker's XLA thread pool
    spreads over all cores."""

    name = "jaxetc-pin-cores"

    def __init__(self, cores: dict):
        self.cores = {int(k): (set(v) if v else None) for k, v in cores.items()}

    def setup(self, worker):
        import signal
        import threading

        from ..sim import jaxconf

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            index = int(worker.name)
        except (TypeError, ValueError):  # not a worker of a LocalCluster
            return
        jaxconf.pin_process(self.cores.get(index))
