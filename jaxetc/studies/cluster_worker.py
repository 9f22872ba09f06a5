"""What runs in the worker processes of a local cluster (`studies.cluster`, `--cluster local:N`); imported
only where dask.distributed is installed (the optional extra jaxetc[cluster])."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin


class PinCores(WorkerPlugin):
    """Local worker `name` (0..n-1) keeps its threads on cores of its own (`sim.jaxconf.worker_cores`).
    Registered before any chunk runs, so XLA's threads, which the first chunk starts, inherit it; the
    scheduler gives it to a worker that the nanny restarted after a crash too. Without it (or with
    `JAXETC_NO_PIN=1`) each worker's XLA thread pool spreads over all cores."""

    name = "jaxetc-pin-cores"

    def __init__(self, n: int):
        self.n = int(n)

    def setup(self, worker):
        from ..sim import jaxconf

        try:
            index = int(worker.name)
        except (TypeError, ValueError):  # not a worker of a LocalCluster
            return
        jaxconf.pin_process(jaxconf.worker_cores(index, self.n))
