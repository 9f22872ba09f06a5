"""One trial of `optimize`: build and certify the candidate, simulate it on the common conditions, record its
figures and its constraint values (or its reason)."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np

from ...errors import JaxetcError
from .constraints import UNKNOWN_VIOLATION, parse_constraint
from .space import SIGNAL_FIGURES, _plant_from, _suggest, candidate
from .storage import _counted, _new_constraints, _optuna


def _figures(design, res) -> dict:
    out = {
        "T": float(design.T),
        "tau_avg": float(res.tau_avg),
        "tau_min": float(res.tau_min),
        "cost": float(res.summary("cost")["mean"]),
        "cost_ratio": float(res.summary("cost_ratio")["mean"]),
        "decay_rate": float(res.summary("decay_rate")["mean"]),
    }
    for k in SIGNAL_FIGURES:  # under a disturbance or noise (a nominal study keeps its figures)
        if k in res.figures:
            out[k] = float(res.summary(k)["mean"])
    return out


def _environment_record(disturbance, noise, doc=None) -> dict | None:
    """The study's record of its signals (their specs; `doc`: the plant document's environment, each of its signals
    replaced by one given), None when none is active."""
    from ...environment import parse_environment

    env = parse_environment(disturbance, noise, doc=doc)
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
    from ...stats.driver import monte_carlo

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
        if _new_constraints():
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
