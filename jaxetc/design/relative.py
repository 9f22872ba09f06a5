"""The certificate of Tabuada's relative rule `|e| >= sigma |x|` (IEEE TAC 52(9), 2007), re-checked in float64.

For state feedback `u = K x_hat` on a plant with `C = I` (`x' = A1 x + B1 e`, `A1 = A + B K`, `B1 = B K`), the
rule checked continuously keeps `|e|^2 <= sigma^2 |x|^2` along every flow. With `V = x' P x`, the S-procedure
form of Tabuada's condition,

    M(P) = [[A1'P + P A1 + sigma^2 I, P B1], [B1'P, -I]] < 0,   P > 0,

gives `V' = (x, e)' M (x, e) - (sigma^2 |x|^2 - |e|^2) <= -m |(x, e)|^2` on the flow set: global asymptotic
stability, and with Girard's memory `eta' = -lam eta + s` (`s = sigma^2 |x|^2 - |e|^2`, `eta >= 0` as for the
dynamic rule, `docs/dynamic-rule.md`) `(V + eta)' <= -m |(x, e)|^2 - lam eta`. The inter-transmission times are
at least `rules.tabuada.min_interevent_bound` (a memory only delays a transmission: it fires when
`s <= -eta / theta <= 0`).

The `P` is the Lyapunov solution of `A1'P + P A1 = -I` scaled by `1 / (2 |P B1|^2)` (the scale that makes `M`
most negative; it certifies `sigma < 1 / (2 |P B1|)`, Tabuada's own condition), else the `P` of largest margin
found by an SDP (cvxpy, Clarabel). Either is only a candidate: the margins below are computed here, in float64,
relative to the size of the terms summed (`certificate.default_tol`, as for (8)).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..model import ClosedLoop
from ..rules.tabuada import min_interevent_bound
from .certificate import default_tol

__all__ = ["relative_lhs", "check_relative", "certify_relative"]


def relative_lhs(cl: ClosedLoop, P: np.ndarray, sigma: float) -> np.ndarray:
    """`M(P)` of the S-procedure form of Tabuada's condition, symmetrised."""
    P = 0.5 * (P + P.T)
    nx, ne = cl.nx, cl.ne
    tl = cl.A1.T @ P + P @ cl.A1 + sigma**2 * np.eye(nx)
    tr = P @ cl.B1
    M = np.block([[tl, tr], [tr.T, -np.eye(ne)]])
    return 0.5 * (M + M.T)


def check_relative(cl: ClosedLoop, P: np.ndarray, sigma: float) -> dict:
    """The float64 margins of `P` for `sigma`: `{"ok", "relative": -lambda_max(M) / scale, "P": lambda_min / |P|,
    "tol"}`; `scale = 2 |A1'P| + sigma^2 + 2 |P B1| + 1` bounds the rounding of forming `M` (times `dim u`)."""
    nrm = lambda A: float(np.linalg.norm(A, 2))  # noqa: E731
    P = 0.5 * (np.asarray(P, float) + np.asarray(P, float).T)
    tol = default_tol(cl.nx + cl.ne)
    if not np.all(np.isfinite(P)):
        return {"ok": False, "relative": float("nan"), "P": float("nan"), "tol": tol}
    eig_p = np.linalg.eigvalsh(P)
    p_margin = float(eig_p[0] / max(abs(eig_p[-1]), 1e-300))
    scale = 2 * nrm(cl.A1.T @ P) + sigma**2 + 2 * nrm(P @ cl.B1) + 1.0
    m = float(-np.linalg.eigvalsh(relative_lhs(cl, P, sigma))[-1] / scale)
    return {"ok": bool(m > tol and p_margin > tol), "relative": m, "P": p_margin, "tol": tol}


def _lyapunov_candidate(cl: ClosedLoop) -> np.ndarray | None:
    with np.errstate(all="ignore"):
        P = scipy.linalg.solve_continuous_lyapunov(cl.A1.T, -np.eye(cl.nx))
        beta = float(np.linalg.norm(P @ cl.B1, 2))
    if not (np.all(np.isfinite(P)) and beta > 0):
        return None
    return P / (2 * beta**2)


def _sdp_candidate(cl: ClosedLoop, sigma: float) -> np.ndarray | None:
    import cvxpy as cp  # deferred on purpose: the Lyapunov candidate usually certifies without it

    nx, ne = cl.nx, cl.ne
    P = cp.Variable((nx, nx), symmetric=True)
    t = cp.Variable()
    M = cp.bmat([[cl.A1.T @ P + P @ cl.A1 + sigma**2 * np.eye(nx), P @ cl.B1], [cl.B1.T @ P, -np.eye(ne)]])
    M = 0.5 * (M + M.T)
    cons = [M << -t * np.eye(nx + ne), P >> t * np.eye(nx), t <= 1]
    prob = cp.Problem(cp.Maximize(t), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return None
    if P.value is None or t.value is None or not float(t.value) > 0:
        return None
    return np.asarray(P.value, float)


def certify_relative(cl: ClosedLoop, sigma: float) -> dict:
    """Tabuada's condition for `sigma` on the loop: `{"ok", "P", "P_source", "margins", "tau_bound", "reason"}`,
    the margins computed in float64 (`check_relative`); `tau_bound` Tabuada's lower bound on the
    inter-transmission times."""
    tau = min_interevent_bound(cl.A1, cl.B1, sigma)
    best = None
    for source, make in (
        ("Lyapunov equation", lambda: _lyapunov_candidate(cl)),
        ("SDP", lambda: _sdp_candidate(cl, sigma)),
    ):
        P = make()
        if P is None:
            continue
        chk = check_relative(cl, P, sigma)
        if best is None or chk["relative"] > best[1]["relative"]:
            best = (P, chk, source)
        if chk["ok"]:
            break
    if best is None:
        return {"ok": False, "P": None, "P_source": "", "margins": {}, "tau_bound": tau, "reason": "no P > 0 was found"}
    P, chk, source = best
    reason = None
    if not chk["ok"]:
        reason = (
            f"Tabuada's condition does not hold for sigma = {sigma:.6g}: the best P has margins "
            f"{chk['relative']:.3g} (M < 0), {chk['P']:.3g} (P > 0), below the certification threshold {chk['tol']:.2g}"
        )
    margins = {"relative": chk["relative"], "P": chk["P"], "tol": chk["tol"]}
    return {"ok": chk["ok"], "P": P, "P_source": source, "margins": margins, "tau_bound": tau, "reason": reason}
