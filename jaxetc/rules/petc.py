"""Periodic event-triggered control (Meng et al. 2014; Heemels, Donkers, Teel 2013): rule (14)'s condition
`phi >= 0` checked only at multiples of `h` (no dwell time besides `h`). Not covered by Theorem 1."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from ..errors import InputError
from .base import Rule
from .rule14 import rule14_form

__all__ = ["PETC"]


@dataclasses.dataclass(frozen=True)
class PETC(Rule):
    kind = "petc"
    spec_keys: ClassVar[tuple[str, ...] | None] = ("h",)  # the sampling period
    doc = "rule (14)'s condition checked every h"
    guarantee = "none"
    uses_gain = True

    @property
    def sampled(self) -> bool:
        return True

    def forms(self, design, cl, nz):
        return [rule14_form(design, cl, nz)], [0.0]

    def default_step(self, design, T, lam):
        raise InputError("--h: mode petc needs a sampling period h (none in the design's trigger)")
