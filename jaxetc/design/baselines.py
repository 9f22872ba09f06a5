"""Controllers designed without the network in mind, for emulation baselines. NumPy/SciPy only."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..model import Controller, Plant

__all__ = ["observer_based_controller"]


def observer_based_controller(
    plant: Plant, q: float = 1.0, r: float = 1.0, qo: float = 1.0, ro: float = 1.0
) -> Controller:
    """LQG-style observer-based controller: state feedback `u = -K xhat` from the LQR with
    `Q = q I, R = r I`, Luenberger gain `Lo` from the dual Riccati equation with `qo I, ro I`.

    In the paper's form (3): `Ac = A - B K - Lo C`, `Bc = Lo`, `Cc = -K`.
    """
    A, B, C = plant.A, plant.B, plant.C
    n = plant.n
    X = scipy.linalg.solve_continuous_are(A, B, q * np.eye(n), r * np.eye(plant.nu))
    K = np.linalg.solve(r * np.eye(plant.nu), B.T @ X)
    Yo = scipy.linalg.solve_continuous_are(A.T, C.T, qo * np.eye(n), ro * np.eye(plant.ny))
    Lo = Yo @ C.T / ro
    return Controller(A - B @ K - Lo @ C, Lo, -K)
