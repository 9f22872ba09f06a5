"""Donkers & Heemels 2012: node `y` transmits when `|e_y|^2 > sigma_y |y|^2 + eps_y`, node `u` likewise with
`u`, each resetting its own part of `e`. Absolute thresholds: not homogeneous, practical stability only."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from .. import checks
from ..errors import InputError
from .base import Rule, param_name

__all__ = ["Decentralized"]


def _json_pair(trigger: dict, k: str, where: str) -> list[float]:
    """`sigma` or `eps` of a document: one or two JSON numbers >= 0 (not strings, not booleans); 1e-3 if absent."""
    v = trigger.get(k)
    if v is None:
        return [1e-3, 1e-3]
    name = param_name(where, k)
    items = v if isinstance(v, list) else [v]
    if not items or any(isinstance(x, bool) or not isinstance(x, int | float) for x in items):
        raise InputError(f"{name}: expected one or two numbers >= 0 (y node, u node), got {v!r}")
    return checks.pair(items, name)


@dataclasses.dataclass(frozen=True)
class Decentralized(Rule):
    kind = "decentralized"
    spec_keys: ClassVar[tuple[str, ...] | None] = ("sigma", "eps", "h")  # per node (one number: both), the step
    doc = "Donkers & Heemels 2012: a relative and absolute threshold per node (y, u)"
    guarantee = "none"
    sigma: tuple = (1e-3, 1e-3)
    eps: tuple = (1e-3, 1e-3)

    @property
    def homogeneous(self) -> bool:
        return False

    @classmethod
    def from_trigger(cls, trigger, where, options):
        sig = checks.pair(options["sigma"], "--sigma") if "sigma" in options else _json_pair(trigger, "sigma", where)
        ep = checks.pair(options["eps"], "--eps") if "eps" in options else _json_pair(trigger, "eps", where)
        return cls(sigma=tuple(sig), eps=tuple(ep))

    def fields(self):
        return {"sigma": list(self.sigma), "eps": list(self.eps)}

    def check_loop(self, cl, where):
        if cl.static:
            raise InputError(
                f"{where}: the decentralized rule has a node for u, which a static gain does not transmit "
                "(u = K y_hat is computed at the actuator)"
            )

    def forms(self, design, cl, nz):
        nx, ny, nu = cl.A1.shape[0], cl.ny, cl.nu
        Cb = cl.Cbar
        Cu = cl.Cu[:, :nx]  # u = Cc xc
        Qy = np.zeros((nz, nz))
        Qy[nx : nx + ny, nx : nx + ny] = np.eye(ny)
        Qy[:nx, :nx] = -self.sigma[0] * Cb.T @ Cb
        Qu = np.zeros((nz, nz))
        Qu[nx + ny :, nx + ny :] = np.eye(nu)
        Qu[:nx, :nx] = -self.sigma[1] * Cu.T @ Cu
        return [Qy, Qu], [self.eps[0], self.eps[1]]

    def reset_mask(self, nx, ny, nu):
        m = np.zeros((2, nx + ny + nu))
        m[0, nx : nx + ny] = 1
        m[1, nx + ny :] = 1
        return m

    def default_step(self, design, T, lam):
        return 0.05 / lam
