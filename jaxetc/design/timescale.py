"""The time scale at which the LMIs of Theorem 1 are solved: a design knob the paper leaves unused.

Condition (8) is covariant under a change of time scale while the LMIs (9)-(10) are not (see
`trigger`): solving them for `(s A, s B, C)` and mapping back gives another certified design, and
the choice of `s` changes the design itself (on the paper's example, `s = 0.1` triples `T`).

Relative to the plant. A time scale given by the user is relative to the plant's own,
`s0 = 10^round(log10(1 / rho(Ap)))` (`rho` the spectral radius; 1 where `Ap` is nilpotent), which is 1
for the paper's plant (20) (`rho = 2`), so its numbers reproduce unchanged. The LMIs are solved at the
absolute scale `s = S s0`: a plant sped up or slowed down by a power of ten has its `s0` changed by the
same power, so it gets exactly the same design in its own time, by default and with `auto`.

`auto`: the relative scales `AUTO_SCALES` (13 points from 1e-2 to 1e1, a quarter decade apart), then a
bounded scalar search in `log10 S` (`scipy.optimize.minimize_scalar`, at most `AUTO_REFINE` solves)
between the neighbours of the best grid point, for the certified design with the largest `T`
(`criterion="T"`) or the smallest weighted objective of (19)/(21) mapped back (`"objective"`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import CertificationError, InfeasibleError, SolverError

__all__ = ["plant_time_scale", "AUTO_SCALES", "AUTO_RANGE", "auto_time_scale"]

AUTO_RANGE = (1e-2, 1e1)  # relative to the plant's own time scale
AUTO_SCALES = tuple(10.0 ** np.arange(-2.0, 1.01, 0.25))
AUTO_REFINE = 8


def plant_time_scale(plant) -> float:
    """`s0 = 10^round(log10(1 / rho(Ap)))`, a power of ten (1 where Ap has no nonzero eigenvalue)."""
    rho = float(np.max(np.abs(np.linalg.eigvals(plant.A))))
    if not (math.isfinite(rho) and rho > 1e-300):
        return 1.0
    return 10.0 ** round(math.log10(1.0 / rho))


def objective(design) -> float:
    lmi = design.lmi
    w = lmi["weights"]
    return w[0] * lmi["mu"] + w[1] * lmi["alpha"] + w[2] * lmi["beta"] + w[3] * lmi["eps"]


def auto_time_scale(solve_at, criterion: str = "T"):
    """The best certified design over relative time scales: `solve_at(S)` designs at relative scale S.

    Returns the design with `info["time_scale_search"]` (every scale tried and its value)."""
    from scipy.optimize import minimize_scalar

    tried = {}

    def value(design):
        if design is None or not design.certified:
            return -math.inf
        return design.T if criterion == "T" else -objective(design)

    def at(logs):
        key = round(float(logs), 6)
        if key not in tried:
            try:
                tried[key] = solve_at(10.0**key)
            except (InfeasibleError, SolverError, CertificationError, np.linalg.LinAlgError):
                tried[key] = None
        return value(tried[key])

    grid = [math.log10(s) for s in AUTO_SCALES]
    vals = [at(g) for g in grid]
    i = int(np.argmax(vals))
    if not math.isfinite(vals[i]):
        raise InfeasibleError(
            f"no time scale in {AUTO_RANGE[0]:g}..{AUTO_RANGE[1]:g} (relative to the plant's) gave a certified "
            "co-design; the LMIs are only sufficient (try an emulation design for a given controller)"
        )
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    if hi > lo:
        # a finite stand-in for -inf keeps the bounded search well defined where a point fails
        minimize_scalar(
            lambda g: -max(at(g), -1e300),
            bounds=(lo, hi),
            method="bounded",
            options={"maxiter": AUTO_REFINE, "xatol": 1e-3},
        )
    best_key = max(tried, key=lambda k: value(tried[k]))
    design = tried[best_key]
    info = dict(design.info)
    info["time_scale_search"] = {
        "criterion": criterion,
        "tried": [
            {"time_scale": 10.0**k, "value": (None if not math.isfinite(value(v)) else value(v))}
            for k, v in sorted(tried.items())
        ],
        "best_time_scale": 10.0**best_key,
    }
    return dataclasses.replace(design, info=info)
