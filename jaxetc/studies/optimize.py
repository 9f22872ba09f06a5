"""`optimize`: a design search with the simulator in the loop (Optuna), every candidate certified.

The paper chooses a design by a proxy: the weights `lambda` of problem (19)/(21) on `(mu, alpha, beta, eps)`.
`optimize` searches the certified design space for what the user asks, measured by Monte Carlo, under the
same guarantee (Theorem 1's condition (8) with `T < MASP` (15), checked in float64 for every candidate).

A candidate (one Optuna trial) is
1. the LMIs (9), (10), (17) of Theorem 1 with weights `(1, l2, l3, l4)` (the minimiser of (19)/(21) depends
   on the ratios of the weights only, so `l1 = 1`; `l2`, `l3` log-uniform in `WEIGHT_RANGE`, problem (19)
   `l4 = 0` or (21) with `l4` log-uniform in `L4_RANGE`), solved at the time scale `s` (relative to the
   plant's own, `jaxetc.design.timescale`: log-uniform in `TIME_SCALE_RANGE`, the range of
   `time_scale="auto"`); only its controller, from (11), is kept (the co-designed trigger need not certify);
2. the trigger of (8) for that controller at `eps1 = eps1_rel * mu0` with the smallest `mu`
   (`jaxetc.emulate`: polishing and tuning as one knob), `mu0` the smallest `mu` of (8) as `eps1 -> 0`
   (so `eps1_rel`, log-uniform in `EPS1_RANGE`, is the relative threshold of (14) up to the growth of `mu`),
   and the dwell time `T = (1 - t_safety) MASP(sqrt(mu), L)` (15), just below the MASP;
3. its float64 certificate (`design.certificate`: (8) with its `P`, `A1` Hurwitz, `T < MASP`, independent of
   the solver's status); a candidate that cannot be built or certified (the closed loop not stable, the LMIs
   infeasible, a solver failure, an uncertified trigger) is a PRUNED trial with its reason in the user
   attribute `reason`, and is never returned;
4. when the certified `T` already violates a constraint on `T`, the candidate is pruned without simulation
   (the violation is recorded); otherwise a Monte Carlo run on the SAME initial conditions for every trial
   (common random numbers: `samples` conditions of the ball of `radius`, `seed`) gives the figures
   `FIGURES`; constraints are compared on their Monte Carlo means, through Optuna's constraint mechanism
   (`Trial.set_constraint`; `constraints_func` before Optuna 5) with normalised violations, so that the
   sampler learns how far a candidate is from feasible (a figure not measured counts `UNKNOWN_VIOLATION`, a
   candidate without a certified design as infeasible as can be).
A trial that draws the very parameters of a finished one (NSGA-II does) copies its outcome.

The search: Optuna's TPE sampler for one objective (`maximize`), NSGA-II for two (`pareto`), seeded per
trial (the sampler is rebuilt for each trial from the seed and the number of finished trials, so that a
resumed study draws exactly what the uninterrupted one would have). The winner (the best feasible trial;
for `pareto`, every non-dominated feasible trial) is re-evaluated on fresh initial conditions (`seed + 1`,
`FRESH_FACTOR` times the samples): that evaluation, not the search's, is what is reported (no selection
bias), beside the paper's printed designs evaluated on the same conditions.

Storage and resumption. The study lives in an RDB storage (a SQLite file by default; a database URL such as
`postgresql://...` lets processes on several machines share it). The budget `trials` counts the finished
trials of the study (complete, pruned, and failed with a reason); a rerun with the same arguments resumes:
trials left RUNNING by a killed run are failed once their heartbeat is `GRACE_S` seconds old and retried with
the same parameters (a Ctrl-C fails the running trial at once, retried likewise), nothing finished is lost or
repeated. Workers: `workers` local processes (spawned, one XLA device each) or tasks on a Dask cluster run
batches of trials against the same storage.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import socket
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .. import checks
from ..document import Design
from ..errors import InputError, JaxetcError

__all__ = [
    "optimize",
    "OptimizeResult",
    "Constraint",
    "parse_constraint",
    "parse_pareto",
    "FIGURES",
    "candidate",
    "DEFAULT_TRIALS",
    "default_storage",
]

# figure -> the direction in which it is better
FIGURES = {
    "T": "maximize",
    "tau_avg": "maximize",
    "tau_min": "maximize",
    "cost": "minimize",
    "cost_ratio": "minimize",
    "decay_rate": "minimize",
}
MAXIMIZABLE = ("tau_avg", "tau_min", "T")

# The search space (relative to l1 = 1 and to the plant's own time scale); SPACE names it in the study.
WEIGHT_RANGE = (1e-4, 1e4)  # l2, l3
L4_RANGE = (1e-4, 1e6)  # l4 of problem (21)
TIME_SCALE_RANGE = (1e-2, 1e1)  # = jaxetc.design.timescale.AUTO_RANGE
EPS1_RANGE = (1e-4, 1e2)  # eps1 / mu0
EPS1_FLOOR = 1e-8  # mu0 is the smallest mu of (8) at eps1 = EPS1_FLOOR * mu of the co-design
SPACE = "l2,l3:log[1e-4,1e4]; l4:0|log[1e-4,1e6]; s:log[1e-2,1e1]; eps1/mu0:log[1e-4,1e2]"
# the dynamic rule's own parameters (rule="dynamic", jaxetc/rules/dynamic.py), searched with the design
LAM_RANGE = (1e-2, 1e2)  # lam (1/s)
THETA_RANGE = (1e-2, 1e3)  # theta
RULES = ("rule14", "dynamic")
DYNAMIC_SPACE = "; lam:log[1e-2,1e2]; theta:log[1e-2,1e3]"

DEFAULT_TRIALS = 800
DEFAULT_SAMPLES = 100
FRESH_FACTOR = 10
HEARTBEAT_S = 2  # a running trial records a heartbeat this often (seconds) ...
GRACE_S = 10  # ... and is failed (then retried) when its last heartbeat is older than this
MAX_RETRIES = 3  # an interrupted trial is retried at most this many times
PAPER = ("paper-19", "paper-21a", "paper-21b")
STUDY = "optimize"


# --------------------------------------------------------------------------------------------------
# arguments


@dataclasses.dataclass(frozen=True)
class Constraint:
    """`name op bound` on the Monte Carlo mean of a figure (`T` is the design's own)."""

    name: str
    op: str
    bound: float

    def __str__(self) -> str:
        return f"{self.name}{self.op}{self.bound:g}"

    def holds(self, value) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return {"<=": value <= self.bound, ">=": value >= self.bound, "<": value < self.bound, ">": value > self.bound}[
            self.op
        ]

    def violation(self, value) -> float:
        """How far `value` is from meeting the constraint, relative to the bound (<= 0: met), as Optuna's
        constraint value."""
        if value is None or not math.isfinite(value):
            return 1e6
        scale = abs(self.bound) if self.bound != 0 else 1.0
        v = (value - self.bound) / scale if self.op in ("<=", "<") else (self.bound - value) / scale
        if not self.holds(value):
            v = max(v, 1e-12)  # a strict inequality met with equality is a violation
        elif v > 0:
            v = 0.0
        return float(v)


_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z_0-9]*)\s*(<=|>=|<|>)\s*(\S+)\s*$")


def parse_constraint(text, what: str = "--constraint") -> Constraint:
    """`"T>=0.07"`, `"cost<=3700"`, `"decay_rate<=-0.2"`: a figure of `FIGURES`, an operator `<=`, `>=`,
    `<`, `>`, and a finite number."""
    if isinstance(text, Constraint):
        return text
    m = _CONSTRAINT.match(str(text))
    if not m:
        raise InputError(
            f"{what}: expected NAME<=VALUE or NAME>=VALUE (NAME one of {', '.join(FIGURES)}), got {text!r}"
        )
    name, op, value = m.groups()
    if name not in FIGURES:
        raise InputError(f"{what}: unknown figure {name!r} in {text!r} (expected one of {', '.join(FIGURES)})")
    try:
        bound = checks.finite_number(value, what)
    except InputError:
        raise InputError(f"{what}: expected a finite number after {op!r} in {text!r}, got {value!r}") from None
    return Constraint(name, op, bound)


def parse_pareto(text, what: str = "--pareto") -> tuple:
    """`"tau_avg,cost"`: two distinct figures, each improved in its own direction (`FIGURES`)."""
    if isinstance(text, (list, tuple)):
        parts = [str(p).strip() for p in text]
    else:
        parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2 or not all(parts):
        raise InputError(f"{what}: expected two figures A,B (e.g. tau_avg,cost), got {text!r}")
    bad = [p for p in parts if p not in FIGURES]
    if bad:
        raise InputError(f"{what}: unknown figure {bad[0]!r} (expected two of {', '.join(FIGURES)})")
    if parts[0] == parts[1]:
        raise InputError(f"{what}: expected two different figures, got {text!r}")
    return tuple(parts)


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


# --------------------------------------------------------------------------------------------------
# one candidate


def _plant_from(cfg):
    from ..document import plant_from_dict

    return plant_from_dict(cfg["plant"])


def candidate(plant, params: dict, t_safety: float | None = None):
    """The certified design of one point of the search space (see the module's docstring): co-design with
    weights `(1, l2, l3, l4)` at time scale `time_scale`, then the trigger of (8) at `eps1 = eps1_rel * mu0`
    with the smallest `mu`, `T` just below the MASP. Raises a `JaxetcError` with the reason when there is
    no certified design there."""
    from ..design.codesign import codesign
    from ..design.emulation import emulate
    from ..model import DEFAULT_T_SAFETY

    t_safety = DEFAULT_T_SAFETY if t_safety is None else t_safety
    w = (1.0, float(params["l2"]), float(params["l3"]), float(params.get("l4", 0.0)))
    s = float(params["time_scale"])
    # only the controller of the co-design is kept: its own trigger need not certify (the LMI solution may sit
    # on the boundary), the trigger of (8) below is certified for it in float64, or the candidate is refused
    cd = codesign(plant, w, time_scale=s, t_safety=t_safety, check_plant=False, allow_uncertified=True)
    # the smallest mu of (8) for this controller: the bound of the family as eps1 -> 0 (largest T)
    d0 = emulate(plant, cd.controller, eps1=EPS1_FLOOR * cd.mu if cd.mu > 0 else EPS1_FLOOR, t_safety=t_safety)
    eps1 = float(params["eps1_rel"]) * d0.mu
    d = emulate(plant, cd.controller, eps1=eps1, t_safety=t_safety)
    if not d.certified:  # emulate raises instead; kept so that nothing uncertified can pass
        raise JaxetcError("the trigger of (8) is not certified")
    lmi = dict(cd.lmi or {})
    lmi["trigger"] = {
        k: (d.lmi or {}).get(k) for k in ("mu", "eps", "eps1_fixed", "status", "mu_backoff", "time_scale_abs")
    }
    before = {"gamma": cd.gamma, "eps1": cd.eps1, "T": cd.T, "mu": cd.mu, "masp": cd.masp, "certified": cd.certified}
    info = {"t_safety": t_safety, "mu0": d0.mu, "T_max": d0.T}
    d = dataclasses.replace(d, lmi=lmi, trigger_codesign=before, method="optimized", info=info)
    if "lam" in params:  # the dynamic rule on top of the certified trigger: its guarantee is the same (8) and T
        d = d.with_trigger(kind="dynamic", lam=float(params["lam"]), theta=float(params["theta"]), eta0=0.0)
    return d


def _figures(design, res) -> dict:
    return {
        "T": float(design.T),
        "tau_avg": float(res.tau_avg),
        "tau_min": float(res.tau_min),
        "cost": float(res.summary("cost")["mean"]),
        "cost_ratio": float(res.summary("cost_ratio")["mean"]),
        "decay_rate": float(res.summary("decay_rate")["mean"]),
    }


def _environment_record(disturbance, noise) -> dict | None:
    """The study's record of its signals (their specs), None when none is active."""
    from ..environment import parse_environment

    env = parse_environment(disturbance, noise)
    return env.to_dict() if env is not None else None


def _conditions_record(cfg) -> dict:
    """The conditions a study evaluated its designs under, for the designs it writes: lost packets, a delay, a
    disturbance and noise (each only when set, as in the study's record)."""
    return {k: cfg[k] for k in ("loss", "delay", "environment") if cfg.get(k) is not None}


def _environment_kw(cfg) -> dict:
    """The disturbance and noise of a study (its config's `environment`, jaxetc.environment), as monte_carlo takes
    them."""
    e = cfg.get("environment") or {}
    return {k: e[k] for k in ("disturbance", "noise") if e.get(k)}


def _evaluate(design, cfg, seed, samples, devices=None, executor=None) -> dict:
    """The figures of one design on the ball's conditions `(seed, samples)`, with the extras kept."""
    from ..stats.driver import monte_carlo

    res = monte_carlo(
        design,
        samples=samples,
        radius=cfg["radius"],
        horizon=cfg["horizon"],
        seed=seed,
        cost_q=cfg["cost_q"],
        cost_r=cfg["cost_r"],
        keep_rows=False,
        devices=devices,
        executor=executor,
        loss=cfg.get("loss"),
        delay=cfg.get("delay"),
        **_environment_kw(cfg),
    )
    f = _figures(design, res)
    lo, hi = res.tau_avg_ci
    extra = {
        "tau_avg_ci": [float(lo), float(hi)],
        "events_per_ic": float(res.events_per_ic),
        "status": {k: int(v) for k, v in res.status_counts.items()},
        "samples": int(res.samples),
        "seed": int(seed),
    }
    return {**f, **extra}


# --------------------------------------------------------------------------------------------------
# Optuna pieces


_NEW_CONSTRAINTS = True  # Trial.set_constraint (Optuna >= 5); set by _optuna()


def _optuna():
    global _NEW_CONSTRAINTS
    try:
        import optuna
    except ImportError:
        raise InputError("optimize: needs the optional extra jaxetc[search] (pip install 'jaxetc[search]')") from None
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # the progress bar is jaxetc's
    _NEW_CONSTRAINTS = hasattr(optuna.trial.Trial, "set_constraint")
    return optuna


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
            from ..progress import note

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


def _trial_seed(seed: int, k: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def _old_constraints(frozen):
    return frozen.user_attrs.get("constraints", ())


def _make_sampler(kind: str, seed: int):
    """TPE (one objective) or NSGA-II (two), with the constraints of the trials (Optuna's mechanism:
    `Trial.set_constraint` from Optuna 5, `constraints_func` before)."""
    optuna = _optuna()
    kw = {} if _NEW_CONSTRAINTS else {"constraints_func": _old_constraints}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental-argument warnings
        if kind == "nsga2":
            return optuna.samplers.NSGAIISampler(seed=seed, population_size=NSGA_POPULATION, **kw)
        return optuna.samplers.TPESampler(seed=seed, multivariate=True, group=True, n_startup_trials=TPE_STARTUP, **kw)


TPE_STARTUP = 16
UNKNOWN_VIOLATION = 1.0  # the constraint value of a figure not measured (see _Objective._set_constraints)
NSGA_POPULATION = 24


def _sampler(cfg):
    """A sampler rebuilt for each trial, seeded by (seed, number of finished trials): the draws do not
    depend on how many processes ran the study before, on a kill, or on a retried trial."""
    optuna = _optuna()

    class PerTrialSeeded(optuna.samplers.BaseSampler):
        def __init__(self):
            self.kind, self.seed = cfg["sampler"], cfg["seed"]
            self.inner = _make_sampler(self.kind, self.seed)

        def before_trial(self, study, trial):
            self.inner = _make_sampler(self.kind, _trial_seed(self.seed, _n_counted(study)))
            self.inner.before_trial(study, trial)

        def infer_relative_search_space(self, study, trial):
            return self.inner.infer_relative_search_space(study, trial)

        def sample_relative(self, study, trial, search_space):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return self.inner.sample_relative(study, trial, search_space)

        def sample_independent(self, study, trial, name, dist):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return self.inner.sample_independent(study, trial, name, dist)

        def after_trial(self, study, trial, state, values):
            self.inner.after_trial(study, trial, state, values)

        def reseed_rng(self):
            self.inner.reseed_rng()

    return PerTrialSeeded()


def _suggest(trial, rule: str = "rule14") -> dict:
    p = {
        "l2": trial.suggest_float("l2", *WEIGHT_RANGE, log=True),
        "l3": trial.suggest_float("l3", *WEIGHT_RANGE, log=True),
    }
    problem = trial.suggest_categorical("problem", ["19", "21"])
    p["l4"] = trial.suggest_float("l4", *L4_RANGE, log=True) if problem == "21" else 0.0
    p["time_scale"] = trial.suggest_float("time_scale", *TIME_SCALE_RANGE, log=True)
    p["eps1_rel"] = trial.suggest_float("eps1_rel", *EPS1_RANGE, log=True)
    if rule == "dynamic":
        p["lam"] = trial.suggest_float("lam", *LAM_RANGE, log=True)
        p["theta"] = trial.suggest_float("theta", *THETA_RANGE, log=True)
    return p


class _Repeated(Exception):
    """A repeat of a failed trial: failed again, with its reason."""


class _Objective:
    """One trial: build, certify, (simulate), record. Returns the objective value(s); prunes (with the
    reason) what has no certified design or cannot meet a constraint on T."""

    def __init__(self, cfg, devices=None):
        self.cfg = cfg
        self.plant = _plant_from(cfg)
        self.constraints = [parse_constraint(c) for c in cfg["constraints"]]
        self.devices = devices

    def _set_constraints(self, trial, figs):
        """Optuna's constraint values (<= 0: met): the normalised violations; a figure that was not measured
        (a candidate pruned on T before simulation) counts as UNKNOWN_VIOLATION, so that such a candidate ranks
        behind the simulated ones that nearly meet every constraint, and among its like by its violation of T."""
        vals = [c.violation(figs[c.name]) if c.name in figs else UNKNOWN_VIOLATION for c in self.constraints]
        if _NEW_CONSTRAINTS:
            for c, v in zip(self.constraints, vals):
                trial.set_constraint(str(c), v)
        else:  # Optuna < 5: the samplers' constraints_func reads them back
            trial.set_user_attr("constraints", vals)

    def _set_failed(self, trial):
        """A candidate without a certified design (or figures) is worse than any certified one that violates a
        constraint: without this, Optuna's samplers rank a pruned trial without constraint values before the
        infeasible ones, and the search is drawn to where the LMIs fail."""
        if self.constraints:
            self._set_constraints(trial, {c.name: None for c in self.constraints})

    def _repeat(self, trial, params):
        """A finished trial with the very same parameters (NSGA-II's crossover of equal parents draws them):
        its outcome, copied (every step is deterministic), or None."""
        for t in trial.study.get_trials(deepcopy=False):
            if (
                t.number != trial.number
                and _counted(t)
                and t.params == trial.params
                and "duplicate_of" not in t.user_attrs
            ):
                return t
        return None

    def __call__(self, trial):
        optuna = _optuna()
        params = _suggest(trial, self.cfg.get("rule", "rule14"))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        same = self._repeat(trial, params)
        if same is not None:
            for k in ("reason", "stage", "design", "figures"):
                if k in same.user_attrs:
                    trial.set_user_attr(k, same.user_attrs[k])
            trial.set_user_attr("duplicate_of", same.number)
            if same.state.name == "COMPLETE":
                self._set_constraints(trial, same.user_attrs["figures"])
                return same.values[0] if len(same.values) == 1 else tuple(same.values)
            if same.user_attrs.get("stage") == "constraint":
                self._set_constraints(trial, {"T": same.user_attrs["design"]["T"]})
            else:
                self._set_failed(trial)
            if same.state.name == "PRUNED":
                raise optuna.TrialPruned()
            raise _Repeated(same.user_attrs.get("reason", "failed"))
        t0 = time.perf_counter()
        try:
            design = candidate(self.plant, params, self.cfg["t_safety"])
        except JaxetcError as exc:
            trial.set_user_attr("reason", "no certified design: " + str(exc).splitlines()[0][:300])
            trial.set_user_attr("stage", "design")
            self._set_failed(trial)
            raise optuna.TrialPruned() from None
        except (np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
            trial.set_user_attr("reason", f"no certified design: {type(exc).__name__}: {str(exc)[:200]}")
            trial.set_user_attr("stage", "design")
            self._set_failed(trial)
            raise optuna.TrialPruned() from None
        d = {
            "T": design.T,
            "mu": design.mu,
            "eps1": design.eps1,
            "masp": design.masp,
            "L": design.L,
            "T_max": design.info["T_max"],
            "mu0": design.info["mu0"],
            "certified": bool(design.certified),
            "design_s": time.perf_counter() - t0,
        }
        trial.set_user_attr("design", d)
        bad = [c for c in self.constraints if c.name == "T" and not c.holds(design.T)]
        if bad:
            self._set_constraints(trial, {"T": design.T})
            trial.set_user_attr(
                "reason",
                f"certified T = {design.T:.6g} s does not meet {bad[0]} (largest T of this "
                f"controller's family: {design.info['T_max']:.6g} s); not simulated",
            )
            trial.set_user_attr("stage", "constraint")
            raise optuna.TrialPruned()
        cfg = self.cfg
        try:
            figs = _evaluate(design, cfg, cfg["seed"], cfg["samples"], devices=self.devices)
        except JaxetcError as exc:
            trial.set_user_attr("reason", "simulation: " + str(exc).splitlines()[0][:300])
            trial.set_user_attr("stage", "simulation")
            self._set_failed(trial)
            raise optuna.TrialPruned() from None
        trial.set_user_attr("figures", figs)
        trial.set_user_attr("wall_s", time.perf_counter() - t0)
        vals = [figs[k] for k in cfg["objective"]]
        if figs["status"].get("ok", 0) != figs["samples"] or not all(math.isfinite(v) for v in vals):
            trial.set_user_attr("reason", f"simulation: status {figs['status']}, figures {vals}")
            trial.set_user_attr("stage", "simulation")
            self._set_failed(trial)
            raise optuna.TrialPruned()
        self._set_constraints(trial, figs)
        return vals[0] if len(vals) == 1 else tuple(vals)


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


def _config(
    plant,
    objective,
    constraints,
    samples,
    radius,
    horizon,
    seed,
    cost_q,
    cost_r,
    t_safety,
    sampler,
    rule="rule14",
    loss=None,
    delay=None,
    environment=None,
) -> dict:
    from ..outputs import jsonable

    extra: dict = {} if rule == "rule14" else {"rule": rule}  # a study of rule (14) keeps the record it always had
    if loss is not None:  # the channel only when set: the studies of a nominal channel keep their record
        extra["loss"] = loss.to_dict()
    if delay is not None:
        extra["delay"] = delay
    if environment:  # a disturbance and noise (jaxetc.environment) only when set, as the channel
        extra["environment"] = environment
    return jsonable(
        {
            "plant": plant.to_dict(),
            "objective": list(objective),
            "constraints": [str(c) for c in constraints],
            "samples": samples,
            "radius": radius,
            "horizon": horizon,
            "seed": seed,
            "cost_q": cost_q,
            "cost_r": cost_r,
            "t_safety": t_safety,
            "sampler": sampler,
            "space": SPACE + (DYNAMIC_SPACE if rule == "dynamic" else ""),
            **extra,
        }
    )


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


# --------------------------------------------------------------------------------------------------
# workers


def _worker_env(index: int, workers: int):
    """Spawned worker `index` of `workers`: one XLA host device (set before JAX loads; the parent's device
    count is dropped), pinned to a core of its own where there are enough (`sim.jaxconf.pin_process`)."""
    os.environ["JAXETC_NO_HOST_DEVICES"] = "1"
    from ..sim import jaxconf  # configures nothing: the first run does, after the flags below (XLA reads them then)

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


# --------------------------------------------------------------------------------------------------
# the result


@dataclasses.dataclass
class OptimizeResult:
    best: Design | None  # single objective, with info["optimize"]
    fresh: dict | None  # the winner's figures on fresh conditions
    search: dict | None  # the winner's figures on the search's conditions
    pareto: list  # rows of the non-dominated feasible trials (pareto)
    paper: dict  # name -> {"search": figures, "fresh": figures, "feasible": bool}
    trials: dict  # counts
    objective: tuple
    constraints: tuple
    storage: str
    study: str
    wall_s: float
    config: dict
    closest: dict | None = None
    points: list = dataclasses.field(default_factory=list)  # pareto: (label, a, b) of every feasible trial
    front: list = dataclasses.field(default_factory=list)  # pareto: the certified Design of each row of `pareto`

    def to_dict(self) -> dict:
        from ..outputs import jsonable

        d = {
            "objective": list(self.objective),
            "constraints": [str(c) for c in self.constraints],
            "storage": _public_url(self.storage),
            "study": self.study,
            "trials": self.trials,
            "wall_s": self.wall_s,
            "search_samples": self.config["samples"],
            "seed": self.config["seed"],
            "paper": self.paper,
        }
        if self.best is not None:
            d["best"] = self.best.info.get("optimize")
            d["design"] = {
                "T": self.best.T,
                "mu": self.best.mu,
                "eps1": self.best.eps1,
                "masp": self.best.masp,
                "L": self.best.L,
                "certified": self.best.certified,
            }
        if self.pareto:
            d["pareto"] = self.pareto
        return jsonable(d)


def _summary(trials, constraints) -> dict:
    from optuna.trial import TrialState as TS

    c = {
        "finished": 0,
        "complete": 0,
        "feasible": 0,
        "pruned": 0,
        "failed": 0,
        "interrupted": 0,
        "retried": 0,
        "abandoned": 0,
        "not_certified": 0,
        "not_simulated": 0,
    }
    for t in trials:
        if _counted(t):
            c["finished"] += 1
        if t.state == TS.COMPLETE:
            c["complete"] += 1
            c["feasible"] += _feasible(t, constraints)
        elif t.state == TS.PRUNED:
            c["pruned"] += 1
            stage = t.user_attrs.get("stage")
            c["not_certified"] += stage == "design"
            c["not_simulated"] += stage == "constraint"
        elif t.state == TS.FAIL:
            if "abandoned" in t.user_attrs:
                c["abandoned"] += 1
            elif _counted(t):
                c["failed"] += 1
            else:
                c["interrupted"] += 1
        if "retry_of" in t.user_attrs:
            c["retried"] += 1
    return c


def _feasible(t, constraints) -> bool:
    f = t.user_attrs.get("figures")
    return f is not None and all(c.holds(f.get(c.name)) for c in constraints)


def _params_doc(t) -> dict:
    p = t.params
    return {
        "weights": [1.0, p["l2"], p["l3"], p.get("l4", 0.0)],
        "problem": p["problem"],
        "time_scale": p["time_scale"],
        "eps1_rel": p["eps1_rel"],
        **({"rule": "dynamic", "lam": p["lam"], "theta": p["theta"]} if "lam" in p else {}),
    }


def _closest(trials, constraints) -> dict | None:
    """The finished candidate closest to feasible (smallest summed normalised violation)."""
    best = None
    for t in trials:
        figs = dict(t.user_attrs.get("figures") or {})
        if not figs and t.user_attrs.get("design"):
            figs = {"T": t.user_attrs["design"]["T"]}
        if not figs:
            continue
        v = sum(max(c.violation(figs[c.name]), 0.0) for c in constraints if c.name in figs)
        v += sum(1e3 for c in constraints if c.name not in figs)  # not simulated
        if best is None or v < best[0]:
            best = (v, t, figs)
    if best is None:
        return None
    v, t, figs = best
    return {
        "trial": t.number,
        "violation": v,
        "figures": figs,
        "params": _params_doc(t),
        "unmet": [str(c) for c in constraints if c.name in figs and not c.holds(figs[c.name])],
        "simulated": "tau_avg" in figs,
    }


def _largest_T(trials):
    vals = [t.user_attrs["design"]["T_max"] for t in trials if t.user_attrs.get("design")]
    return max(vals) if vals else None


def optimize(
    plant,
    maximize: str = "tau_avg",
    constraints=(),
    trials: int = DEFAULT_TRIALS,
    samples: int = DEFAULT_SAMPLES,
    horizon: float = 20.0,
    radius: float = 25.0,
    seed: int = 0,
    storage: str | None = None,
    study: str = STUDY,
    pareto=None,
    workers: int = 1,
    client=None,
    cost_q=None,
    cost_r=None,
    t_safety: float | None = None,
    force: bool = False,
    progress: bool = False,
    fresh_samples: int | None = None,
    out=None,
    rule: str = "rule14",
    loss=None,
    delay=None,
    disturbance=None,
    noise=None,
) -> OptimizeResult:
    """Search the certified design space of `plant` (see the module's docstring) and return the best design.

    - `maximize`: the figure to maximise (`tau_avg`, `tau_min` or `T`), or `pareto=("tau_avg", "cost")`: the
      non-dominated feasible designs in two figures (NSGA-II).
    - `constraints`: `["T>=0.07", "cost<=3700", ...]` or `Constraint`s, on Monte Carlo means.
    - `trials`: the budget, finished trials in the study (a resumed study runs only the missing ones).
    - `samples`, `horizon`, `radius`, `seed`: the common initial conditions of the search; the winner is
      re-evaluated on `fresh_samples` (default `FRESH_FACTOR * samples`) conditions of seed `seed + 1`.
    - `storage`: an RDB URL (default: a SQLite file beside `out`, else `./optimize.optuna.db`); `study`: the
      study's name in it. `force`: discard a study of that name that was run with other arguments.
    - `rule`: `rule14` (the paper's) or `dynamic` (jaxetc/rules/dynamic.py: its `lam` and `theta` are searched
      with the design, log-uniform in LAM_RANGE and THETA_RANGE, `eta0 = 0`).
    - `loss`, `delay`: lost packets and a constant delay (`jaxetc.channel`) in every evaluation (a candidate whose
      dwell time is not above the delay is not simulated: its reason says so).
    - `disturbance`, `noise`: the signals of `jaxetc.environment` in every evaluation (part of the study's record).
    - `workers`: local processes sharing the study; `client`: a `dask.distributed.Client` whose workers run
      batches of trials (the storage must be reachable from them).

    Raises `InputError` when no finished trial is certified and feasible (with the candidate closest to it).
    """
    from ..design.codesign import as_plant
    from ..document import load_design
    from ..model import DEFAULT_T_SAFETY
    from ..outputs import jsonable
    from ..progress import Progress

    _optuna()
    t_start = time.perf_counter()
    plant = as_plant(plant)
    plant.check_stabilizable_detectable()
    if pareto is not None:
        objective = parse_pareto(pareto)
    else:
        if maximize not in MAXIMIZABLE:
            raise InputError(
                f"--maximize: expected one of {', '.join(MAXIMIZABLE)} (bound cost, cost_ratio and "
                f"decay_rate with --constraint), got {maximize!r}"
            )
        objective = (maximize,)
    if isinstance(constraints, (str, Constraint)):
        constraints = [constraints]
    constraints = tuple(parse_constraint(c) for c in constraints)
    trials = checks.positive_int(trials, "--trials", maximum=100_000)
    samples = checks.positive_int(samples, "--samples")
    horizon = checks.positive_number(horizon, "--horizon", unit=" (seconds)")
    radius = checks.positive_number(radius, "--radius")
    seed = checks.seed(seed, "--seed")
    workers = checks.positive_int(workers, "--workers", maximum=1024)
    fresh_samples = (
        FRESH_FACTOR * samples if fresh_samples is None else checks.positive_int(fresh_samples, "fresh_samples")
    )
    t_safety = DEFAULT_T_SAFETY if t_safety is None else checks.fraction(t_safety, "t_safety")
    cost_q = None if cost_q is None else checks.cost_weight(cost_q, "--cost-q")
    cost_r = None if cost_r is None else checks.cost_weight(cost_r, "--cost-r")
    if not isinstance(study, str) or not study.strip():
        raise InputError(f"--study: expected a name, got {study!r}")
    url = _check_storage(
        storage if storage is not None else default_storage(out if out is not None else "optimize.json")
    )
    from .. import rules

    rule = rules.canonical(rule, "--rule")
    if rule not in RULES:
        raise InputError(
            f"--rule: expected one of {', '.join(RULES)} (the rules whose design is searched), got {rule!r}"
        )
    sampler = "nsga2" if len(objective) == 2 else "tpe"
    from ..channel import parse_delay, parse_loss

    lo = parse_loss(loss, "--loss")
    cfg = _config(
        plant,
        objective,
        constraints,
        samples,
        radius,
        horizon,
        seed,
        cost_q,
        cost_r,
        t_safety,
        sampler,
        rule,
        loss=lo if lo is not None and lo.active else None,
        delay=parse_delay(delay, "--delay"),
        environment=_environment_record(disturbance, noise),
    )
    st = _open_study(url, study, cfg, force)
    rec = _recover(st)
    before = _n_counted(st)
    bar = Progress(
        trials,
        f"optimize: {'pareto ' + ','.join(objective) if pareto is not None else 'maximize ' + objective[0]}",
        enabled=progress,
        unit="trial",
    )
    bar.update_to(before)

    def on_trial(s):
        bar.update_to(_n_counted(s))
        last = s.get_trials(deepcopy=False)[-1]
        r = last.user_attrs.get("reason")
        bar.status(f"#{last.number}: " + (f"{objective[0]} = {last.values[0]:.4g}" if last.values else (r or "")[:50]))

    try:
        rounds = 0
        while _n_counted(st) < trials and rounds < 1 + MAX_RETRIES:
            rounds += 1
            if client is not None:
                _run_cluster(url, study, trials, cfg, client, bar, st, workers if workers > 1 else None)
            elif workers > 1:
                codes = _run_local(url, study, trials, cfg, workers, bar, st)
                if _n_counted(st) < trials and all(c not in (0, None) for c in codes):
                    raise InputError(f"--workers: every worker process stopped with an error (exit codes {codes})")
            else:
                _run_trials(url, study, trials, cfg, on_trial=on_trial)
            if _n_counted(st) < trials:
                _recover(st)  # a worker that died left its trial to retry
    finally:
        bar.close()
    all_trials = st.get_trials(deepcopy=False)
    counts = _summary(all_trials, constraints)
    counts["budget"] = trials
    counts["run_here"] = _n_counted(st) - before
    counts["retried_at_start"] = rec["retried"]
    finished = [t for t in all_trials if _counted(t)]
    feasible = [t for t in finished if t.state.name == "COMPLETE" and _feasible(t, constraints)]
    # the paper's printed designs on the same conditions (the search's and the fresh ones)
    paper: dict[str, dict[str, Any]] = {}
    for name in PAPER:
        pd = load_design(name)
        try:
            fs = _evaluate(pd, cfg, seed, samples)
        except JaxetcError as exc:  # a delay at or above a printed design's T: that design cannot run with it
            paper[name] = {"skipped": str(exc).splitlines()[0][:300]}
            continue
        paper[name] = {"search": fs, "feasible": all(c.holds(fs[c.name]) for c in constraints)}
    result = OptimizeResult(
        best=None,
        fresh=None,
        search=None,
        pareto=[],
        paper=paper,
        trials=counts,
        objective=objective,
        constraints=constraints,
        storage=url,
        study=study,
        wall_s=0.0,
        config=cfg,
    )
    if not feasible:
        cl = _closest(finished, constraints)
        result.closest = cl
        tmax = _largest_T(finished)
        msg = (
            f"optimize: none of the {len(finished)} finished trials gave a certified design that meets "
            f"{', '.join(map(str, constraints)) or 'the objective'} ({counts['not_certified']} not certified, "
            f"{counts['not_simulated']} with a certified T below a bound on T"
        )
        if tmax is not None:
            msg += f"; the largest certified T of any candidate's trigger family is {tmax:.4g} s"
        if cl is not None:
            msg += (
                f"; closest: trial #{cl['trial']}, "
                + ", ".join(f"{k} = {v:.4g}" for k, v in cl["figures"].items() if k in FIGURES)
                + f", unmet {', '.join(cl['unmet'])}"
                + ("" if cl["simulated"] else " (not simulated)")
            )
        msg += f"); the study is kept in {_public_url(url)} (study {study!r}): relax --constraint or raise --trials"
        err = InputError(msg)
        err.result = result  # type: ignore[attr-defined]  # the study so far, for the caller
        raise err
    if len(objective) == 1:
        t_best = max(feasible, key=lambda t: (t.values[0], -t.number))
        best = candidate(plant, t_best.params, t_safety)
        fresh = _evaluate(best, cfg, seed + 1, fresh_samples)
        for name in PAPER:
            if "skipped" in paper[name]:
                continue
            fp = _evaluate(load_design(name), cfg, seed + 1, fresh_samples)
            paper[name]["fresh"] = fp
            paper[name]["fresh_feasible"] = all(c.holds(fp[c.name]) for c in constraints)
        search_figs = t_best.user_attrs["figures"]
        # the rebuilt design is the trial's: the solvers are deterministic; say so if they were not
        same = math.isclose(best.T, t_best.user_attrs["design"]["T"], rel_tol=1e-9)
        info = dict(best.info)
        info["optimize"] = jsonable(
            {
                "objective": list(objective),
                "constraints": [str(c) for c in constraints],
                "params": _params_doc(t_best),
                "trial": t_best.number,
                "search": {
                    "samples": samples,
                    "seed": seed,
                    "horizon": horizon,
                    "radius": radius,
                    "figures": search_figs,
                },
                "fresh": {
                    "samples": fresh_samples,
                    "seed": seed + 1,
                    "horizon": horizon,
                    "radius": radius,
                    "figures": fresh,
                    "constraints_met": {str(c): c.holds(fresh[c.name]) for c in constraints},
                },
                "paper_fresh": {k: {f: v["fresh"][f] for f in FIGURES} for k, v in paper.items() if "fresh" in v},
                "trials": counts,
                "sampler": "TPE (optuna, seeded per trial)",
                "space": cfg["space"],
                "storage": _public_url(url),
                "study": study,
                "rebuilt_identical": same,
                "cost": {"q": cost_q, "r": cost_r},
                **_conditions_record(cfg),
            }
        )
        best = dataclasses.replace(best, info=info)
        result.best, result.fresh, result.search = best, fresh, search_figs
    else:
        from ..plots import pareto_mask

        a, b = objective
        feasible = [t for t in feasible if "duplicate_of" not in t.user_attrs]  # one row a design
        result.points = [(f"#{t.number}", t.values[0], t.values[1]) for t in feasible]
        x = np.array([t.values[0] for t in feasible])
        y = np.array([t.values[1] for t in feasible])
        mask = pareto_mask(x, y, maximize=(FIGURES[a] == "maximize", FIGURES[b] == "maximize"))
        rows, front = [], []
        for t, m in zip(feasible, mask):
            if not m:
                continue
            d = candidate(plant, t.params, t_safety)
            fr = _evaluate(d, cfg, seed + 1, fresh_samples)
            f = t.user_attrs["figures"]
            p = _params_doc(t)
            info = dict(d.info)
            info["optimize"] = jsonable(
                {
                    "objective": list(objective),
                    "constraints": [str(c) for c in constraints],
                    "trial": t.number,
                    "params": p,
                    "search": f,
                    "fresh": fr,
                    "fresh_samples": fresh_samples,
                    "study": study,
                    **_conditions_record(cfg),
                }
            )
            front.append((t.number, dataclasses.replace(d, info=info)))
            rows.append(
                {
                    "trial": t.number,
                    "l1": 1.0,
                    "l2": p["weights"][1],
                    "l3": p["weights"][2],
                    "l4": p["weights"][3],
                    "time_scale": p["time_scale"],
                    "eps1_rel": p["eps1_rel"],
                    "eps1": d.eps1,
                    "mu": d.mu,
                    "T": d.T,
                    "masp": d.masp,
                    "L": d.L,
                    "certified": bool(d.certified),
                    **{k: f[k] for k in FIGURES if k != "T"},
                    **{f"fresh_{k}": fr[k] for k in FIGURES if k != "T"},
                }
            )
        rows.sort(key=lambda r: r[a])
        result.pareto = rows
        by_trial = dict(front)
        result.front = [by_trial[r["trial"]] for r in rows]
    result.wall_s = time.perf_counter() - t_start
    return result


def front_document(result) -> dict:
    """The Pareto front as one JSON document: every non-dominated design as a certified design document (its
    `info.optimize` has the trial, its figures on the search's and on fresh conditions). `jaxetc evaluate
    FILE#N` (and `load_design("FILE#N")`) reads the design of trial N from it."""
    return {
        "jaxetc": "pareto front",
        "objective": list(result.objective),
        "constraints": [str(c) for c in result.constraints],
        "study": result.study,
        "designs": [d.to_dict() for d in result.front],
    }


def pareto_csv(rows, path) -> None:
    """The non-dominated points as a CSV (the `csv` module), written whole."""
    import csv
    import io

    from ..outputs import write_text

    cols = list(rows[0].keys()) if rows else ["trial"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())


def pareto_plot(result, path) -> None:
    """tau_avg against cost (or the two figures of the front), the paper's designs on the same conditions."""
    from ..plots import tradeoff

    a, b = result.objective
    front = {f"#{r['trial']}" for r in result.pareto}
    # every feasible design, the front's labelled (tradeoff marks the non-dominated ones itself)
    pts = [(lab if lab in front else "", x, y) for lab, x, y in result.points] or [
        (f"#{r['trial']}", r[a], r[b]) for r in result.pareto
    ]
    ref = [(k, v["search"][a], v["search"][b]) for k, v in result.paper.items() if "skipped" not in v]
    unit = {"T": " (s)", "tau_avg": " (s)", "tau_min": " (s)", "decay_rate": " (1/s)"}
    tradeoff(
        pts,
        path,
        title=f"certified designs meeting {', '.join(map(str, result.constraints)) or 'no constraint'} "
        f"({result.config['samples']} initial conditions, {result.config['horizon']:g} s)",
        reference=ref,
        xlabel=f"measured {a}{unit.get(a, '')}",
        ylabel=f"mean {b}{unit.get(b, '')}",
        maximize=(FIGURES[a] == "maximize", FIGURES[b] == "maximize"),
    )


MIN_IMPORTANCE_TRIALS = 10


def study_plots(result, history_path=None, importance_path=None) -> list:
    """Optuna's history and parameter importances (`optuna.visualization.matplotlib`), saved through
    `outputs.save_figure`. Returns notes for what was skipped."""
    optuna = _optuna()
    from ..outputs import save_figure
    from ..plots import _plt

    _plt()  # the Agg back end where no display is set
    notes = []
    storage = _rdb(result.storage)
    study = optuna.load_study(study_name=result.study, storage=storage)
    vm = optuna.visualization.matplotlib
    target = (lambda t: t.values[0]) if len(result.objective) > 1 else None
    tname = result.objective[0]
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if history_path is not None:
            if complete:
                ax = vm.plot_optimization_history(study, target=target, target_name=tname)
                np.ravel(ax)[0].figure.tight_layout()  # Optuna's figure clips its long labels otherwise
                save_figure(np.ravel(ax)[0].figure, history_path)
            else:
                notes.append("history not drawn: no complete trial")
        if importance_path is not None:
            if len(complete) >= MIN_IMPORTANCE_TRIALS:
                try:
                    ax = vm.plot_param_importances(study, target=target, target_name=tname)
                    np.ravel(ax)[0].figure.tight_layout()  # the y label ("time_scale") was clipped to "ime_scale"
                    save_figure(np.ravel(ax)[0].figure, importance_path)
                except Exception as exc:  # e.g. a parameter that never varied
                    notes.append(f"importances not drawn ({type(exc).__name__}: {str(exc)[:100]})")
            else:
                notes.append(
                    f"importances not drawn: {len(complete)} complete trials, at least {MIN_IMPORTANCE_TRIALS} needed"
                )
    return notes
