"""Plant, controller and the closed-loop hybrid model of the paper (sections III-IV).

NumPy only: importing this module never imports cvxpy or JAX.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from .checks import MAX_IO, MAX_ORDER, fraction, matrix
from .errors import InputError, NotStabilizableError

__all__ = [
    "Plant",
    "Controller",
    "StaticGain",
    "ClosedLoop",
    "closed_loop",
    "masp",
    "dwell_time",
    "DEFAULT_T_SAFETY",
]

# T = (1 - DEFAULT_T_SAFETY) * MASP: the theorem needs T < MASP strictly (15).
DEFAULT_T_SAFETY = 1e-3


def _from_state_space(obj, cls_name):
    """A python-control `StateSpace` (or anything with A, B, C, D and dt) without importing it:
    continuous time and D = 0 only (the model (2)-(3) of the paper), checked as a JSON document is."""
    from .checks import continuous_time, zero_feedthrough

    continuous_time(getattr(obj, "dt", None), f"{cls_name}.dt")
    A, B, C = (matrix(getattr(obj, k), f"{cls_name}.{k}") for k in "ABC")
    try:
        zero_feedthrough(getattr(obj, "D", None), C.shape[0], B.shape[1], f"{cls_name}.D")
    except InputError as exc:
        if "nonzero" in str(exc):
            raise InputError(
                f"{cls_name}: a state-space model with nonzero D is not supported (the paper's model (2) has D = 0)"
            ) from None
        raise
    return A, B, C


def _init_abc(obj, A, B, C, cls_name) -> None:
    """The matrices of a Plant or a Controller (or a state-space object in A), checked and frozen."""
    if B is None and C is None and is_state_space(A):
        A, B, C = _from_state_space(A, cls_name)
    if B is None or C is None:
        raise InputError(f"{cls_name}: expected matrices A, B and C")
    A, B, C = (matrix(M, f"{cls_name}.{k}") for k, M in zip("ABC", (A, B, C)))
    _check_shapes(A, B, C, cls_name)
    for k, v in (("A", A), ("B", B), ("C", C)):
        v.setflags(write=False)
        object.__setattr__(obj, k, v)


def is_state_space(obj) -> bool:
    return all(hasattr(obj, k) for k in ("A", "B", "C", "D")) and not isinstance(obj, (Plant, Controller))


def _check_shapes(A, B, C, cls_name):
    n = A.shape[0]
    if n > MAX_ORDER:
        raise InputError(
            f"{cls_name}.A: order {n} is above the supported maximum of {MAX_ORDER} (jaxetc.checks.MAX_ORDER)"
        )
    if B.shape[1] > MAX_IO:
        raise InputError(
            f"{cls_name}.B: {B.shape[1]} inputs, above the supported maximum of {MAX_IO} (jaxetc.checks.MAX_IO)"
        )
    if C.shape[0] > MAX_IO:
        raise InputError(
            f"{cls_name}.C: {C.shape[0]} outputs, above the supported maximum of {MAX_IO} (jaxetc.checks.MAX_IO)"
        )
    if A.shape[1] != n:
        raise InputError(f"{cls_name}.A: expected a square matrix, got shape {A.shape}")
    if B.shape[0] != n:
        raise InputError(f"{cls_name}.B: expected {n} rows (the order of A), got shape {B.shape}")
    if C.shape[1] != n:
        raise InputError(f"{cls_name}.C: expected {n} columns (the order of A), got shape {C.shape}")


@dataclasses.dataclass(frozen=True, eq=False)
class Plant:
    """Linear plant (2): `xp' = A xp + B u`, `y = C xp`; with a disturbance `w` (`jaxetc.environment`),
    `xp' = A xp + B u + E w`.

    Arguments may be nested lists, NumPy arrays, or a continuous-time python-control `StateSpace`
    with zero `D`, passed as `Plant.from_state_space(sys)` or as the only argument. `E` (n, nw) is optional: it
    only matters to a run with a disturbance, which without it enters at the plant's input (`E = B`).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray | None = None

    def __init__(self, A, B=None, C=None, E=None):
        _init_abc(self, A, B, C, "Plant")
        if E is not None:
            E = matrix(E, "Plant.E")
            if E.shape[0] != self.A.shape[0]:
                raise InputError(f"Plant.E: expected {self.A.shape[0]} rows (the order of A), got shape {E.shape}")
            if E.shape[1] > MAX_IO:
                raise InputError(f"Plant.E: {E.shape[1]} disturbance inputs, above the supported maximum of {MAX_IO}")
            E.setflags(write=False)
        object.__setattr__(self, "E", E)

    @property
    def disturbance_input(self) -> np.ndarray:
        """`E`, or `B` where the plant has none (a disturbance at the plant's input)."""
        return self.B if self.E is None else self.E

    @classmethod
    def from_state_space(cls, sys) -> Plant:
        return cls(*_from_state_space(sys, "Plant"))

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        return self.C.shape[0]

    def to_dict(self) -> dict:
        d = {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist()}
        if self.E is not None:
            d["E"] = self.E.tolist()
        return d

    def scaled(self, s: float) -> Plant:
        """The plant on the time scale `t' = t / s`: `(s A, s B, C)` (and `s E`)."""
        return Plant(s * self.A, s * self.B, self.C, None if self.E is None else s * self.E)

    def check_stabilizable_detectable(self, tol: float = 1e-8) -> None:
        """PBH test: raise NotStabilizableError naming the offending eigenvalue.

        Done on the balanced plant with `A`, `B`, `C` normalised, so that it does not depend on
        the units of the states, inputs, outputs or time.
        """
        n = self.n
        d = balancing_scale(self)
        A = (self.A * d[None, :]) / d[:, None]
        B = self.B / d[:, None]
        C = self.C * d[None, :]
        a = max(np.linalg.norm(A, 2), 1e-300)
        B = B / max(np.linalg.norm(B, 2), 1e-300)
        C = C / max(np.linalg.norm(C, 2), 1e-300)
        for lam in np.linalg.eigvals(self.A):
            if lam.real < 0:
                continue
            Mc = np.hstack([(lam * np.eye(n) - A) / a, B])
            if np.linalg.svd(Mc, compute_uv=False)[-1] <= tol:
                raise NotStabilizableError(
                    f"plant: not stabilisable, the eigenvalue {_fmt_complex(lam)} of A is uncontrollable from B (PBH test)"
                )
            Mo = np.vstack([(lam * np.eye(n) - A) / a, C])
            if np.linalg.svd(Mo, compute_uv=False)[-1] <= tol:
                raise NotStabilizableError(
                    f"plant: not detectable, the eigenvalue {_fmt_complex(lam)} of A is unobservable from C (PBH test)"
                )


def balancing_scale(plant) -> np.ndarray:
    """Diagonal state scaling `d` (powers of two) balancing `[[|A|, |B| 1], [1' |C|, 0]]`.

    With `xp = diag(d) xt` the plant becomes `(D^-1 A D, D^-1 B, C D)`: exact in floating point.
    """
    import scipy.linalg

    n = plant.A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = np.abs(plant.A)
    M[:n, n] = np.abs(plant.B).sum(axis=1)
    M[n, :n] = np.abs(plant.C).sum(axis=0)
    _, (scale, _) = scipy.linalg.matrix_balance(M, permute=False, separate=True)
    d = scale[:n] / scale[n]
    return 2.0 ** np.round(np.log2(d))


def _fmt_complex(lam) -> str:
    lam = complex(lam)
    if abs(lam.imag) < 1e-12:
        return f"{lam.real:.6g}"
    return f"{lam.real:.6g}{lam.imag:+.6g}j"


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """Dynamic output-feedback controller (3): `xc' = A xc + B y_hat`, `u = C xc`."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    static: ClassVar[bool] = False  # a dynamic controller: y and u both cross the network (the paper's setting)

    def __init__(self, A, B=None, C=None):
        _init_abc(self, A, B, C, "Controller")

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def to_dict(self) -> dict:
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist()}

    def check_fits(self, plant: Plant) -> None:
        if self.n != plant.n:
            raise InputError(f"controller: expected order {plant.n} (the plant's, as in the paper), got order {self.n}")
        if self.B.shape[1] != plant.ny:
            raise InputError(
                f"controller.B: expected {plant.ny} columns (the plant's outputs), got shape {self.B.shape}"
            )
        if self.C.shape[0] != plant.nu:
            raise InputError(f"controller.C: expected {plant.nu} rows (the plant's inputs), got shape {self.C.shape}")

    def time_scaled(self, s: float) -> Controller:
        """The controller on the time scale `t' = t / s`: `(s A, s B, C)`."""
        return Controller(s * self.A, s * self.B, self.C)


@dataclasses.dataclass(frozen=True, eq=False)
class StaticGain:
    """Static feedback `u = K y_hat` (ETCetera's convention: `A + B K C` is the closed loop with `e = 0`): only `y`
    crosses the network (the controller sits at the actuator), so `e = y_hat - y` has the outputs' size. On a plant
    with `C = I` it is state feedback `u = K x_hat`, the setting of Tabuada's rule (IEEE TAC 52(9), 2007). In the
    document: `"controller": {"K": [[...]]}`."""

    K: np.ndarray
    static: ClassVar[bool] = True

    def __init__(self, K):
        K = matrix(K, "controller.K")
        if K.shape[0] > MAX_IO or K.shape[1] > MAX_IO:
            raise InputError(f"controller.K: shape {K.shape} is above the supported maximum of {MAX_IO} inputs/outputs")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)

    @property
    def n(self) -> int:
        return 0

    def to_dict(self) -> dict:
        return {"K": self.K.tolist()}

    def check_fits(self, plant: Plant) -> None:
        if self.K.shape != (plant.nu, plant.ny):
            raise InputError(
                f"controller.K: expected shape ({plant.nu}, {plant.ny}) (the plant's inputs x outputs), "
                f"got {self.K.shape}"
            )

    def time_scaled(self, s: float) -> StaticGain:
        """A static gain has no time scale: itself."""
        return self


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The matrices of the hybrid model (5)-(6): `x' = A1 x + B1 e`, `e' = A2 x + B2 e`.

    `x = (xp, xc)` and `e = (e_y, e_u)` for a dynamic controller (3); `x = xp` and `e = e_y` for a static gain.
    Between transmissions `e' = G x'` (the held values do not move), and the input the plant receives is
    `uhat = Cu (x, e)`."""

    A1: np.ndarray
    B1: np.ndarray
    A2: np.ndarray
    B2: np.ndarray
    Cbar: np.ndarray  # y = Cbar x, Cbar = [Cp 0]
    n: int
    ny: int
    nu: int
    G: np.ndarray  # (ne, nx): e' = G x' between transmissions, G = diag(-Cp, -Cc) (6)
    Cu: np.ndarray  # (nu, nx + ne): uhat = Cc xc + e_u, or K (y + e_y) for a static gain
    Mopen: np.ndarray  # (nx, nx): A1 + B1 G, how x flows between transmissions: diag(Ap, Ac), or Ap
    static: bool = False

    @property
    def nx(self) -> int:
        return int(self.A1.shape[0])

    @property
    def ne(self) -> int:
        """The size of `e`: what crosses the network (`ny + nu`, or `ny` for a static gain)."""
        return int(self.B1.shape[1])

    @property
    def L(self) -> float:
        """`L = |B2|`, the spectral norm (15), (16)."""
        return float(np.linalg.norm(self.B2, 2))

    @property
    def flow_matrix(self) -> np.ndarray:
        """F with `(x, e)' = F (x, e)`."""
        return np.block([[self.A1, self.B1], [self.A2, self.B2]])


def closed_loop(plant: Plant, controller: Controller | StaticGain) -> ClosedLoop:
    """The closed-loop matrices of (6) (with `A2 = G A1`, `B2 = G B1`, `G = diag(-Cp, -Cc)`); for a static gain
    `u = K y_hat` the same model with `x = xp`, `e = e_y`: `A1 = Ap + Bp K Cp`, `B1 = Bp K`, `G = -Cp`."""
    controller.check_fits(plant)
    if isinstance(controller, StaticGain):
        return _static_loop(plant, controller)
    Ap, Bp, Cp = plant.A, plant.B, plant.C
    Ac, Bc, Cc = controller.A, controller.B, controller.C
    n, nu, ny = plant.n, plant.nu, plant.ny
    A1 = np.block([[Ap, Bp @ Cc], [Bc @ Cp, Ac]])  # (6)
    B1 = np.block([[np.zeros((n, ny)), Bp], [Bc, np.zeros((n, nu))]])  # (6)
    G = np.block([[-Cp, np.zeros((ny, n))], [np.zeros((nu, n)), -Cc]])
    A2 = G @ A1  # (6)
    B2 = G @ B1  # (6)
    Cbar = np.hstack([Cp, np.zeros((ny, n))])
    Cu = np.hstack([np.zeros((nu, n)), Cc, np.zeros((nu, ny)), np.eye(nu)])
    Mopen = np.block([[Ap, np.zeros((n, n))], [np.zeros((n, n)), Ac]])  # = A1 + B1 G, exactly
    return ClosedLoop(A1=A1, B1=B1, A2=A2, B2=B2, Cbar=Cbar, n=n, ny=ny, nu=nu, G=G, Cu=Cu, Mopen=Mopen)


def _static_loop(plant: Plant, controller: StaticGain) -> ClosedLoop:
    """(5)-(6) for `u = K y_hat`: `xp' = Ap xp + Bp K (Cp xp + e)`, `e' = -Cp xp'`."""
    Ap, Bp, Cp, K = plant.A, plant.B, plant.C, controller.K
    A1 = Ap + Bp @ K @ Cp  # (6) with x = xp
    B1 = Bp @ K  # (6)
    G = -Cp
    Cu = np.hstack([K @ Cp, K])
    return ClosedLoop(
        A1=A1,
        B1=B1,
        A2=G @ A1,
        B2=G @ B1,
        Cbar=Cp.copy(),
        n=plant.n,
        ny=plant.ny,
        nu=plant.nu,
        G=G,
        Cu=Cu,
        Mopen=Ap.copy(),
        static=True,
    )


def masp(gamma: float, L: float) -> float:
    """Maximum allowable sampling period `T(gamma, L)` of (15), Nesic-Teel-Carnevale 2009.

    Three branches, continuous at `gamma = L` (all equal `1/L` there); near `gamma = L` the
    series `1/L (1 -+ r^2/3 + r^4/5 ...)` is used to avoid cancellation.
    """
    gamma = float(gamma)
    L = float(L)
    if not (math.isfinite(gamma) and gamma >= 0):
        raise InputError(f"gamma: expected a finite number >= 0, got {gamma}")
    if not (math.isfinite(L) and L >= 0):
        raise InputError(f"L: expected a finite number >= 0, got {L}")
    if L == 0.0:
        # e' does not depend on e: the MASP bound of (15) tends to 1/gamma * pi/2
        return math.inf if gamma == 0 else math.pi / (2 * gamma)
    ratio = gamma / L
    if ratio > 1e8:  # r = sqrt(ratio^2 - 1) without overflowing ratio^2
        r = ratio * math.sqrt(1.0 - (1.0 / ratio) ** 2)
        return math.atan(r) / (L * r)  # (15), gamma > L
    q = ratio * ratio - 1.0
    r = math.sqrt(abs(q))
    if r < 1e-4:
        # arctan(r)/r = 1 - r^2/3 + ..., arctanh(r)/r = 1 + r^2/3 + ...
        return (1.0 - q / 3.0 + q * q / 5.0) / L
    if gamma > L:
        return math.atan(r) / (L * r)  # (15), gamma > L
    if r >= 1.0:
        return math.inf  # gamma = 0: arctanh(1) = inf
    return math.atanh(r) / (L * r)  # (15), gamma < L


def dwell_time(gamma: float, L: float, safety: float = DEFAULT_T_SAFETY) -> float:
    """`T = (1 - safety) * MASP(gamma, L)`: strictly below the MASP as (14)-(15) require."""
    safety = fraction(safety, "t_safety")
    return (1.0 - safety) * masp(gamma, L)
