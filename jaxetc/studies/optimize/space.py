"""The search space of `optimize` (the module docstring of `jaxetc.studies.optimize`): the figures and their
directions, the ranges of the weights, the time scale, eps1 and the dynamic rule's parameters, and one candidate
(certified design) from a point of it."""

from __future__ import annotations

import dataclasses

from ...errors import JaxetcError

# figure -> the direction in which it is better
FIGURES = {
    "T": "maximize",
    "tau_avg": "maximize",
    "tau_min": "maximize",
    "cost": "minimize",
    "cost_ratio": "minimize",
    "decay_rate": "minimize",
    # under a disturbance or noise only (sim.accumulators.Energy): the empirical L2 gain from w to xp and the ultimate
    # bound, for a search of designs that hold a disturbance down
    "l2_gain": "minimize",
    "ultimate_bound": "minimize",
}
SIGNAL_FIGURES = ("l2_gain", "ultimate_bound")  # measured only under a disturbance (l2_gain) or a noise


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


def _plant_from(cfg):
    from ...document import plant_from_dict

    return plant_from_dict(cfg["plant"])


def candidate(plant, params: dict, t_safety: float | None = None):
    """The certified design of one point of the search space (see the module's docstring): co-design with
    weights `(1, l2, l3, l4)` at time scale `time_scale`, then the trigger of (8) at `eps1 = eps1_rel * mu0`
    with the smallest `mu`, `T` just below the MASP. Raises a `JaxetcError` with the reason when there is
    no certified design there."""
    from ...design.codesign import codesign
    from ...design.emulation import emulate
    from ...model import DEFAULT_T_SAFETY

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


def _params_doc(t) -> dict:
    p = t.params
    return {
        "weights": [1.0, p["l2"], p["l3"], p.get("l4", 0.0)],
        "problem": p["problem"],
        "time_scale": p["time_scale"],
        "eps1_rel": p["eps1_rel"],
        **({"rule": "dynamic", "lam": p["lam"], "theta": p["theta"]} if "lam" in p else {}),
    }
