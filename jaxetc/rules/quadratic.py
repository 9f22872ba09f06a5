"""A user's own rule from the design document: a transmission when `z' Q z >= offset` over `z = (x, e)`.

`trigger: {"kind": "quadratic", "Q": [[...]], "offset": c, "T": dwell, "h": period, "reset": [...]}`:
`Q` an `nz x nz` symmetric matrix over `z = (x, e)` (`x = (xp, xc)`, `e = (e_y, e_u)`), `offset` a number
(default 0; with an offset the rule is not homogeneous), `T` an optional dwell time (no transmission within
`T` of the last), `h` an optional sampling period (the rule is then checked only at multiples of `h`, as
PETC), `kmax` with `h`: a transmission forced `kmax h` after the last (ETCetera's `kmax`), `reset` which components of `e` a transmission sets to zero (0 or 1 each, default all). A form over
`(x, x_hat)` (ETCetera's `Qbar`) maps to one over `(x, e)` by `x_hat = x + e`. Evaluated at full speed, but
nothing certifies it: it runs only with `--allow-uncertified` (`allow_uncertified=True`), and says so.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import checks
from ..errors import InputError
from .base import Rule
from .rule14 import H_PER_T

__all__ = ["Quadratic"]


@dataclasses.dataclass(frozen=True, eq=False)
class Quadratic(Rule):
    kind = "quadratic"
    doc = "a user's quadratic form over z = (x, e): transmit when z' Q z >= offset"
    own_dwell = True
    Q: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    offset: float = 0.0
    has_dwell: bool = False
    period: float | None = None
    reset: tuple = ()
    kmax: int = 0  # sampled only: a transmission forced kmax periods after the last (0: none)

    @classmethod
    def from_trigger(cls, trigger, where, options):
        if "Q" not in trigger:
            raise InputError(f"{where}.Q: missing (the quadratic form over z = (x, e))")
        Q = checks.matrix(trigger["Q"], f"{where}.Q")
        if Q.shape[0] != Q.shape[1]:
            raise InputError(f"{where}.Q: expected a square matrix, got {Q.shape[0]} x {Q.shape[1]}")
        if not np.all(np.abs(Q - Q.T) <= 1e-12 * max(float(np.max(np.abs(Q))), 1e-300)):
            raise InputError(f"{where}.Q: expected a symmetric matrix (z' Q z uses its symmetric part only)")
        offset = checks.finite_number(trigger.get("offset", 0.0), f"{where}.offset")
        T = trigger.get("T")
        has_dwell = T is not None and checks.nonneg_number(T, f"{where}.T") > 0
        # sampled when the document gives a period; --h then replaces it (else --h is the simulator's step)
        period = None
        if trigger.get("h") is not None:
            period = checks.positive_number(options.get("h", trigger["h"]), f"{where}.h", unit=" (seconds)")
        if has_dwell and period is not None:
            raise InputError(f"{where}: give a dwell time T or a sampling period h, not both")
        kmax = 0
        if trigger.get("kmax") is not None:
            kmax = checks.nonneg_int(trigger["kmax"], f"{where}.kmax")  # 0: none
            if kmax and period is None:
                raise InputError(f"{where}.kmax: needs a sampling period h (a sample is forced kmax h after the last)")
        reset = trigger.get("reset")
        if reset is not None:
            r = checks.numbers_list(reset, f"{where}.reset")
            if any(v not in (0.0, 1.0) for v in r):
                raise InputError(f"{where}.reset: expected 0 or 1 for each component of e, got {reset!r}")
            reset = tuple(int(v) for v in r)
        return cls(Q=Q, offset=offset, has_dwell=has_dwell, period=period, reset=reset or (), kmax=kmax)

    def __eq__(self, other):
        return (
            type(other) is type(self)
            and np.array_equal(self.Q, other.Q)
            and self.offset == other.offset
            and (self.has_dwell, self.period, self.reset, self.kmax)
            == (other.has_dwell, other.period, other.reset, other.kmax)
        )

    __hash__ = None  # type: ignore[assignment]

    def validate(self, nx: int, ne: int, where: str) -> None:
        nz = nx + ne
        if self.Q.shape != (nz, nz):
            raise InputError(
                f"{where}.Q: expected a {nz} x {nz} matrix over z = (x, e) ({nx} states x, {ne} errors e), "
                f"got {self.Q.shape[0]} x {self.Q.shape[1]}"
            )
        if self.reset and len(self.reset) != ne:
            raise InputError(f"{where}.reset: expected {ne} values (one per component of e), got {len(self.reset)}")

    def fields(self):
        d = {"Q": self.Q.tolist(), "offset": self.offset}
        if self.reset:
            d["reset"] = list(self.reset)
        if self.kmax:
            d["kmax"] = self.kmax
        return d

    @property
    def sampled(self) -> bool:
        return self.period is not None

    @property
    def homogeneous(self) -> bool:
        return self.offset == 0.0

    @property
    def uses_dwell(self) -> bool:
        return self.has_dwell

    def forms(self, design, cl, nz):
        self.validate(cl.A1.shape[0], nz - cl.A1.shape[0], "trigger")
        return [0.5 * (self.Q + self.Q.T)], [self.offset]

    def reset_mask(self, nx, ny, nu):
        m = super().reset_mask(nx, ny, nu)
        if self.reset:
            m[0, nx:] = self.reset
        return m

    def default_step(self, design, T, lam):
        if self.period is not None:
            return self.period
        if self.has_dwell:
            return min(H_PER_T * T, 0.15 / lam)  # rule (14)'s default
        return 0.05 / lam
