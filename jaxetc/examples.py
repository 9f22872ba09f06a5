"""Examples shipped with jaxetc: the paper's plant (20) and its published designs (Table I); the same plant with its
whole state measured and the state feedback `K = [1, -4]` of Tabuada (2007) and ETCetera's examples."""

from __future__ import annotations

import math
from typing import Any

from .model import Plant

__all__ = ["donkers2012", "tabuada2007", "state_feedback_design", "PAPER_ROWS", "paper_design", "PLANTS", "DESIGNS"]


def donkers2012() -> Plant:
    """Example 2 of Donkers & Heemels 2012, the paper's example (20)."""
    return Plant([[0.0, 1.0], [-2.0, 3.0]], [[0.0], [1.0]], [[-1.0, 4.0]])


def tabuada2007() -> Plant:
    """The paper's plant (20) with its whole state measured (`C = I`): the example of Tabuada (IEEE TAC 52(9),
    2007) and of ETCetera's examples."""
    return Plant([[0.0, 1.0], [-2.0, 3.0]], [[0.0], [1.0]], [[1.0, 0.0], [0.0, 1.0]])


def state_feedback_design() -> dict:
    """`u = K x_hat`, `K = [1, -4]` (ETCetera's convention: `A + B K = [[0, 1], [-1, -1]]`) on `tabuada2007`, with
    Tabuada's rule at `sigma = 0.1` (certified; `tests/test_state_feedback.py`)."""
    return {
        "plant": tabuada2007().to_dict(),
        "controller": {"K": [[1.0, -4.0]]},
        "trigger": {"kind": "tabuada", "sigma": 0.1},
        "method": "Tabuada 2007, ETCetera's example (state feedback)",
    }


# The paper's section V, as printed (4 digits); `T` as printed (slightly above the MASP of (15): MASP(sqrt(18433), 4.0586) = 0.011355).
PAPER_ROWS: dict[str, dict[str, Any]] = {
    "paper-19": dict(
        weights=(1, 1, 1, 0),
        T=0.0114,
        mu=18433,
        eps=2.7709e6,
        L=4.0586,
        alpha=4681.5,
        beta=4.6599,
        tau_min=0.0114,
        tau_avg=0.0114,
        Ac=[[1.0919, -1.1422], [4.9734, -6.1425]],
        Bc=[[16.7501], [64.6472]],
        Cc=[[0.1157, -0.0928]],
    ),
    "paper-21a": dict(
        weights=(1, 1, 1, 1),
        T=0.0113,
        mu=18455,
        eps=28.6475,
        L=4.0624,
        alpha=4687.7,
        beta=4.6669,
        tau_min=0.0113,
        tau_avg=0.0116,
        Ac=[[1.0927, -1.1423], [4.9809, -6.1477]],
        Bc=[[16.7530], [64.7121]],
        Cc=[[0.1158, -0.0927]],
    ),
    "paper-21b": dict(
        weights=(1, 0, 0, 1e4),
        T=0.0109,
        mu=19856,
        eps=0.4054,
        L=4.3801,
        alpha=8757,
        beta=4418.3,
        tau_min=0.0109,
        tau_avg=0.0261,
        Ac=[[1.1684, -1.1627], [5.6744, -6.6241]],
        Bc=[[16.9843], [70.3309]],
        Cc=[[0.1182, -0.0908]],
    ),
}


def paper_design(name: str) -> dict:
    """A hand-written design document of one of the paper's printed controllers."""
    r = PAPER_ROWS[name]
    p = donkers2012()
    return {
        "plant": p.to_dict(),
        "controller": {"A": r["Ac"], "B": r["Bc"], "C": r["Cc"]},
        "trigger": {"gamma": math.sqrt(r["mu"]), "eps1": 1.0 / r["eps"], "T": r["T"]},
        "method": "paper (as printed)",
    }


PLANTS = {"donkers2012": donkers2012, "tabuada2007": tabuada2007}
DESIGNS: dict[str, Any] = {name: (lambda name=name: paper_design(name)) for name in PAPER_ROWS}
DESIGNS["tabuada2007-sf"] = state_feedback_design
