"""The study opened (or resumed) and its trials run: in this process, or as tasks of an executor
(`jaxetc.executors`: spawned local processes of one XLA device each, or a Dask cluster's workers), all against
the same storage."""

from __future__ import annotations

import os
import warnings

from ...errors import InputError
from .objective import _Objective, _Repeated
from .sampler import _sampler
from .space import FIGURES
from .storage import _counted, _n_counted, _optuna, _public_url, _rdb


def _one_line(exc: BaseException, limit: int = 300) -> str:
    """An exception as one line: its type and the first line of its message, cut at `limit` characters."""
    text = str(exc).splitlines()
    return f"{type(exc).__name__}: {text[0][:limit] if text else ''}"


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
            trial.set_user_attr("reason", f"unexpected {_one_line(exc)}")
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


def _task(shared, batch):
    """One executor task: trials against the shared storage, `batch` of them (None: until the budget is reached).
    Returns how many ran here, or the reason it failed (one line), so that the caller sees every task's end."""
    url, name, budget, cfg = shared
    try:
        return {"ran": _run_trials(url, name, budget, cfg, devices=1, max_trials=batch)}
    except Exception as exc:
        return {"error": _one_line(exc)}


def _polled(study, bar, period=0.5):
    """Start updating `bar` with the study's counted trials every `period` seconds (the trials run elsewhere);
    returns the function that stops it."""
    import threading

    done = threading.Event()

    def poll():
        while not done.wait(period):
            try:
                bar.update_to(_n_counted(study))
            except Exception:  # the storage busy for a moment: the next poll
                pass

    t = threading.Thread(target=poll, daemon=True, name="jaxetc-optimize-progress")
    t.start()

    def stop():
        done.set()
        t.join(timeout=5)
        bar.update_to(_n_counted(study))

    return stop


def run_on(executor, url, name, budget, cfg, bar, study, what="--cluster", tasks=None) -> None:
    """Trials on `executor`'s workers (a `jaxetc.executors.Executor`: spawned local processes, a Dask cluster)
    until the study holds `budget` counted ones: each round `tasks` tasks (default one a worker), each task a batch of trials (a
    quarter of what is left over the workers, so that a worker that is lost costs little; None, until the
    budget, where the executor's workers stay, `persistent_workers`: this machine's processes). A round
    in which every task failed is an error naming the first reason; a round cut short by a lost worker
    process ends, and the caller recovers its trial and runs the next."""
    from concurrent.futures.process import BrokenProcessPool

    stop = _polled(study, bar)
    try:
        while _n_counted(study) < budget:
            n = tasks or max(1, executor.workers)
            left = budget - _n_counted(study)
            batch = None if executor.persistent_workers else max(1, -(-left // (4 * n)))
            try:
                ends = list(executor.map_unordered(_task, (url, name, budget, cfg), [batch] * n))
            except BrokenProcessPool:  # a worker killed: its trial is retried by the caller's recovery
                return
            errors = [e["error"] for e in ends if "error" in e]
            if len(errors) == len(ends) and _n_counted(study) < budget:
                raise InputError(f"{what}: every worker's trials failed ({errors[0]})")
            if batch is None or sum(e.get("ran", 0) for e in ends) == 0:
                return  # to the budget already, or no task could run a trial (all over budget)
    finally:
        stop()
