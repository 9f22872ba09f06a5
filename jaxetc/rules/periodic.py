"""Time-triggered sampling (Nesic, Teel, Carnevale 2009): a transmission every `h`, by default at the dwell
time (the MASP of (15)); Theorem 1's `gamma` guarantees it for `h < MASP`."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from ..errors import InputError
from .base import Rule

__all__ = ["Periodic"]


@dataclasses.dataclass(frozen=True)
class Periodic(Rule):
    kind = "periodic"
    spec_keys: ClassVar[tuple[str, ...] | None] = ("h", "T")  # the period (default T)
    doc = "time-triggered: a transmission every h (default T)"
    guarantee = "theorem1"

    @property
    def sampled(self) -> bool:
        return True

    @property
    def always(self) -> bool:
        return True

    def forms(self, design, cl, nz):
        return [np.zeros((nz, nz))], [0.0]

    def default_step(self, design, T, lam):
        if T > 0:
            return T
        raise InputError("--h: mode periodic needs a sampling period h (none in the design's trigger)")

    def guarantee_time(self, design, h):
        hh = h if h is not None else design.trigger_extra.get("h", design.T)
        return None if hh is None else float(hh)
