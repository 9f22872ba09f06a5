"""Co-design of controller and trigger: Theorem 1 with the weighted problems (19) and (21).

`codesign` solves the LMIs (9), (10) with Claim 1's (17) (`lmi.CodesignLMI`) in the working frame
(`trigger.working_plant`: balanced states, time scale `s`), reconstructs the controller by (11)
(`lmi.reconstruct_controller`), puts it in a balanced realisation, maps everything back to the
plant's time and certifies the trigger `gamma = sqrt(mu)`, `eps1 = 1/eps`, `T < MASP` (15) in float64
on the original plant (`trigger.certify_trigger`). An uncertifiable result is an error.
"""

from __future__ import annotations

import math

import numpy as np

from .. import checks
from ..document import Design
from ..errors import InputError
from ..model import DEFAULT_T_SAFETY, Controller, Plant, balancing_scale, closed_loop
from .lmi import reconstruct_controller
from .timescale import auto_time_scale, plant_time_scale
from .trigger import certify, certify_trigger, codesign_lmi, own_balancing, polish, raise_uncertified, working_plant

__all__ = ["codesign", "polish", "certify", "Designer", "as_plant"]


def as_plant(plant) -> Plant:
    """A `Plant`, or anything `jaxetc.load_plant` reads (a python-control StateSpace with D = 0 in
    continuous time, a dict, a JSON path, an example name)."""
    if isinstance(plant, Plant):
        return plant
    from ..document import load_plant

    try:
        return load_plant(plant)
    except InputError:
        raise
    except Exception:
        raise InputError(f"plant: expected a jaxetc.Plant or a state-space model, got {type(plant).__name__}") from None


def _codesign_at(plant: Plant, w, s_rel: float, s0: float, t_safety: float, polish_: bool, d) -> Design:
    n, nu, ny = plant.n, plant.nu, plant.ny
    s = s_rel * s0
    pw = working_plant(plant, d, s)
    sol = codesign_lmi(n, nu, ny).solve(pw, w)
    ctrl_w, P_rec = reconstruct_controller(pw, sol)  # (11)
    # a balanced realisation of the same controller (diagonal similarity, powers of two): better
    # conditioned LMIs and simulations; P follows by congruence
    dc = balancing_scale(Plant(ctrl_w.A, ctrl_w.B, ctrl_w.C))
    ctrl_w = Controller((ctrl_w.A * dc[None, :]) / dc[:, None], ctrl_w.B / dc[:, None], ctrl_w.C * dc[None, :])
    tc = np.concatenate([np.ones(n), dc])
    P_rec = P_rec * tc[:, None] * tc[None, :]
    # controller back on the original time scale (its coordinates are its own)
    ctrl = Controller(ctrl_w.A / s, ctrl_w.B / s, ctrl_w.C)
    cl = closed_loop(plant, ctrl)
    cl_w = closed_loop(pw, ctrl_w)
    cert, mu, eps1, T, b = certify_trigger(
        cl, cl_w, sol.mu, 1.0 / sol.eps, s, d, [("recovered from X, Y, U, V", P_rec)], t_safety
    )
    lmi = {
        # Theorem 1: gamma = sqrt(mu), eps1 = 1 / eps; mapped back from the working frame
        "mu": sol.mu / s**2,
        "eps": sol.eps * s**2,
        "alpha": sol.alpha / s,
        "beta": sol.beta / s,
        "eps_mu": sol.mu * sol.eps,
        "weights": list(w),
        "time_scale": s_rel,
        "plant_time_scale": s0,
        "time_scale_abs": s,
        "status": sol.status,
        "solve_time": sol.solve_time,
        "mu_backoff": b,
        "state_scaling": d.tolist(),
        "solved": {"mu": sol.mu, "eps": sol.eps, "alpha": sol.alpha, "beta": sol.beta},
    }
    design = Design(
        plant=plant,
        controller=ctrl,
        gamma=math.sqrt(mu),
        eps1=eps1,
        T=T,
        lmi=lmi,
        certificate=cert,
        method="codesign",
        info={"t_safety": t_safety},
    )
    if polish_:
        design = polish(design, t_safety=t_safety, _work=(cl_w, s, d))
    return design


def codesign(
    plant,
    weights=(1.0, 1.0, 1.0, 0.0),
    time_scale: float | str = 1.0,
    polish: bool = False,
    t_safety: float = DEFAULT_T_SAFETY,
    balance: bool = True,
    criterion: str = "T",
    allow_uncertified: bool = False,
    check_plant: bool = True,
) -> Design:
    """Certified co-design of controller and trigger: Theorem 1 with the weights of (19)/(21).

    Arguments:
    - `plant`: a `Plant`, or a continuous-time state-space model with D = 0 (python-control's).
    - `weights`: `(l1, l2, l3[, l4])` on `(mu, alpha, beta, eps)`, all >= 0, not all zero; three
      weights are problem (19), four problem (21).
    - `time_scale`: the scale `S` at which the LMIs are solved, relative to the plant's own
      (`timescale.plant_time_scale`, 1 for the paper's plant), or `"auto"`: a search over
      `timescale.AUTO_SCALES` for the certified design with the largest `T` (`criterion="T"`) or the
      smallest weighted objective mapped back (`"objective"`).
    - `polish`: re-solve (8) for the smallest `mu` at the same `eps1` (see `polish`).
    - `t_safety`: `T = (1 - t_safety) MASP`, `0 < t_safety < 1`.

    Returns a `Design` with its float64 certificate. Raises `InputError`, `NotStabilizableError`,
    `InfeasibleError`, `CertificationError` (unless `allow_uncertified`).
    """
    plant = as_plant(plant)
    w = checks.weights(weights)
    if criterion not in ("T", "objective"):
        raise InputError(f"criterion: expected 'T' or 'objective', got {criterion!r}")
    t_safety = checks.fraction(t_safety, "t_safety")
    ts = checks.time_scale(time_scale)
    if check_plant:
        plant.check_stabilizable_detectable()
    s0 = plant_time_scale(plant)
    d = own_balancing(plant) if balance else np.ones(plant.n)
    if ts == "auto":
        design = auto_time_scale(lambda S: _codesign_at(plant, w, S, s0, t_safety, polish, d), criterion)
        return raise_uncertified(design, allow_uncertified, "co-design")
    design = _codesign_at(plant, w, ts, s0, t_safety, polish, d)
    return raise_uncertified(design, allow_uncertified, f"co-design at time scale {ts:g}")


class Designer:
    """Reusable co-design for one plant: `Designer(plant).solve(weights, time_scale)`.

    The compiled cvxpy problem is shared for all plants of one size (cvxpy Parameters, DPP)."""

    def __init__(self, plant, **kw):
        self.plant = as_plant(plant)
        self.kw = kw
        self.plant.check_stabilizable_detectable()

    def solve(self, weights, time_scale=1.0, **kw):
        opts = dict(self.kw)
        opts.update(kw)
        return codesign(self.plant, weights, time_scale=time_scale, check_plant=False, **opts)
