"""Co-design (Theorem 1, problems (19) and (21)), emulation design (8), polishing, time scale.

This module imports cvxpy; the simulator never imports it.

Time scale: for `A -> s A, B -> s B` the emulation condition (8) is covariant
(`P -> s P`, `mu -> s^2 mu`, `eps1 -> s^2 eps1`, `T -> T / s`) while the LMIs (9)-(10) are not. We
solve them for the plant `(s A, s B, C)` and map the design back:
`Ac = Ac_s / s`, `Bc = Bc_s / s`, `Cc = Cc_s`, `mu = mu_s / s^2`, `eps = s^2 eps_s`, `P = P_s / s`.
Before that the plant's state is balanced (`scipy.linalg.matrix_balance`, powers of two, exact):
`xp = D xt`, which leaves (8) invariant up to the congruence `diag(D, I)`.
Every design is certified on the ORIGINAL plant (`_certify.check_certificate`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ._certify import Certificate, check_certificate
from ._document import Design
from ._errors import CertificationError, InfeasibleError, InputError, SolverError
from ._lmi import CodesignLMI, EmulationLMI, find_lyapunov, reconstruct_controller
from ._model import DEFAULT_T_SAFETY, Controller, Plant, balancing_scale, closed_loop, dwell_time, masp

__all__ = ["codesign", "emulate", "polish", "certify", "check_weights", "AUTO_SCALES", "Designer"]

# back-off steps for mu (relative), tried in order until (8) certifies
BACKOFF = (0.0, 1e-6, 1e-4, 1e-3, 1e-2)
# a certificate whose margins exceed CLEAR * tol ends the back-off; otherwise the best one is kept
CLEAR = 10.0
# relative precision of the bisection on mu when the polishing LMI's optimum does not certify
POLISH_RTOL = 1e-3
# coarse grid of `--time-scale auto`, refined by a golden-section search in log s
AUTO_SCALES = tuple(10.0 ** np.arange(-2.0, 1.01, 0.25))


def check_weights(weights, n: int = 4, what: str = "weights") -> tuple:
    try:
        w = [float(x) for x in weights]
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected {n} numbers l1,...,l{n}, got {weights!r}") from None
    if len(w) == n - 1 and n == 4:
        w = w + [0.0]  # problem (19)
    if len(w) != n:
        raise InputError(f"{what}: expected {n} numbers (l1,l2,l3[,l4]), got {len(w)}")
    if not all(math.isfinite(x) for x in w):
        raise InputError(f"{what}: expected finite numbers, got {w}")
    if any(x < 0 for x in w):
        raise InputError(f"{what}: expected weights >= 0, got {w}")
    if not any(x > 0 for x in w):
        raise InputError(f"{what}: expected at least one positive weight, got all zero")
    return tuple(w)


@functools.lru_cache(maxsize=16)
def _codesign_lmi(n, nu, ny) -> CodesignLMI:
    return CodesignLMI(n, nu, ny)


@functools.lru_cache(maxsize=16)
def _emulation_lmi(nx, ne, ny) -> EmulationLMI:
    return EmulationLMI(nx, ne, ny)


def _transform(plant: Plant, d: np.ndarray, s: float) -> Plant:
    """The plant in balanced coordinates `xp = diag(d) xt`, on the time scale s."""
    A = (plant.A * d[None, :]) / d[:, None]
    B = plant.B / d[:, None]
    C = plant.C * d[None, :]
    return Plant(s * A, s * B, C)


def _certify_trigger(cl_orig, cl_work, mu_w, eps1_w, s, d, P_candidates, t_safety):
    """Find a certified `(P, mu, eps1, T)` for a fixed controller, backing off mu if needed.

    `cl_work`, `mu_w`, `eps1_w` live on the working scale; the check is on the original loop.
    Returns (Certificate, mu, eps1, T, backoff).
    """
    best = None
    for k, b in enumerate(BACKOFF):
        mu_wb = mu_w * (1.0 + b)
        mu = mu_wb / s**2
        eps1 = eps1_w / s**2
        T = dwell_time(math.sqrt(mu), cl_orig.L, t_safety)
        cands = list(P_candidates) if k == 0 else []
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


def _score(cert: Certificate):
    m = cert.lmi8_margin if np.isfinite(cert.lmi8_margin) else -np.inf
    p = cert.P_margin if np.isfinite(cert.P_margin) else -np.inf
    return (cert.certified, min(m, p))


def _codesign_at(plant: Plant, w, s: float, t_safety: float, polish_: bool, d) -> Design:
    n, nu, ny = plant.n, plant.nu, plant.ny
    pw = _transform(plant, d, s)
    sol = _codesign_lmi(n, nu, ny).solve(pw, w)
    ctrl_w, P_rec = reconstruct_controller(pw, sol)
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
    cert, mu, eps1, T, b = _certify_trigger(cl, cl_w, sol.mu, 1.0 / sol.eps, s, d, [("recovered from X, Y, U, V", P_rec)], t_safety)
    lmi = {
        "mu": sol.mu / s**2, "eps": sol.eps * s**2, "alpha": sol.alpha / s, "beta": sol.beta / s,
        "eps_mu": sol.mu * sol.eps, "weights": list(w), "time_scale": s, "status": sol.status,
        "solve_time": sol.solve_time, "mu_backoff": b, "state_scaling": d.tolist(),
        "solved": {"mu": sol.mu, "eps": sol.eps, "alpha": sol.alpha, "beta": sol.beta},
    }
    design = Design(
        plant=plant, controller=ctrl, gamma=math.sqrt(mu), eps1=eps1, T=T, lmi=lmi, certificate=cert,
        method="codesign", info={"t_safety": t_safety},
    )
    if polish_:
        design = polish(design, t_safety=t_safety, _work=(cl_w, s, d))
    return design


def _objective(design: Design) -> float:
    l = design.lmi
    w = l["weights"]
    return w[0] * l["mu"] + w[1] * l["alpha"] + w[2] * l["beta"] + w[3] * l["eps"]


def _raise_uncertified(design: Design, allow_uncertified: bool, what: str):
    if design.certified or allow_uncertified:
        return design
    reasons = "; ".join(design.certificate.reasons) if design.certificate is not None else "no certificate"
    raise CertificationError(f"{what}: the design could not be certified in float64 ({reasons})")


def codesign(
    plant: Plant,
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
    - `weights`: `(l1, l2, l3[, l4])` on `(mu, alpha, beta, eps)`, all >= 0, not all zero.
    - `time_scale`: a positive number `s` (solve for `(s A, s B, C)` and map back) or `"auto"`:
      a search over `AUTO_SCALES`, refined by golden section in `log s`, for the certified design with
      the largest `T` (`criterion="T"`) or the smallest weighted objective mapped back (`"objective"`).
    - `polish`: re-solve (8) for the smallest `mu` at the same `eps1` (see `polish`).
    - `t_safety`: `T = (1 - t_safety) MASP`.

    Raises `InputError`, `NotStabilizableError`, `InfeasibleError`, `CertificationError`.
    """
    if not isinstance(plant, Plant):
        raise InputError(f"plant: expected a jaxetc.Plant, got {type(plant).__name__}")
    w = check_weights(weights)
    if criterion not in ("T", "objective"):
        raise InputError(f"criterion: expected 'T' or 'objective', got {criterion!r}")
    if not (0.0 < float(t_safety) < 1.0):
        raise InputError(f"t_safety: expected a relative safety factor in (0, 1), got {t_safety}")
    if check_plant:
        plant.check_stabilizable_detectable()
    d = balancing_scale(plant) if balance else np.ones(plant.n)
    if isinstance(time_scale, str):
        if time_scale != "auto":
            raise InputError(f"time_scale: expected a positive number or 'auto', got {time_scale!r}")
        return _raise_uncertified(_auto(plant, w, t_safety, polish, d, criterion), allow_uncertified, "co-design")
    s = float(time_scale)
    if not (math.isfinite(s) and s > 0):
        raise InputError(f"time_scale: expected a positive number or 'auto', got {time_scale!r}")
    design = _codesign_at(plant, w, s, t_safety, polish, d)
    return _raise_uncertified(design, allow_uncertified, f"co-design at time scale {s:g}")


def _auto(plant, w, t_safety, polish_, d, criterion):
    """Coarse grid over AUTO_SCALES, then golden section in log s around the best certified point."""
    tried = {}

    def value(design):
        if design is None or not design.certified:
            return -math.inf
        return design.T if criterion == "T" else -_objective(design)

    def at(logs):
        key = round(float(logs), 6)
        if key not in tried:
            try:
                tried[key] = _codesign_at(plant, w, 10.0**key, t_safety, polish_, d)
            except (InfeasibleError, SolverError, CertificationError, np.linalg.LinAlgError):
                tried[key] = None
        return value(tried[key])

    grid = [math.log10(s) for s in AUTO_SCALES]
    vals = [at(g) for g in grid]
    i = int(np.argmax(vals))
    if not math.isfinite(vals[i]):
        raise InfeasibleError(
            "no time scale in 1e-2..1e1 gave a certified co-design; the LMIs are only sufficient "
            "(try an emulation design for a given controller)"
        )
    lo = grid[max(i - 1, 0)]
    hi = grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, e = b - g * (b - a), a + g * (b - a)
    for _ in range(8):
        if at(c) >= at(e):
            b, e = e, c
            c = b - g * (b - a)
        else:
            a, c = c, e
            e = a + g * (b - a)
    best_key = max(tried, key=lambda k: value(tried[k]))
    design = tried[best_key]
    info = dict(design.info)
    info["time_scale_search"] = {
        "criterion": criterion,
        "tried": [{"time_scale": 10.0**k, "value": (None if not math.isfinite(value(v)) else value(v))} for k, v in sorted(tried.items())],
        "best_time_scale": 10.0**best_key,
    }
    return dataclasses.replace(design, info=info)


def polish(design: Design, t_safety: float | None = None, _work=None) -> Design:
    """Trigger polishing: for the design's controller, the smallest `mu` of (8) at the same `eps1`.

    The LMIs of Theorem 1 are sufficient for (8) and conservative; re-solving (8) in `(P, mu)` keeps
    the same guarantee with a smaller `gamma`, hence a larger MASP. The co-designed trigger is kept
    in `trigger_codesign`, the polished one becomes the design's trigger.
    """
    if t_safety is None:
        t_safety = design.info.get("t_safety", DEFAULT_T_SAFETY)
    plant, ctrl = design.plant, design.controller
    cl = closed_loop(plant, ctrl)
    if _work is None:
        d = balancing_scale(plant)
        s = float((design.lmi or {}).get("time_scale", 1.0))
        cl_w = closed_loop(_transform(plant, d, s), Controller(s * ctrl.A, s * ctrl.B, ctrl.C))
    else:
        cl_w, s, d = _work
    eps1_w = design.eps1 * s**2
    nx, ne, ny = cl.A1.shape[0], cl.B1.shape[1], cl.Cbar.shape[0]
    P_w, mu_w, status = _emulation_lmi(nx, ne, ny).solve_fixed_eps1(cl_w, eps1_w)
    cert, mu, eps1, T, b = _certify_trigger(cl, cl_w, mu_w, eps1_w, s, d, [("polishing LMI (8)", P_w)], t_safety)
    if not cert.certified and mu_w < design.mu * s**2:
        # the solver's optimum sits on (or beyond) the boundary: bisect in log mu between it and
        # the certified co-designed mu, certifying each point with the Lyapunov search
        lo, hi = mu_w, design.mu * s**2
        best = None
        while hi / lo > 1.0 + POLISH_RTOL:
            mid = math.sqrt(lo * hi)
            c = _certify_trigger(cl, cl_w, mid, eps1_w, s, d, [], t_safety)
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
        design, gamma=math.sqrt(mu), eps1=eps1, T=T, certificate=cert, trigger_codesign=before,
        polish={"improved": True, "mu": mu, "T": T, "masp": masp(math.sqrt(mu), cl.L), "status": status, "mu_backoff": b},
    )


def emulate(
    plant: Plant,
    controller: Controller,
    weights=(1.0, 1.0),
    eps1: float | None = None,
    time_scale: float = 1.0,
    t_safety: float = DEFAULT_T_SAFETY,
    allow_uncertified: bool = False,
) -> Design:
    """Emulation design for a GIVEN controller: condition (8) in `(P, mu, eps1)`.

    With `eps1` given: the smallest `mu` at that `eps1`. Otherwise `min w_mu mu + w_eps eps`,
    `eps = 1/eps1`, over the Schur form of (8), default weights `(1, 1)` (minimising `mu` alone
    is degenerate: its infimum is approached as `eps1 -> 0`, where the trigger reduces to `tau >= T`).
    """
    if not isinstance(plant, Plant):
        raise InputError(f"plant: expected a jaxetc.Plant, got {type(plant).__name__}")
    if not isinstance(controller, Controller):
        raise InputError(f"controller: expected a jaxetc.Controller, got {type(controller).__name__}")
    controller.check_fits(plant)
    w = check_weights(weights, n=2, what="weights (w_mu, w_eps)")
    s = float(time_scale)
    if not (math.isfinite(s) and s > 0):
        raise InputError(f"time_scale: expected a positive number, got {time_scale!r}")
    cl = closed_loop(plant, controller)
    eigmax = float(np.max(np.linalg.eigvals(cl.A1).real))
    if eigmax >= 0:
        raise InfeasibleError(
            f"controller: the closed loop is not stable (A1 has an eigenvalue with real part {eigmax:.4g}); "
            "condition (8) cannot hold"
        )
    d = balancing_scale(plant)
    cl_w = closed_loop(_transform(plant, d, s), Controller(s * controller.A, s * controller.B, controller.C))
    nx, ne, ny = cl.A1.shape[0], cl.B1.shape[1], cl.Cbar.shape[0]
    prob = _emulation_lmi(nx, ne, ny)
    if eps1 is not None:
        eps1 = float(eps1)
        if not (math.isfinite(eps1) and eps1 > 0):
            raise InputError(f"eps1: expected a positive number, got {eps1}")
        P_w, mu_w, status = prob.solve_fixed_eps1(cl_w, eps1 * s**2)
        eps1_w = eps1 * s**2
    else:
        P_w, mu_w, eps1_w, status = prob.solve_free(cl_w, w)
    cert, mu, e1, T, b = _certify_trigger(cl, cl_w, mu_w, eps1_w, s, d, [("emulation LMI (8)", P_w)], t_safety)
    design = Design(
        plant=plant, controller=controller, gamma=math.sqrt(mu), eps1=e1, T=T, certificate=cert, method="emulation",
        lmi={"mu": mu, "eps": 1.0 / e1, "alpha": None, "beta": None, "eps_mu": mu / e1,
             "weights": list(w) if eps1 is None else None, "eps1_fixed": eps1, "time_scale": s,
             "status": status, "mu_backoff": b},
        info={"t_safety": t_safety},
    )
    return _raise_uncertified(design, allow_uncertified, "emulation design")


def certify(design: Design, t_safety: float | None = None) -> Certificate:
    """Certify any design (also a hand-written one) for its own trigger: find `P` for (8)."""
    cl = closed_loop(design.plant, design.controller)
    d = balancing_scale(design.plant)
    if t_safety is None:
        t_safety = DEFAULT_T_SAFETY
    P_w = find_lyapunov(closed_loop(_transform(design.plant, d, 1.0), design.controller), design.mu, design.eps1)
    if P_w is None:
        return check_certificate(cl, None, design.mu, design.eps1, design.T)
    return check_certificate(cl, P_w, design.mu, design.eps1, design.T, P_source="lyapunov search", state_scaling=d)


class Designer:
    """Reusable co-design for one plant: `Designer(plant).solve(weights, time_scale)`.

    The compiled cvxpy problem is shared for all plants of one size (cvxpy Parameters).
    """

    def __init__(self, plant: Plant, **kw):
        self.plant = plant
        self.kw = kw
        plant.check_stabilizable_detectable()

    def solve(self, weights, time_scale=1.0, **kw):
        opts = dict(self.kw)
        opts.update(kw)
        return codesign(self.plant, weights, time_scale=time_scale, check_plant=False, **opts)

