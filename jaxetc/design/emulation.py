"""Emulation design: the trigger of (8) for a GIVEN controller (the condition the paper's proof of
Theorem 1 establishes; for a fixed controller it is an LMI in `P, mu, eps1`)."""

from __future__ import annotations

import math

import numpy as np

from .. import checks
from ..document import Design
from ..errors import InfeasibleError
from ..model import DEFAULT_T_SAFETY, Controller, StaticGain, closed_loop
from .codesign import as_plant
from .timescale import plant_time_scale
from .trigger import certify_trigger, emulation_lmi, own_balancing, raise_uncertified, working_loop

__all__ = ["emulate"]


def emulate(
    plant,
    controller,
    weights=(1.0, 1.0),
    eps1: float | None = None,
    time_scale: float = 1.0,
    t_safety: float = DEFAULT_T_SAFETY,
    allow_uncertified: bool = False,
) -> Design:
    """Emulation design for a GIVEN controller: condition (8) in `(P, mu, eps1)`.

    The controller may be the paper's dynamic controller (3) or a static gain `u = K y_hat` (`StaticGain`,
    state feedback on a plant with `C = I`): (8) and its certificate are the same with `x = xp`, `e = e_y`.

    With `eps1` given: the smallest `mu` at that `eps1`. Otherwise `min w_mu mu + w_eps eps`,
    `eps = 1/eps1`, over the Schur form of (8), default weights `(1, 1)` (minimising `mu` alone
    is degenerate: its infimum is approached as `eps1 -> 0`, where the trigger reduces to `tau >= T`).
    `time_scale` is relative to the plant's own, as in `codesign`.
    """
    from ..document import load_controller

    plant = as_plant(plant)
    controller = controller if isinstance(controller, Controller | StaticGain) else load_controller(controller)
    controller.check_fits(plant)
    w = checks.weights(weights, n=2, what="weights (w_mu, w_eps)")
    S = checks.time_scale(time_scale, allow_auto=False)
    t_safety = checks.fraction(t_safety, "t_safety")
    cl = closed_loop(plant, controller)
    eigmax = float(np.max(np.linalg.eigvals(cl.A1).real))
    if eigmax >= 0:
        raise InfeasibleError(
            f"controller: the closed loop is not stable (A1 has an eigenvalue with real part {eigmax:.4g}); "
            "condition (8) cannot hold"
        )
    s0 = plant_time_scale(plant)
    s = S * s0
    d = own_balancing(plant)
    cl_w = working_loop(plant, controller, d, s)
    nx, ne, ny = cl.A1.shape[0], cl.B1.shape[1], cl.Cbar.shape[0]
    prob = emulation_lmi(nx, ne, ny)
    if eps1 is not None:
        eps1 = checks.positive_number(eps1, "eps1")
        try:
            P_w, mu_w, status = prob.solve_fixed_eps1(cl_w, eps1 * s**2)
        except InfeasibleError:  # its message has the working frame's eps1
            raise InfeasibleError(
                f"condition (8) is infeasible at eps1 = {eps1:.6g} for this controller"
                + (f" (solved at time scale {S:g})" if S != 1 else "")
            ) from None
        eps1_w = eps1 * s**2
    else:
        P_w, mu_w, eps1_w, status = prob.solve_free(cl_w, w)
    cert, mu, e1, T, b = certify_trigger(cl, cl_w, mu_w, eps1_w, s, d, [("emulation LMI (8)", P_w)], t_safety)
    design = Design(
        plant=plant,
        controller=controller,
        gamma=math.sqrt(mu),
        eps1=e1,
        T=T,
        certificate=cert,
        method="emulation",
        lmi={
            "mu": mu,
            "eps": 1.0 / e1,
            "alpha": None,
            "beta": None,
            "eps_mu": mu / e1,
            "weights": list(w) if eps1 is None else None,
            "eps1_fixed": eps1,
            "time_scale": S,
            "plant_time_scale": s0,
            "time_scale_abs": s,
            "status": status,
            "mu_backoff": b,
            "state_scaling": d.tolist(),
        },
        info={"t_safety": t_safety},
    )
    return raise_uncertified(design, allow_uncertified, "emulation design")
