"""Tabuada's relative rule (IEEE TAC 52(9), 2007) for state feedback `u = K x_hat` on a plant with `C = I`.

`trigger: {"kind": "tabuada", "sigma": s}`: a transmission when `|e|^2 >= sigma^2 |x|^2`, `e = x_hat - x`,
checked continuously (the crossing localised inside each step, as for rule (14)). Options, each on its own or
together where the kernel allows it:
- `"h": h`: checked only at multiples of `h` (periodic event-triggered control, Heemels, Donkers and Teel,
  IEEE TAC 58(4), 2013), with `"kmax": k` a sample forced `k h` after the last whatever the trigger (as
  ETCetera does);
- `"T": T`: a dwell time (no transmission within `T` of the last);
- `"lam", "theta"` (and `"eta0"`): Girard's dynamic rule on top of it (IEEE TAC 60(7), 2015), the rule of
  `jaxetc.rules.dynamic` with the slack `s = sigma^2 |x|^2 - |e|^2`: `eta' = -lam eta + s`, a transmission when
  `eta + theta s <= 0`; continuous only.
On the command line `tabuada:sigma=0.3[:h=0.1:kmax=20][:T=0.01][:lam=1:theta=1]`.

What is certified (`jaxetc.design.relative`), in float64 with margins: checked continuously without a dwell
time, static or dynamic, the loop is globally asymptotically stable when some `P > 0` satisfies the S-procedure
form of Tabuada's condition, `[[A1'P + P A1 + sigma^2 I, P B1], [B1'P, -I]] < 0` (then `V = x'Px` decreases
wherever `|e| <= sigma |x|`; with memory, `V + eta` decreases, `eta >= 0` as for the dynamic rule), and the
inter-transmission times are at least Tabuada's bound `tau* = ln(a (1 + sigma) / (a + b sigma)) / (a - b)`,
`a = |A1|`, `b = |B1|` (the time `|e| / |x|` takes from 0 to `sigma` under `r' <= (1 + r)(a + b r)`). Sampled
or with a dwell time the rule is evaluated but not covered: nothing is claimed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import checks
from ..errors import InputError
from .base import Memory, Rule, param_name
from .rule14 import H_PER_T

__all__ = ["Tabuada", "relative_form"]


def relative_form(sigma: float, nx: int, nz: int) -> np.ndarray:
    """`|e|^2 - sigma^2 |x|^2` over `z = (x, e)`: a transmission when it is `>= 0`."""
    Q = np.zeros((nz, nz))
    Q[:nx, :nx] = -(sigma**2) * np.eye(nx)
    Q[nx:, nx:] = np.eye(nz - nx)
    return Q


@dataclasses.dataclass(frozen=True)
class Tabuada(Rule):
    kind = "tabuada"
    doc = "Tabuada 2007: transmit when |e| >= sigma |x| (state feedback, C = I); h, kmax, T, Girard's lam/theta"
    guarantee = "relative"
    own_dwell = True
    spec_keys = ("sigma", "h", "kmax", "T", "lam", "theta", "eta0")
    sigma: float = 0.1
    period: float | None = None
    kmax: int = 0
    has_dwell: bool = False
    lam: float | None = None  # Girard's dynamic rule when set (with theta and eta0)
    theta: float | None = None
    eta0: float | None = None

    @classmethod
    def from_trigger(cls, trigger, where, options):
        if trigger.get("sigma") is None:
            raise InputError(
                f"{param_name(where, 'sigma')}: missing (Tabuada's rule needs sigma > 0, e.g. tabuada:sigma=0.3)"
            )
        sigma = checks.positive_number(trigger["sigma"], param_name(where, "sigma"))
        if not (sigma * sigma > 0 and math.isfinite(sigma * sigma)):
            raise InputError(
                f"{param_name(where, 'sigma')}: sigma^2 = {sigma * sigma:g} is not a positive float64, got {sigma:g}"
            )
        period = None
        if trigger.get("h") is not None:
            period = checks.positive_number(options.get("h", trigger["h"]), param_name(where, "h"), unit=" (seconds)")
        kmax = 0
        if trigger.get("kmax") is not None:
            kmax = checks.nonneg_int(trigger["kmax"], param_name(where, "kmax"))
            if kmax and period is None:
                raise InputError(
                    f"{param_name(where, 'kmax')}: needs a sampling period h (a sample is forced kmax h after the last)"
                )
        T = trigger.get("T")
        has_dwell = T is not None and checks.nonneg_number(T, param_name(where, "T")) > 0
        if has_dwell and period is not None:
            raise InputError(f"{where.rstrip(':')}: give a dwell time T or a sampling period h, not both")
        lam = trigger.get("lam")
        theta = trigger.get("theta")
        eta0 = trigger.get("eta0")
        if lam is None and (theta is not None or eta0 is not None):
            raise InputError(f"{param_name(where, 'lam')}: missing (Girard's dynamic rule needs lam > 0 with theta)")
        if lam is not None:
            lam = checks.finite_number(lam, param_name(where, "lam"))
            if not lam > 0:
                raise InputError(f"{param_name(where, 'lam')}: expected a positive rate (1/s), got {lam:g}")
            if theta is None:
                raise InputError(
                    f"{param_name(where, 'theta')}: missing (Girard's dynamic rule needs theta >= 0 with lam)"
                )
            theta = checks.finite_number(theta, param_name(where, "theta"))
            if not theta >= 0:
                raise InputError(f"{param_name(where, 'theta')}: expected a number >= 0, got {theta:g}")
            if theta == 0 and not has_dwell:
                raise InputError(
                    f"{param_name(where, 'theta')}: expected a number > 0 without a dwell time (with theta = 0 the rule "
                    "transmits whenever eta = 0, at once after a transmission)"
                )
            eta0 = checks.finite_number(0.0 if eta0 is None else eta0, param_name(where, "eta0"))
            if not eta0 >= 0:
                raise InputError(
                    f"{param_name(where, 'eta0')}: expected a number >= 0 (eta starts non-negative), got {eta0:g}"
                )
            if period is not None:
                raise InputError(
                    f"{where.rstrip(':')}: Girard's dynamic rule (lam, theta) is checked continuously; no h with it"
                )
        return cls(
            sigma=sigma,
            period=period,
            kmax=kmax,
            has_dwell=has_dwell,
            lam=lam,
            theta=None if theta is None else float(theta),
            eta0=None if eta0 is None else float(eta0),
        )

    def fields(self):
        d: dict = {"sigma": self.sigma}
        if self.period is not None:
            d["h"] = self.period
        if self.kmax:
            d["kmax"] = self.kmax
        if self.lam is not None:
            d.update({"lam": self.lam, "theta": self.theta, "eta0": self.eta0})
        return d

    def check_loop(self, cl, where):
        C = cl.Cbar
        if not (cl.static and C.shape[0] == C.shape[1] and np.array_equal(C, np.eye(C.shape[0]))):
            raise InputError(
                f"{where}: Tabuada's rule is a state-feedback rule: it needs a static gain u = K x_hat "
                "(controller {'K': ...}) on a plant with C = I"
            )

    @property
    def sampled(self) -> bool:
        return self.period is not None

    @property
    def uses_dwell(self) -> bool:
        return self.has_dwell

    @property
    def covered(self) -> bool:
        """The certificate (`jaxetc.design.relative`) covers the rule checked continuously, without a dwell time."""
        return self.period is None and not self.has_dwell

    def forms(self, design, cl, nz):
        return [relative_form(self.sigma, cl.A1.shape[0], nz)], [0.0]

    def memory(self, design, cl, nz):
        if self.lam is None:
            return None
        return Memory(
            lam=self.lam, theta=self.theta, S=(-relative_form(self.sigma, cl.A1.shape[0], nz),), eta0=self.eta0
        )

    def default_step(self, design, T, lam):
        if self.period is not None:
            return self.period
        if self.has_dwell:
            return min(H_PER_T * T, 0.15 / lam)  # rule (14)'s default
        return 0.15 / lam

    def guarantee_checks(self):
        if self.lam is None or self.theta is None or self.eta0 is None:
            return []
        ok = self.lam > 0 and self.theta >= 0 and self.eta0 >= 0
        why = None if ok else f"lam = {self.lam:g}, theta = {self.theta:g}, eta0 = {self.eta0:g}"
        return [("lam > 0, theta >= 0, eta0 >= 0 (the storage function V + eta, eta >= 0)", why)]


def min_interevent_bound(A1: np.ndarray, B1: np.ndarray, sigma: float) -> float:
    """Tabuada's lower bound on the inter-transmission times of `|e| >= sigma |x|` checked continuously:
    the time `r = |e| / |x|` takes from 0 to `sigma` under `r' <= (1 + r)(a + b r)`, `a = |A1|`, `b = |B1|`
    (`e' = -x'` with `C = I`, `x' = A1 x + B1 e`)."""
    a = float(np.linalg.norm(A1, 2))
    b = float(np.linalg.norm(B1, 2))
    if a <= 0:
        return math.inf
    if abs(a - b) <= 1e-12 * max(a, b):
        return sigma / (a * (1.0 + sigma))
    return math.log(a * (1.0 + sigma) / (a + b * sigma)) / (a - b)
