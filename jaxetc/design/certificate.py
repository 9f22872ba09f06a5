"""Float64 certificate of a design: the inequalities the guarantee relies on, with margins.

NumPy only. The certificate checks, independently of any solver status:
- `P > 0` (relative margin `lambda_min(P) / |P|`);
- the left-hand side of (8) negative definite (relative margin `-lambda_max / |M8|`);
- `A1` Hurwitz (margin: `-max Re eig(A1)` relative to `|A1|`);
- `T < MASP(gamma, L)` (margin `1 - T / MASP`).
Margins of (8) are relative to the formation scale `S = 2|A1'P| + |A2'A2| + eps1|Cbar'Cbar| + 2|P B1| + mu`
(the size of the terms summed, which bounds the float64 rounding of forming `M8` and of its
eigenvalues by about `dim * u * S`, `u` the unit round-off). A margin counts as a proof when it
exceeds `tol = CERT_FACTOR * dim * u`, a hundred times that bound; `P` likewise relative to `|P|`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..model import ClosedLoop, masp

__all__ = ["Certificate", "emulation_lhs", "check_certificate", "CERT_TOL", "default_tol", "formation_scale"]

CERT_FACTOR = 100.0
_U = float(np.finfo(np.float64).eps) / 2


def default_tol(dim: int) -> float:
    """The certification threshold for matrices of size `dim`: `CERT_FACTOR * dim * u`."""
    return CERT_FACTOR * dim * _U


CERT_TOL = default_tol(16)  # reported default for documentation; checks use default_tol(dim)


def emulation_lhs(cl: ClosedLoop, P: np.ndarray, mu: float, eps1: float) -> np.ndarray:
    """Left-hand side of the emulation condition (8), symmetrised."""
    P = 0.5 * (P + P.T)
    ne = cl.ne
    top_left = cl.A1.T @ P + P @ cl.A1 + cl.A2.T @ cl.A2 + eps1 * cl.Cbar.T @ cl.Cbar  # (8)
    top_right = P @ cl.B1  # (8)
    M = np.block([[top_left, top_right], [top_right.T, -mu * np.eye(ne)]])
    return 0.5 * (M + M.T)


def formation_scale(cl: ClosedLoop, P: np.ndarray, mu: float, eps1: float) -> float:
    """Sum of the norms of the terms of (8): bounds its float64 rounding error (times dim * u)."""
    nrm = lambda A: float(np.linalg.norm(A, 2))  # noqa: E731
    return 2 * nrm(cl.A1.T @ P) + nrm(cl.A2.T @ cl.A2) + eps1 * nrm(cl.Cbar.T @ cl.Cbar) + 2 * nrm(P @ cl.B1) + abs(mu)


@dataclasses.dataclass(frozen=True)
class Certificate:
    certified: bool
    lmi8_margin: float
    P_margin: float
    hurwitz_margin: float
    T_margin: float
    tol: float
    reasons: tuple[str, ...]
    P: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    P_source: str = ""
    state_scaling: tuple | None = None

    def to_dict(self) -> dict:
        return {
            "certified": bool(self.certified),
            "lmi8_margin": float(self.lmi8_margin),
            "P_margin": float(self.P_margin),
            "hurwitz_margin": float(self.hurwitz_margin),
            "T_margin": float(self.T_margin),
            "tol": float(self.tol),
            "reasons": list(self.reasons),
            "P_source": self.P_source,
            "P": None if self.P is None else np.asarray(self.P).tolist(),
            "state_scaling": None if self.state_scaling is None else list(self.state_scaling),
        }


def check_certificate(
    cl: ClosedLoop,
    P: np.ndarray | None,
    mu: float,
    eps1: float,
    T: float,
    tol: float | None = None,
    P_source: str = "",
    state_scaling=None,
) -> Certificate:
    """Check every inequality of the guarantee in float64 and report the margins.

    With `state_scaling = d` (powers of two), `P` is given in the coordinates `x = diag(d, 1) xt`
    and (8) is checked there: the congruence is exact in floating point and preserves definiteness
    (Sylvester's law of inertia), so badly scaled plants are certified without losing digits.
    """
    reasons = []
    if state_scaling is not None:
        cl = scaled_closed_loop(cl, np.asarray(state_scaling, dtype=np.float64))
    nx, ne = cl.A1.shape[0], cl.B1.shape[1]
    if tol is None:
        tol = default_tol(nx + ne)
    gamma = float(np.sqrt(mu)) if mu >= 0 else float("nan")
    # A1 Hurwitz
    eig_a1 = np.linalg.eigvals(cl.A1)
    hurwitz = float(-np.max(eig_a1.real) / max(np.linalg.norm(cl.A1, 2), 1e-300))
    if not hurwitz > tol:
        reasons.append(f"A1 is not Hurwitz with margin (max Re eig = {np.max(eig_a1.real):.3g})")
    # T < MASP
    if not (mu > 0 and eps1 > 0):
        reasons.append(f"trigger: expected mu > 0 and eps1 > 0, got mu = {mu:.6g}, eps1 = {eps1:.6g}")
        t_margin = float("nan")
    else:
        m = masp(gamma, cl.L)
        t_margin = float(1.0 - T / m) if np.isfinite(m) else 1.0
        if not (T > 0 and t_margin > 0):
            reasons.append(f"T = {T:.6g} is not in (0, MASP = {m:.6g})")
    if P is None:
        reasons.append("no Lyapunov matrix P")
        return Certificate(False, float("nan"), float("nan"), hurwitz, t_margin, tol, tuple(reasons), None, P_source)
    P = 0.5 * (np.asarray(P, dtype=np.float64) + np.asarray(P, dtype=np.float64).T)
    if not np.all(np.isfinite(P)):
        reasons.append("P has non-finite entries")
        return Certificate(False, float("nan"), float("nan"), hurwitz, t_margin, tol, tuple(reasons), P, P_source)
    eig_p = np.linalg.eigvalsh(P)
    p_margin = float(eig_p[0] / max(abs(eig_p[-1]), 1e-300))
    if not p_margin > tol:
        reasons.append(f"P is not positive definite with margin (relative lambda_min = {p_margin:.3g})")
    M = emulation_lhs(cl, P, mu, eps1)
    eig_m = np.linalg.eigvalsh(M)
    lmi_margin = float(-eig_m[-1] / max(formation_scale(cl, P, mu, eps1), 1e-300))
    if not lmi_margin > tol:
        reasons.append(f"condition (8) fails: relative largest eigenvalue {-lmi_margin:+.3g} (needs < -{tol:g})")
    ok = not reasons
    sc = None if state_scaling is None else tuple(float(x) for x in state_scaling)
    return Certificate(ok, lmi_margin, p_margin, hurwitz, t_margin, tol, tuple(reasons), P, P_source, sc)


def scaled_closed_loop(cl: ClosedLoop, d: np.ndarray) -> ClosedLoop:
    """The closed loop in the coordinates `x = diag(d, 1) xt` (plant states scaled by d)."""
    t = np.concatenate([d, np.ones(cl.A1.shape[0] - d.size)])
    A1 = (cl.A1 * t[None, :]) / t[:, None]
    B1 = cl.B1 / t[:, None]
    A2 = cl.A2 * t[None, :]
    Cbar = cl.Cbar * t[None, :]
    G = cl.G * t[None, :]
    Cu = cl.Cu * np.concatenate([t, np.ones(cl.ne)])[None, :]
    Mopen = (cl.Mopen * t[None, :]) / t[:, None]
    return dataclasses.replace(cl, A1=A1, B1=B1, A2=A2, Cbar=Cbar, G=G, Cu=Cu, Mopen=Mopen)
