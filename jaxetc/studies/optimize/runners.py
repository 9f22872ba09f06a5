"""The study opened (or resumed) and its trials run: in this process, in spawned worker processes (one XLA
device each) or as Dask tasks, all against the same storage."""

from __future__ import annotations

import os
import time
import warnings

from ...errors import InputError
from .objective import _Objective, _Repeated
from .sampler import _sampler
from .space import FIGURES
from .storage import _counted, _n_counted, _optuna, _public_url, _rdb


def _run_trials(url: str, name: str, budget: int, cfg: dict, devices=None, max_trials=None, on_trial=None) -> int:
    """Run trials of the study until it holds `budget` finished ones (or `max_trials` were run here). Returns
    the number of trials run here. The same code runs in this process, in a
    spawned worker and in a Dask task."""
    optuna = _optuna()
    storage = _rdb(url)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study = optuna.load_study(study_name=name, storage=storage, sampler=_sampler(cfg))
    objective = _Objective(cfg, devices)
    over = {"flag": False}
    nan = float("nan") if len(cfg["objective"]) == 1 else tuple(float("nan") for _ in cfg["objective"])

    def guarded(trial):
        # exact budget with several workers: a trial numbered past the budget (counting finished and running
        # trials before it) is given up, uncounted
        before = [
            t
            for t in study.get_trials(deepcopy=False)
            if t.number < trial.number and (_counted(t) or t.state == optuna.trial.TrialState.RUNNING)
        ]
        if len(before) >= budget:
            trial.set_user_attr("abandoned", "the budget was reached by other workers")
            over["flag"] = True
            return nan
        try:
            return objective(trial)
        except optuna.TrialPruned:
            raise
        except _Repeated:
            return nan
        except Exception as exc:  # a failed candidate with its reason (counted); the study goes on
            trial.set_user_attr(
                "reason", f"unexpected {type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
            )
            trial.set_user_attr("stage", "error")
            return nan

    n = 0
    while max_trials is None or n < max_trials:
        if _n_counted(study) >= budget:
            break
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            study.optimize(guarded, n_trials=1, catch=())
        n += 1
        if over["flag"]:
            break
        if on_trial is not None:
            on_trial(study)
    return n


def _open_study(url, name, cfg, force):
    """Create the study, or load it when it exists with the same arguments (a resumed run)."""
    optuna = _optuna()
    storage = _rdb(url)
    directions = [FIGURES[k] for k in cfg["objective"]]
    names = []
    try:
        names = [s.study_name for s in optuna.study.get_all_study_summaries(storage, include_best_trial=False)]
    except Exception:  # an empty database
        names = []
    if name in names:
        old = optuna.load_study(study_name=name, storage=storage)
        if old.user_attrs.get("jaxetc") != cfg or [d.name.lower() for d in old.directions] != directions:
            if not force:
                raise InputError(
                    f"--study: {name!r} in {_public_url(url)} was run with other arguments; rerun with those, "
                    "choose another --study, or pass --force to discard it"
                )
            optuna.delete_study(study_name=name, storage=storage)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study = optuna.create_study(
            storage=storage, study_name=name, directions=directions, load_if_exists=True, sampler=_sampler(cfg)
        )
    if "jaxetc" not in study.user_attrs:
        study.set_user_attr("jaxetc", cfg)
    return study


def _worker_env(index: int, workers: int):
    """Spawned worker `index` of `workers`: one XLA host device (set before JAX loads; the parent's device
    count is dropped), pinned to a core of its own where there are enough (`sim.jaxconf.pin_process`)."""
    os.environ["JAXETC_NO_HOST_DEVICES"] = "1"
    from ...sim import jaxconf  # configures nothing: the first run does, after the flags below (XLA reads them then)

    os.environ["XLA_FLAGS"] = jaxconf.xla_flags(None)
    jaxconf.pin_process(jaxconf.worker_cores(index, workers))


def _worker_main(url, name, budget, cfg, index=0, workers=1):
    _worker_env(index, workers)
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the workers (SIGTERM)
    try:
        _run_trials(url, name, budget, cfg, devices=1)
    except BaseException as exc:  # one line, as the command line's errors; the parent reports the exit code
        import sys

        sys.stderr.write(
            f"jaxetc: optimize worker {os.getpid()}: {type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}\n"
        )
        sys.exit(1)


def _task(url, name, budget, cfg, batch):
    """One Dask task: a batch of trials against the shared storage."""
    return _run_trials(url, name, budget, cfg, devices=1, max_trials=batch)


def _poll(study, bar, procs_alive, period=0.5):
    while procs_alive():
        bar.update_to(_n_counted(study))
        time.sleep(period)
    bar.update_to(_n_counted(study))


def _run_local(url, name, budget, cfg, workers, bar, study):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    procs = [
        ctx.Process(target=_worker_main, args=(url, name, budget, cfg, i, workers), daemon=True) for i in range(workers)
    ]
    try:
        for p in procs:
            p.start()
        _poll(study, bar, lambda: any(p.is_alive() for p in procs))
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
    codes = [p.exitcode for p in procs]
    return codes


def _run_cluster(url, name, budget, cfg, client, bar, study, workers):
    n = workers or max(1, len(client.scheduler_info().get("workers", {})))
    left = budget - _n_counted(study)
    batch = max(1, -(-left // (4 * n)))
    futs = [
        client.submit(
            _task, url, name, budget, cfg, batch, pure=False, key=f"jaxetc-optimize-{name}-{i}-{time.time_ns()}"
        )
        for i in range(n)
    ]
    try:
        while True:
            pending = [f for f in futs if not f.done()]
            bar.update_to(_n_counted(study))
            if not pending:
                if _n_counted(study) >= budget:
                    break
                if all(f.status == "finished" and f.result() == 0 for f in futs):
                    break  # no task could run a trial (all over budget)
                failed = [f for f in futs if f.status == "error"]
                if failed and len(failed) == len(futs):
                    exc = failed[0].exception()
                    raise InputError(
                        f"--cluster: every task failed ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
                    )
                futs = [
                    client.submit(
                        _task,
                        url,
                        name,
                        budget,
                        cfg,
                        batch,
                        pure=False,
                        key=f"jaxetc-optimize-{name}-{i}-{time.time_ns()}",
                    )
                    for i in range(n)
                ]
            time.sleep(0.5)
    finally:
        for f in futs:
            f.cancel()
    bar.update_to(_n_counted(study))
