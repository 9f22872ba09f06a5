"""The paper's rule (14): no transmission while `tau < T`; at `tau = T` one at once if
`gamma^2 |e|^2 >= eps1 |y|^2` (jump priority on the boundary); else at the first crossing after."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..errors import InputError
from .base import Rule

__all__ = ["Rule14", "rule14_form", "H_PER_T"]

H_PER_T = 2.5  # default step of rule (14), in dwell times (at most 0.15 / lambda)


def rule14_form(design, cl, nz: int) -> np.ndarray:
    """`gamma^2 |e|^2 - eps1 |y|^2` as a form over `z = (x, e)` (`y = Cbar x`): the slack of (14)."""
    nx = cl.A1.shape[0]
    Q = np.zeros((nz, nz))
    Q[:nx, :nx] = -design.eps1 * cl.Cbar.T @ cl.Cbar
    Q[nx:, nx:] = design.gamma**2 * np.eye(nz - nx)
    return Q


@dataclasses.dataclass(frozen=True)
class Rule14(Rule):
    kind = "rule14"
    spec_keys: ClassVar[tuple[str, ...] | None] = ("T", "h")  # the dwell time, the step
    aliases: ClassVar[tuple[str, ...]] = (
        "continuous",
    )  # its name before 0.2: the mode of rule (14), checked continuously
    doc = "the paper's rule (14) with its dwell time T < MASP"
    guarantee = "theorem1"
    uses_gain = True
    title: ClassVar[str] = "the rule (14)"  # in messages

    @property
    def uses_dwell(self) -> bool:
        return True

    def forms(self, design, cl, nz):
        return [rule14_form(design, cl, nz)], [0.0]

    def default_step(self, design, T, lam):
        if not (math.isfinite(T) and T > 0):
            raise InputError(f"trigger.T: expected a positive dwell time for {self.title}, got {T}")
        return min(H_PER_T * T, 0.15 / lam)

    def guarantee_time(self, design, h):
        return float(design.T)
