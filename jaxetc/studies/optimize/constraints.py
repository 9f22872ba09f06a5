"""Constraints of `optimize` on Monte Carlo means (`T>=0.07`, `cost<=3700`) and its Pareto pair of figures."""

from __future__ import annotations

import dataclasses
import math
import re

from ... import checks
from ...errors import InputError
from .space import FIGURES


@dataclasses.dataclass(frozen=True)
class Constraint:
    """`name op bound` on the Monte Carlo mean of a figure (`T` is the design's own)."""

    name: str
    op: str
    bound: float

    def __str__(self) -> str:
        return f"{self.name}{self.op}{self.bound:g}"

    def holds(self, value) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return {"<=": value <= self.bound, ">=": value >= self.bound, "<": value < self.bound, ">": value > self.bound}[
            self.op
        ]

    def violation(self, value) -> float:
        """How far `value` is from meeting the constraint, relative to the bound (<= 0: met), as Optuna's
        constraint value."""
        if value is None or not math.isfinite(value):
            return 1e6
        scale = abs(self.bound) if self.bound != 0 else 1.0
        v = (value - self.bound) / scale if self.op in ("<=", "<") else (self.bound - value) / scale
        if not self.holds(value):
            v = max(v, 1e-12)  # a strict inequality met with equality is a violation
        elif v > 0:
            v = 0.0
        return float(v)


_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z_0-9]*)\s*(<=|>=|<|>)\s*(\S+)\s*$")


def parse_constraint(text, what: str = "--constraint") -> Constraint:
    """`"T>=0.07"`, `"cost<=3700"`, `"decay_rate<=-0.2"`: a figure of `FIGURES`, an operator `<=`, `>=`,
    `<`, `>`, and a finite number."""
    if isinstance(text, Constraint):
        return text
    m = _CONSTRAINT.match(str(text))
    if not m:
        raise InputError(
            f"{what}: expected NAME<=VALUE or NAME>=VALUE (NAME one of {', '.join(FIGURES)}), got {text!r}"
        )
    name, op, value = m.groups()
    if name not in FIGURES:
        raise InputError(f"{what}: unknown figure {name!r} in {text!r} (expected one of {', '.join(FIGURES)})")
    try:
        bound = checks.finite_number(value, what)
    except InputError:
        raise InputError(f"{what}: expected a finite number after {op!r} in {text!r}, got {value!r}") from None
    return Constraint(name, op, bound)


def parse_pareto(text, what: str = "--pareto") -> tuple:
    """`"tau_avg,cost"`: two distinct figures, each improved in its own direction (`FIGURES`)."""
    if isinstance(text, (list, tuple)):
        parts = [str(p).strip() for p in text]
    else:
        parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2 or not all(parts):
        raise InputError(f"{what}: expected two figures A,B (e.g. tau_avg,cost), got {text!r}")
    bad = [p for p in parts if p not in FIGURES]
    if bad:
        raise InputError(f"{what}: unknown figure {bad[0]!r} (expected two of {', '.join(FIGURES)})")
    if parts[0] == parts[1]:
        raise InputError(f"{what}: expected two different figures, got {text!r}")
    return tuple(parts)


UNKNOWN_VIOLATION = 1.0  # the constraint value of a figure not measured (see _Objective._set_constraints)


def _feasible(t, constraints) -> bool:
    f = t.user_attrs.get("figures")
    return f is not None and all(c.holds(f.get(c.name)) for c in constraints)
