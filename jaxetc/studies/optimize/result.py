"""The result of `optimize`: the counts of the trials, the closest candidate when none is feasible, the Pareto
front as one document, its CSV and the plots."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ...document import Design
from .constraints import _feasible
from .space import FIGURES, _params_doc
from .storage import _counted, _optuna, _public_url, _rdb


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
        from ...outputs import jsonable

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
        "reason": t.user_attrs.get("reason"),  # why it is not feasible, as the trial recorded it
    }


def _largest_T(trials):
    vals = [t.user_attrs["design"]["T_max"] for t in trials if t.user_attrs.get("design")]
    return max(vals) if vals else None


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

    from ...outputs import write_text

    # every row's columns, in their first order: a resumed study may hold trials from before a figure was measured
    cols = list(dict.fromkeys(k for r in rows for k in r)) if rows else ["trial"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())


def pareto_plot(result, path) -> None:
    """tau_avg against cost (or the two figures of the front), the paper's designs on the same conditions."""
    from ...plots import tradeoff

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
    from ...outputs import save_figure
    from ...plots import _plt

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
