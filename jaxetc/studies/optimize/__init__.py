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
import time
from typing import Any

import numpy as np

from ... import checks
from ...errors import InputError, JaxetcError
from ...executors import Processes, as_executor
from .constraints import Constraint, _feasible, parse_constraint, parse_pareto
from .objective import _conditions_record, _environment_record, _evaluate
from .result import OptimizeResult, _closest, _largest_T, _summary, front_document, pareto_csv, pareto_plot, study_plots
from .runners import _open_study, _run_trials, _worker_env, run_on
from .space import (
    DYNAMIC_SPACE,
    FIGURES,
    LAM_RANGE,
    MAXIMIZABLE,
    RULES,
    SIGNAL_FIGURES,
    SPACE,
    THETA_RANGE,
    _params_doc,
    candidate,
)
from .storage import (
    MAX_RETRIES,
    STUDY,
    _check_storage,
    _counted,
    _n_counted,
    _optuna,
    _public_url,
    _recover,
    default_storage,
)

# the package's modules: space (the search space, a candidate), constraints, storage (the RDB, Optuna, counted
# trials, recovery), sampler, objective (one trial), runners (this process, spawned workers, Dask tasks), result

__all__ = [
    "optimize",
    "OptimizeResult",
    "Constraint",
    "parse_constraint",
    "parse_pareto",
    "FIGURES",
    "LAM_RANGE",
    "THETA_RANGE",
    "candidate",
    "DEFAULT_TRIALS",
    "default_storage",
    "front_document",
    "pareto_csv",
    "pareto_plot",
    "study_plots",
]

DEFAULT_TRIALS = 800
DEFAULT_SAMPLES = 100
FRESH_FACTOR = 10
PAPER = ("paper-19", "paper-21a", "paper-21b")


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
    from ...outputs import jsonable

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


def _check_signal_figures(pareto: tuple, constraints: tuple, environment: dict | None) -> None:
    """A front or a bound on a figure of a disturbance or noise needs one (refused before the study opens): the L2
    gain needs a disturbance (noise alone brings no energy, l2_w = 0), the ultimate bound either."""
    for what, names in (("--pareto", pareto), ("--constraint", tuple(c.name for c in constraints))):
        for n in names:
            if n not in SIGNAL_FIGURES:
                continue
            if environment is None:
                raise InputError(
                    f"{what}: {n} is a figure of a disturbance or noise, measured only under one: give --disturbance"
                    + (" or --noise" if n != "l2_gain" else "")
                )
            if n == "l2_gain" and "disturbance" not in environment:
                raise InputError(
                    f"{what}: l2_gain is the gain from the disturbance, and there is none (noise alone brings no "
                    "disturbance energy, l2_w = 0): give --disturbance"
                )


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
    - `disturbance`, `noise`: the signals of `jaxetc.environment` in every evaluation (part of the study's record);
      by default the `"environment"` of a design document given as the plant, each of its signals replaced by one
      given (a zero one removes it).
    - `workers`: local processes sharing the study; `client`: a `dask.distributed.Client` whose workers run
      batches of trials (the storage must be reachable from them).

    Raises `InputError` when no finished trial is certified and feasible (with the candidate closest to it).
    """
    from ...design.codesign import as_plant
    from ...document import load_design
    from ...model import DEFAULT_T_SAFETY
    from ...outputs import jsonable
    from ...progress import Progress

    _optuna()
    t_start = time.perf_counter()
    from ...document import load_environment

    doc_env = load_environment(plant)  # a document's signals: the default, each replaced by one given (a zero one too)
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
    from ... import rules

    rule = rules.canonical(rule, "--rule")
    if rule not in RULES:
        raise InputError(
            f"--rule: expected one of {', '.join(RULES)} (the rules whose design is searched), got {rule!r}"
        )
    sampler = "nsga2" if len(objective) == 2 else "tpe"
    from ...channel import parse_delay, parse_loss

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
        environment=_environment_record(disturbance, noise, doc_env),
    )
    _check_signal_figures(objective if pareto is not None else (), constraints, cfg.get("environment"))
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
                # as many tasks a round as `workers` asks, else one a worker of the cluster
                run_on(
                    as_executor(client, "client"),
                    url,
                    study,
                    trials,
                    cfg,
                    bar,
                    st,
                    tasks=workers if workers > 1 else None,
                )
            elif workers > 1:
                with Processes(workers, _worker_env) as pool:
                    run_on(pool, url, study, trials, cfg, bar, st, what="--workers")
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
            # T and the figures the search is about (the others would push the message past a line's room)
            named = dict.fromkeys(("T", *objective, *(c.name for c in constraints)))
            figs = {k: v for k, v in cl["figures"].items() if k in FIGURES and k in named}
            msg += (
                f"; closest: trial #{cl['trial']}, "
                + ", ".join(f"{k} = {v:.4g}" for k, v in figs.items())
                + (f", unmet {', '.join(cl['unmet'])}" if cl["unmet"] else "")
                + ("" if cl["simulated"] else f" (not simulated: {cl.get('reason') or 'no figures'})")
                + (
                    " (l2_gain is not a number: the disturbance brought no energy over the horizon, l2_w = 0)"
                    if isinstance(figs.get("l2_gain"), float) and math.isnan(figs["l2_gain"])
                    else ""
                )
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
                "paper_fresh": {
                    k: {f: v["fresh"][f] for f in FIGURES if f in v["fresh"]} for k, v in paper.items() if "fresh" in v
                },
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
        from ...plots import pareto_mask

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
                    **{k: f[k] for k in FIGURES if k != "T" and k in f},
                    **{f"fresh_{k}": fr[k] for k in FIGURES if k != "T" and k in fr},
                }
            )
        rows.sort(key=lambda r: r[a])
        result.pareto = rows
        by_trial = dict(front)
        result.front = [by_trial[r["trial"]] for r in rows]
    result.wall_s = time.perf_counter() - t_start
    return result
