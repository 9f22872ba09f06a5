"""The certified trigger of a fixed controller: condition (8) solved, backed off, certified, polished.

The working frame. The LMIs are solved for the plant in balanced state coordinates `xp = diag(d) xt`
(powers of two: exact in floating point) on a time scale `s`: `(s D^-1 A D, s D^-1 B, C D)`. Condition
(8) is covariant under both (the paper's Theorem 1 and its proof): with `A -> s A`, `B -> s B` and the
controller's `Ac -> s Ac`, `Bc -> s Bc`, a solution maps as `P -> s P`, `mu -> s^2 mu`,
`eps1 -> s^2 eps1`, `T -> T / s`; and the state congruence `diag(d, 1)` preserves definiteness. Every
design is certified on the ORIGINAL plant (`certify.check_certificate`, in the balanced coordinates).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ..document import Design
from ..errors import CertificationError, InfeasibleError, InputError, SolverError
from ..model import DEFAULT_T_SAFETY, Plant, balancing_scale, closed_loop, dwell_time, masp
from .certificate import Certificate, check_certificate
from .lmi import CodesignLMI, EmulationLMI, find_lyapunov

__all__ = ["working_plant", "certify_trigger", "polish", "certify", "raise_uncertified", "BACKOFF"]

# back-off steps for mu (relative), tried in order until (8) certifies
BACKOFF = (0.0, 1e-6, 1e-4, 1e-3, 1e-2)
# a certificate whose margins exceed CLEAR * tol ends the back-off; otherwise the best one is kept
CLEAR = 10.0
# relative precision of the bisection on mu when the polishing LMI's optimum does not certify
POLISH_RTOL = 1e-3


@functools.lru_cache(maxsize=16)
def codesign_lmi(n, nu, ny) -> CodesignLMI:
    return CodesignLMI(n, nu, ny)


@functools.lru_cache(maxsize=16)
def emulation_lmi(nx, ne, ny) -> EmulationLMI:
    return EmulationLMI(nx, ne, ny)


def working_plant(plant: Plant, d: np.ndarray, s: float) -> Plant:
    """The plant in balanced coordinates `xp = diag(d) xt`, on the time scale `s` (scaled before it is
    balanced, so that a plant of large entries with a short time scale does not overflow on the way)."""
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        A = (s * plant.A) * (d[None, :] / d[:, None])
        B = (s * plant.B) / d[:, None]
        C = plant.C * d[None, :]
    if not all(np.all(np.isfinite(M)) for M in (A, B, C)):
        big = max(float(np.max(np.abs(M))) for M in (plant.A, plant.B, plant.C))
        raise InputError(
            f"plant: its matrices (entries up to {big:.3g}) overflow float64 once balanced and on the "
            "time scale of the LMIs; express the plant in other units of its states, inputs or outputs"
        )
    return Plant(A, B, C)


def own_balancing(plant: Plant) -> np.ndarray:
    """The balancing state scaling of the plant in its own time (`timescale.plant_time_scale`), so
    that a plant sped up or slowed down by a power of ten is balanced the same way."""
    from .timescale import plant_time_scale

    return balancing_scale(plant.scaled(plant_time_scale(plant)))


def working_loop(plant: Plant, controller, d: np.ndarray, s: float):
    """The closed loop in the LMIs' coordinates: the plant balanced by `d`, plant and controller on the time scale `s`."""
    return closed_loop(working_plant(plant, d, s), controller.time_scaled(s))


def _score(cert: Certificate):
    m = cert.lmi8_margin if np.isfinite(cert.lmi8_margin) else -np.inf
    p = cert.P_margin if np.isfinite(cert.P_margin) else -np.inf
    return (cert.certified, min(m, p))


def _regularised(P: np.ndarray) -> np.ndarray:
    """P moved towards the identity by a relative 1e-6 of its norm: a P on the boundary of the
    positive definite cone becomes interior (another candidate, certified like any other)."""
    P = 0.5 * (P + P.T)
    return P + 1e-6 * np.linalg.norm(P, 2) * np.eye(P.shape[0])


def certify_trigger(cl_orig, cl_work, mu_w, eps1_w, s, d, P_candidates, t_safety):
    """A certified `(P, mu, eps1, T)` of (8) for a fixed controller, backing off mu if needed.

    `cl_work`, `mu_w`, `eps1_w` live in the working frame; the check is on the original loop. The
    candidates for P: those given (recovered from the LMIs), each also regularised, then the
    max-margin Lyapunov search of (8) at each back-off of mu. Returns (Certificate, mu, eps1, T, backoff)
    for the best candidate (certified if any is).
    """
    best = None
    for k, b in enumerate(BACKOFF):
        mu_wb = mu_w * (1.0 + b)
        mu = mu_wb / s**2
        eps1 = eps1_w / s**2
        T = dwell_time(math.sqrt(mu), cl_orig.L, t_safety)
        cands = []
        if k == 0:
            for source, Pw in P_candidates:
                cands += [(source, Pw), (source + ", regularised", _regularised(Pw))]
        P_w = find_lyapunov(cl_work, mu_wb, eps1_w)
        if P_w is not None:
            cands.append(("lyapunov search" + (f", mu backed off by {b:g}" if b else ""), P_w))
        for source, Pw in cands:
            cert = check_certificate(cl_orig, Pw / s, mu, eps1, T, P_source=source, state_scaling=d)
            if best is None or _score(cert) > _score(best[0]):
                best = (cert, mu, eps1, T, b)
        if best is not None and best[0].certified and min(best[0].lmi8_margin, best[0].P_margin) >= CLEAR * best[0].tol:
            return best
    return best


def raise_uncertified(design: Design, allow_uncertified: bool, what: str) -> Design:
    if design.certified or allow_uncertified:
        return design
    reasons = "; ".join(design.certificate.reasons) if design.certificate is not None else "no certificate"
    raise CertificationError(f"{what}: the design could not be certified in float64 ({reasons})")


def polish(design: Design, t_safety: float | None = None, _work=None) -> Design:
    """Trigger polishing: for the design's controller, the smallest `mu` of (8) at the same `eps1`.

    The LMIs of Theorem 1 are sufficient for (8) and conservative; re-solving (8) in `(P, mu)` keeps
    the same guarantee with a smaller `gamma`, hence a larger MASP (15). The co-designed trigger is kept
    in `trigger_codesign`, the polished one becomes the design's trigger.
    """
    if t_safety is None:
        t_safety = design.info.get("t_safety", DEFAULT_T_SAFETY)
    plant, ctrl = design.plant, design.controller
    cl = closed_loop(plant, ctrl)
    if _work is None:
        lmi = design.lmi or {}
        s = float(lmi.get("time_scale_abs", lmi.get("time_scale", 1.0)))
        d = np.asarray(lmi["state_scaling"], float) if lmi.get("state_scaling") is not None else own_balancing(plant)
        cl_w = working_loop(plant, ctrl, d, s)
    else:
        cl_w, s, d = _work
    eps1_w = design.eps1 * s**2
    nx, ne, ny = cl.A1.shape[0], cl.B1.shape[1], cl.Cbar.shape[0]
    try:
        P_w, mu_w, status = emulation_lmi(nx, ne, ny).solve_fixed_eps1(cl_w, eps1_w)
    except (InfeasibleError, SolverError) as exc:
        return dataclasses.replace(
            design, polish={"improved": False, "status": f"polishing LMI failed: {exc}", "certified": False}
        )
    cert, mu, eps1, T, b = certify_trigger(cl, cl_w, mu_w, eps1_w, s, d, [("polishing LMI (8)", P_w)], t_safety)
    if not cert.certified and mu_w < design.mu * s**2:
        # the solver's optimum sits on (or beyond) the boundary: bisect in log mu between it and
        # the certified co-designed mu, certifying each point with the Lyapunov search
        lo, hi = mu_w, design.mu * s**2
        best = None
        while hi / lo > 1.0 + POLISH_RTOL:
            mid = math.sqrt(lo * hi)
            c = certify_trigger(cl, cl_w, mid, eps1_w, s, d, [], t_safety)
            if c is not None and c[0].certified:
                hi, best = mid, c
            else:
                lo = mid
        if best is not None:
            cert, mu, eps1, T, b = best
            status = f"{status}; bisection to {POLISH_RTOL:g}"
    if not cert.certified or mu >= design.mu:
        # polishing gave nothing certifiably better: keep the co-designed trigger
        return dataclasses.replace(
            design, polish={"improved": False, "mu": mu, "T": T, "status": status, "certified": cert.certified}
        )
    before = {"gamma": design.gamma, "eps1": design.eps1, "T": design.T, "mu": design.mu, "masp": design.masp}
    return dataclasses.replace(
        design,
        gamma=math.sqrt(mu),
        eps1=eps1,
        T=T,
        certificate=cert,
        trigger_codesign=before,
        polish={
            "improved": True,
            "mu": mu,
            "T": T,
            "masp": masp(math.sqrt(mu), cl.L),
            "status": status,
            "mu_backoff": b,
        },
    )


def certify(design: Design, t_safety: float | None = None) -> Certificate:
    """Certify any design (also a hand-written one) for its own trigger: find `P` for (8)."""
    cl = closed_loop(design.plant, design.controller)
    d = own_balancing(design.plant)
    P_w = find_lyapunov(working_loop(design.plant, design.controller, d, 1.0), design.mu, design.eps1)
    if P_w is None:
        return check_certificate(cl, None, design.mu, design.eps1, design.T)
    return check_certificate(cl, P_w, design.mu, design.eps1, design.T, P_source="lyapunov search", state_scaling=d)
