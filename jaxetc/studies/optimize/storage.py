"""The study's RDB storage: its URL, Optuna (the optional extra), SQLite locks waited for in Python, the trials
that count against the budget and the recovery of trials a killed run left behind."""

from __future__ import annotations

import re
import time
import warnings
from pathlib import Path

from ...errors import InputError

HEARTBEAT_S = 2  # a running trial records a heartbeat this often (seconds) ...


GRACE_S = 10  # ... and is failed (then retried) when its last heartbeat is older than this


MAX_RETRIES = 3  # an interrupted trial is retried at most this many times


STUDY = "optimize"


def default_storage(out) -> str:
    """The study's SQLite file beside the output file: `<dir>/<stem>.optuna.db`."""
    p = Path(out).resolve()
    return "sqlite:///" + str(p.with_name(p.stem + ".optuna.db"))


def _is_sqlite(url: str) -> bool:
    return url.startswith("sqlite:")


def _public_url(url: str) -> str:
    """The storage URL without a password (it is written into the design document)."""
    return re.sub(r"://([^:/@]+):[^@/]*@", r"://\1:***@", url)


def _check_storage(url) -> str:
    if not isinstance(url, str) or "://" not in url:
        raise InputError(
            f"--storage: expected a database URL (sqlite:///FILE, postgresql://..., mysql://...), got {url!r}"
        )
    if _is_sqlite(url):
        path = url.split(":///", 1)[-1] if ":///" in url else ""
        if not path or path == ":memory:":
            raise InputError(
                f"--storage: expected a SQLite file (sqlite:///FILE); an in-memory database cannot be resumed or shared, got {url!r}"
            )
        parent = Path(path).parent
        if not parent.is_dir():
            raise InputError(f"--storage: the directory {parent} does not exist")
    return url


def _optuna():
    try:
        import optuna
    except ImportError:
        raise InputError("optimize: needs the optional extra jaxetc[search] (pip install 'jaxetc[search]')") from None
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # the progress bar is jaxetc's
    return optuna


def _new_constraints() -> bool:
    """Optuna's constraint mechanism: `Trial.set_constraint` from Optuna 5, `constraints_func` before."""
    return hasattr(_optuna().trial.Trial, "set_constraint")


SQLITE_BUSY_S = 120  # how long a SQLite storage locked by another process is waited for


def _wait_for_sqlite(url: str, wait_s: float = SQLITE_BUSY_S, poll_s: float = 0.2) -> None:
    """Wait, in Python, until no other process holds a lock on a SQLite storage (`BEGIN IMMEDIATE` succeeds), for at
    most `wait_s`: SQLite's own busy timeout waits in C, where Ctrl-C is not seen until it ends; here each try waits
    `poll_s` at most, so Ctrl-C stops the wait at once. Then the storage is opened (its own timeout covers the short
    locks of a study's other workers)."""
    import sqlite3

    path = url.split(":///", 1)[-1]
    if not Path(path).is_file():
        return
    t0 = time.monotonic()
    said = False
    while True:
        try:
            con = sqlite3.connect(path, timeout=poll_s, isolation_level=None)
            try:
                con.execute("BEGIN IMMEDIATE")
                con.execute("ROLLBACK")
                return
            finally:
                con.close()
        except sqlite3.DatabaseError as exc:
            if "locked" not in str(exc) and "busy" not in str(exc):
                return  # not a lock: the storage's own opening reports it
        waited = time.monotonic() - t0
        if waited >= wait_s:
            raise InputError(
                f"--storage: {_public_url(url)} has been locked by another process for {wait_s:g} s; try again when "
                "it is released"
            )
        if not said and waited >= 1.0:
            from ...progress import note

            note(f"waiting for {_public_url(url)}, locked by another process (at most {wait_s:g} s; Ctrl-C stops)")
            said = True
        time.sleep(poll_s)


def _rdb(url: str):
    optuna = _optuna()
    if _is_sqlite(url):
        _wait_for_sqlite(url)
    kw = {"connect_args": {"timeout": SQLITE_BUSY_S}} if _is_sqlite(url) else {"pool_pre_ping": True}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # heartbeat_interval is "experimental" in Optuna
            return optuna.storages.RDBStorage(
                url, engine_kwargs=kw, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S
            )
    except ImportError as exc:  # a database driver that is not installed (psycopg2, pymysql)
        raise InputError(f"--storage: {url.split(':', 1)[0]} needs a driver that is not installed ({exc})") from None
    except Exception as exc:
        raise InputError(
            f"--storage: cannot open {_public_url(url)} ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
        ) from None


_COUNTED_FAIL = "reason"  # a FAIL trial with this user attribute is a finished candidate (counted)


def _counted(t) -> bool:
    from optuna.trial import TrialState

    return t.state in (TrialState.COMPLETE, TrialState.PRUNED) or (
        t.state == TrialState.FAIL and _COUNTED_FAIL in t.user_attrs
    )


def _n_counted(study) -> int:
    return sum(1 for t in study.get_trials(deepcopy=False) if _counted(t))


def _fail_stale(study):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "experimental" in Optuna
        _optuna().storages.fail_stale_trials(study)


def _recover(study) -> dict:
    """Fail the trials a killed run left RUNNING (heartbeat older than GRACE_S) and enqueue a retry, with the
    same parameters, of every interrupted trial (FAIL without a reason) that has none yet."""
    optuna = _optuna()
    TS = optuna.trial.TrialState
    running = [t for t in study.get_trials(deepcopy=False) if t.state == TS.RUNNING]
    if running:
        # a trial of a killed run looks alive until its heartbeat is stale: wait that long once
        deadline = time.time() + GRACE_S + HEARTBEAT_S
        while time.time() < deadline:
            _fail_stale(study)
            if not any(t.state == TS.RUNNING for t in study.get_trials(deepcopy=False)):
                break
            time.sleep(0.5)
        _fail_stale(study)
    trials = study.get_trials(deepcopy=False)
    retried = {t.user_attrs.get("retry_of") for t in trials if "retry_of" in t.user_attrs}
    n = 0
    for t in trials:
        if (
            t.state == TS.FAIL
            and not _counted(t)
            and "abandoned" not in t.user_attrs
            and t.number not in retried
            and int(t.user_attrs.get("retries", 0)) < MAX_RETRIES
        ):
            study.enqueue_trial(
                dict(t.params), user_attrs={"retry_of": t.number, "retries": int(t.user_attrs.get("retries", 0)) + 1}
            )
            n += 1
    return {"retried": n, "still_running": sum(1 for t in study.get_trials(deepcopy=False) if t.state == TS.RUNNING)}
