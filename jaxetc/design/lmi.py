"""The LMIs of the paper in cvxpy, solved with Clarabel.

- `CodesignLMI`: Theorem 1, LMIs (9) and (10), with Claim 1's LMI (17), objective of (19)/(21).
- `EmulationLMI`: condition (8) for a given controller (the emulation condition the paper's proof of
  Theorem 1 establishes),
  in Schur form in `(P, mu, eps)`, or at fixed `eps1` in `(P, mu)` (trigger polishing).
- `find_lyapunov`: for a fixed controller and trigger, the `P` of (8) with the largest margin.

Problems are built once per size with cvxpy Parameters (DPP): a sweep over weights, time
scales or plants of one size re-solves without rebuilding.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import cvxpy as cp
import numpy as np

from ..errors import InfeasibleError, SolverError
from ..model import ClosedLoop, Controller, Plant

__all__ = ["CodesignLMI", "LMISolution", "reconstruct_controller", "EmulationLMI", "find_lyapunov"]

# Strict inequalities "< 0" are imposed as "<= -STRICT * I" (relative to the unit identity blocks).
STRICT = 1e-7

_OK = {cp.OPTIMAL, cp.OPTIMAL_INACCURATE}


def _sym(M):
    return 0.5 * (M + M.T)


def _solve(prob: cp.Problem, what: str):
    """Solve with Clarabel; retry with relaxed settings; never leak a bare cvxpy traceback."""
    attempts = [
        dict(),
        dict(max_iter=400, tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7, static_regularization_constant=1e-7),
        dict(max_iter=400, tol_gap_abs=1e-6, tol_gap_rel=1e-6, tol_feas=1e-6, equilibrate_max_iter=50),
    ]
    last = None
    for opts in attempts:
        # the problems are cached and re-solved: values left by an earlier solve must not pass for this one's
        # when this one fails (a panic, an error): a stale design would be certified as the answer
        for v in prob.variables():
            v.value = None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # warm_start=False: cvxpy's default reuses the Clarabel solver of the previous solve through
                # its data update, which keeps that solve's equilibration; the result then depended on what
                # was solved before in the process (T differed at 4e-9 relative between a fresh process and
                # one that had solved another candidate first)
                prob.solve(solver=cp.CLARABEL, warm_start=False, **opts)
        except cp.error.SolverError as exc:
            last = f"solver error: {str(exc).splitlines()[0] if str(exc) else exc!r}"
            continue
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # Clarabel's Rust panics arrive as a BaseException (pyo3 PanicException)
            last = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            continue
        if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return prob.status
        if prob.status in _OK or _has_values(prob):
            return prob.status
        last = f"status {prob.status}"
    if _has_values(prob):
        return prob.status
    raise SolverError(f"{what}: Clarabel did not return a solution ({last})")


def canonical_weights(weights) -> np.ndarray:
    """The weights of an objective scaled so that the largest is 1. Weights that differ by a factor are the
    same problem, but the solver's tolerances are partly absolute: unscaled, `(k, k, k, k)` gave another design
    for every `k` (and an "unbounded" or "infeasible" status at `k = 1e12`, a point at its iteration limit at
    `k = 1e3`). At this scale every weight vector the paper uses, and ratios up to 1e9, solve to "optimal"."""
    w = np.asarray(weights, dtype=float)
    return w / np.max(w)


def _infeasible_or_numerical(prob: cp.Problem, param, w: np.ndarray, what: str) -> None:
    """The feasibility of the LMIs does not depend on the objective's weights: where the solver reports
    infeasibility at other weights than all equal, the problem is solved again with equal ones. If that finds a
    solution, the report was a numerical failure at these weights, and is raised as such (SolverError), not as
    an infeasibility of the LMIs."""
    if np.all(w == w[0]):
        return
    param.value = np.ones_like(w)
    try:
        status = _solve(prob, what)
    except SolverError:
        return
    finally:
        param.value = w
    if status not in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        pos = w[w > 0]
        ratio = float(np.max(pos) / np.min(pos))
        raise SolverError(
            f"{what}: the solver reported them infeasible at the weights {', '.join(f'{x:g}' for x in w)} "
            f"(largest / smallest positive = {ratio:.3g}), but solved them with equal weights, so they are "
            "feasible: a numerical failure at these weights (try weights closer together, or another "
            "--time-scale)"
        )


def _scalar(v) -> float:
    """The value of a scalar cvxpy variable after a solve that returned values (checked by `_solve`)."""
    assert v.value is not None
    return float(v.value)


def _has_values(prob):
    try:
        return all(v.value is not None and np.all(np.isfinite(v.value)) for v in prob.variables())
    except Exception:  # pragma: no cover
        return False


@dataclasses.dataclass(frozen=True)
class LMISolution:
    """Decision variables of Theorem 1 and Claim 1 at the solver's point."""

    X: np.ndarray
    Y: np.ndarray
    M: np.ndarray
    Z: np.ndarray
    N: np.ndarray
    eps: float
    mu: float
    alpha: float
    beta: float
    status: str
    solve_time: float


class CodesignLMI:
    """LMIs (9), (10), (17) with the weighted objective of (19) (`l4 = 0`) or (21).

    Built once for plant dimensions `(n, nu, ny)`; `solve(plant, weights)` updates Parameters.
    """

    def __init__(self, n: int, nu: int, ny: int):
        self.dims = (n, nu, ny)
        In, Iy, Iu = np.eye(n), np.eye(ny), np.eye(nu)
        self.Ap = cp.Parameter((n, n), name="Ap")
        self.Bp = cp.Parameter((n, nu), name="Bp")
        self.Cp = cp.Parameter((ny, n), name="Cp")
        self.w = cp.Parameter(4, nonneg=True, name="weights")
        X = self.X = cp.Variable((n, n), symmetric=True, name="X")
        Y = self.Y = cp.Variable((n, n), symmetric=True, name="Y")
        M = self.M = cp.Variable((n, n), name="M")
        Z = self.Z = cp.Variable((n, ny), name="Z")
        N = self.N = cp.Variable((nu, n), name="N")
        eps = self.eps = cp.Variable(name="eps")
        mu = self.mu = cp.Variable(name="mu")
        alpha = self.alpha = cp.Variable(name="alpha")
        beta = self.beta = cp.Variable(name="beta")
        Ap, Bp, Cp = self.Ap, self.Bp, self.Cp
        z = lambda r, c: np.zeros((r, c))  # noqa: E731
        YAZC = Y @ Ap + Z @ Cp
        AXBN = Ap @ X + Bp @ N
        # LMI (9): rows/columns of sizes n, n, ny, nu, n, n, ny (lower triangle as printed).
        lower = [
            [YAZC + YAZC.T, None, None, None, None, None, None],
            [Ap + M.T, AXBN + AXBN.T, None, None, None, None, None],
            [Z.T, z(ny, n), -mu * Iy, None, None, None, None],
            [Bp.T @ Y, Bp.T, z(nu, ny), -mu * Iu, None, None, None],
            [YAZC, M, z(n, ny), z(n, nu), -Y, None, None],
            [Ap, AXBN, z(n, ny), z(n, nu), -In, -X, None],
            [Cp, Cp @ X, z(ny, ny), z(ny, nu), z(ny, n), z(ny, n), -eps * Iy],
        ]
        lmi9 = _from_lower(lower)
        # LMI (10): sizes ny, nu, n, n.
        lmi10 = _from_lower(
            [
                [-Iy, None, None, None],
                [z(nu, ny), -Iu, None, None],
                [-Cp.T, z(n, nu), -Y, None],
                [-X @ Cp.T, -N.T, -In, -X],
            ]
        )
        # LMI (17) of Claim 1: sizes ny, nu, n, n.
        lmi17 = _from_lower(
            [
                [alpha * Iy, None, None, None],
                [z(nu, ny), beta * Iu, None, None],
                [z(n, ny), N.T, X, None],
                [Z, z(n, nu), In, Y],
            ]
        )
        d9 = lmi9.shape[0]
        d10 = lmi10.shape[0]
        cons = [
            _sym(lmi9) << -STRICT * np.eye(d9),  # (9)
            _sym(lmi10) << -STRICT * np.eye(d10),  # (10)
            _sym(lmi17) >> STRICT * np.eye(d10),  # (17)
            X >> STRICT * In,
            Y >> STRICT * In,
            mu >= STRICT,
            eps >= STRICT,
            alpha >= STRICT,
            beta >= STRICT,
        ]
        # (19) when w[3] = 0, (21) otherwise.
        obj = self.w[0] * mu + self.w[1] * alpha + self.w[2] * beta + self.w[3] * eps
        self.problem = cp.Problem(cp.Minimize(obj), cons)

    def solve(self, plant: Plant, weights) -> LMISolution:
        n, nu, ny = self.dims
        if (plant.n, plant.nu, plant.ny) != self.dims:
            raise ValueError(f"plant: expected dimensions {self.dims}, got {(plant.n, plant.nu, plant.ny)}")
        self.Ap.value = plant.A
        self.Bp.value = plant.B
        self.Cp.value = plant.C
        w = canonical_weights(weights)
        self.w.value = w
        t0 = time.perf_counter()
        status = _solve(self.problem, "co-design LMIs (9), (10), (17)")
        dt = time.perf_counter() - t0
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            _infeasible_or_numerical(self.problem, self.w, w, "co-design LMIs (9), (10), (17)")
            raise InfeasibleError(
                "the LMIs (9)-(10) of Theorem 1 are infeasible for this plant; the condition is only sufficient "
                "(try another --time-scale, or an emulation design for a given controller)"
            )
        val = lambda v: np.array(v.value, dtype=float)  # noqa: E731
        return LMISolution(
            X=_nsym(val(self.X)),
            Y=_nsym(val(self.Y)),
            M=val(self.M),
            Z=val(self.Z).reshape(n, ny),
            N=val(self.N).reshape(nu, n),
            eps=_scalar(self.eps),
            mu=_scalar(self.mu),
            alpha=_scalar(self.alpha),
            beta=_scalar(self.beta),
            status=str(status),
            solve_time=dt,
        )


def _nsym(A):
    return 0.5 * (A + A.T)


def _from_lower(lower):
    """Full block matrix from its lower block triangle (the paper's `star` notation)."""
    k = len(lower)
    rows = []
    for i in range(k):
        row = []
        for j in range(k):
            blk = lower[i][j] if j <= i else lower[j][i]
            if j > i:
                blk = blk.T
            row.append(blk)
        rows.append(row)
    return cp.bmat(rows)


def balanced_factor(R: np.ndarray):
    """`U, V` with `U V^T = R`, balanced through the SVD: `U = W S^1/2`, `V = Q S^1/2`."""
    W, s, Qt = np.linalg.svd(R)
    if s[-1] <= 1e-14 * max(s[0], 1e-300):
        raise InfeasibleError(
            "I - X Y is singular at the solver's point: the controller cannot be reconstructed by (11)"
        )
    r = np.sqrt(s)
    return W * r, Qt.T * r


def reconstruct_controller(plant: Plant, sol: LMISolution):
    """Controller (11) and the Lyapunov matrix `P = S^-1` of the proof, from the LMI variables."""
    X, Y, M, Z, N = sol.X, sol.Y, sol.M, sol.Z, sol.N
    Ap, Bp, Cp = plant.A, plant.B, plant.C
    n = plant.n
    U, V = balanced_factor(np.eye(n) - X @ Y)  # U V^T = I - X Y
    Vinv = np.linalg.inv(V)
    UinvT = np.linalg.inv(U).T
    Ac = Vinv @ (M - Y @ Ap @ X - Y @ Bp @ N - Z @ Cp @ X) @ UinvT  # (11)
    Bc = Vinv @ Z  # (11)
    Cc = N @ UinvT  # (11)
    Yhat = -np.linalg.solve(U, X @ V)  # X V + U Yhat = 0
    P = np.block([[Y, V], [V.T, 0.5 * (Yhat + Yhat.T)]])  # P = S^-1 of the proof
    return Controller(Ac, Bc, Cc), P


class EmulationLMI:
    """Condition (8) for a fixed controller.

    Schur form in `(P, mu, eps)` (`eps1 = 1/eps`), convex:
        [[A1'P + P A1 + A2'A2, P B1, Cbar'], [B1'P, -mu I, 0], [Cbar, 0, -eps I]] < 0,
    objective `w_mu mu + w_eps eps`; or, with `eps1` fixed, minimise `mu` alone (polishing).
    """

    def __init__(self, nx: int, ne: int, ny: int):
        self.dims = (nx, ne, ny)
        self.A1 = cp.Parameter((nx, nx), name="A1")
        self.B1 = cp.Parameter((nx, ne), name="B1")
        self.Q = cp.Parameter((nx, nx), symmetric=True, name="A2tA2")
        self.Cbar = cp.Parameter((ny, nx), name="Cbar")
        self.w = cp.Parameter(2, nonneg=True, name="weights")
        self.eps1 = cp.Parameter(nonneg=True, name="eps1")
        P = self.P = cp.Variable((nx, nx), symmetric=True, name="P")
        mu = self.mu = cp.Variable(name="mu")
        eps = self.eps = cp.Variable(name="eps")
        TL = self.A1.T @ P + P @ self.A1 + self.Q
        PB = P @ self.B1
        schur = cp.bmat(
            [
                [TL, PB, self.Cbar.T],
                [PB.T, -mu * np.eye(ne), np.zeros((ne, ny))],
                [self.Cbar, np.zeros((ny, ne)), -eps * np.eye(ny)],
            ]
        )
        base = [P >> STRICT * np.eye(nx), mu >= STRICT]
        self.free = cp.Problem(
            cp.Minimize(self.w[0] * mu + self.w[1] * eps),
            base + [_sym(schur) << -STRICT * np.eye(nx + ne + ny), eps >= STRICT],
        )
        fixed = cp.bmat([[TL + self.eps1 * (self.Cbar.T @ self.Cbar), PB], [PB.T, -mu * np.eye(ne)]])
        self.fixed = cp.Problem(cp.Minimize(mu), base + [_sym(fixed) << -STRICT * np.eye(nx + ne)])

    def _set(self, cl: ClosedLoop):
        self.A1.value = cl.A1
        self.B1.value = cl.B1
        self.Q.value = _nsym(cl.A2.T @ cl.A2)
        self.Cbar.value = cl.Cbar

    def solve_free(self, cl: ClosedLoop, weights=(1.0, 1.0)):
        self._set(cl)
        w = canonical_weights(weights)
        self.w.value = w
        status = _solve(self.free, "emulation LMI (8)")
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            _infeasible_or_numerical(self.free, self.w, w, "emulation LMI (8)")
            raise InfeasibleError(
                "the emulation condition (8) is infeasible for this controller (is the closed loop A1 Hurwitz? "
                "the condition is only sufficient)"
            )
        return np.array(self.P.value), _scalar(self.mu), 1.0 / _scalar(self.eps), str(status)

    def solve_fixed_eps1(self, cl: ClosedLoop, eps1: float):
        self._set(cl)
        self.eps1.value = float(eps1)
        status = _solve(self.fixed, "emulation LMI (8) at fixed eps1")
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            raise InfeasibleError(f"condition (8) is infeasible at eps1 = {eps1:.6g} for this controller")
        return np.array(self.P.value), _scalar(self.mu), str(status)


class _LyapunovSearch:
    """For fixed `(A1, B1, A2, mu, eps1)`: maximise `t` with (8)/mu <= -t I and P/mu >= t I."""

    def __init__(self, nx: int, ne: int):
        self.A1 = cp.Parameter((nx, nx))
        self.B1 = cp.Parameter((nx, ne))
        self.Q = cp.Parameter((nx, nx), symmetric=True)  # (A2'A2 + eps1 Cbar'Cbar) / mu
        Pt = self.P = cp.Variable((nx, nx), symmetric=True)  # P / mu
        t = self.t = cp.Variable()
        TL = self.A1.T @ Pt + Pt @ self.A1 + self.Q
        PB = Pt @ self.B1
        M = cp.bmat([[TL, PB], [PB.T, -np.eye(ne)]])
        self.problem = cp.Problem(cp.Maximize(t), [_sym(M) << -t * np.eye(nx + ne), Pt >> t * np.eye(nx), t <= 1.0])


_lyap_cache: dict = {}


def find_lyapunov(cl: ClosedLoop, mu: float, eps1: float):
    """The `P` of (8) with the largest margin for this controller and trigger, or None."""
    nx, ne = cl.A1.shape[0], cl.B1.shape[1]
    key = (nx, ne)
    if key not in _lyap_cache:
        _lyap_cache[key] = _LyapunovSearch(nx, ne)
    s = _lyap_cache[key]
    s.A1.value = cl.A1
    s.B1.value = cl.B1
    s.Q.value = _nsym((cl.A2.T @ cl.A2 + eps1 * cl.Cbar.T @ cl.Cbar) / mu)
    try:
        status = _solve(s.problem, "Lyapunov search for (8)")
    except SolverError:
        return None
    if s.P.value is None or status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return None
    return mu * np.array(s.P.value)
