"""The samplers (TPE for one objective, NSGA-II for two), rebuilt for each trial from the seed and the number of
finished trials, so that a resumed study draws what the uninterrupted one would have."""

from __future__ import annotations

import warnings

import numpy as np

from .storage import _n_counted, _new_constraints, _optuna


def _trial_seed(seed: int, k: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def _old_constraints(frozen):
    return frozen.user_attrs.get("constraints", ())


def _make_sampler(kind: str, seed: int):
    """TPE (one objective) or NSGA-II (two), with the constraints of the trials (Optuna's mechanism:
    `Trial.set_constraint` from Optuna 5, `constraints_func` before)."""
    optuna = _optuna()
    kw = {} if _new_constraints() else {"constraints_func": _old_constraints}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental-argument warnings
        if kind == "nsga2":
            return optuna.samplers.NSGAIISampler(seed=seed, population_size=NSGA_POPULATION, **kw)
        return optuna.samplers.TPESampler(seed=seed, multivariate=True, group=True, n_startup_trials=TPE_STARTUP, **kw)


TPE_STARTUP = 16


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
