"""The triggering schemes: the paper's rule (14) and the ones it compares with.

Each scheme owns what distinguishes it: its trigger functions as quadratic forms of `z = (x, e)`
(`phi_q = z' Q_q z - offset_q`, a node `q` transmits when `phi_q >= 0`), which parts of `e` a node's
transmission resets, its default step, whether it is homogeneous (then the state can be renormalised
at every transmission without changing any event time), and whether its trigger is checked
continuously (`sampled = False`: localised inside each step) or only at multiples of `h`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import checks
from ..errors import InputError

__all__ = ["Scheme", "Rule14", "Periodic", "PETC", "Decentralized", "scheme_for", "H_PER_T"]

H_PER_T = 2.5  # default step of rule (14), in dwell times (at most 0.15 / lambda)


@dataclasses.dataclass(frozen=True)
class Scheme:
    kind = ""
    sampled = False  # trigger checked only at multiples of h
    homogeneous = True  # trigger of degree 2 and flow of degree 1: renormalising changes no event time
    uses_dwell = False  # the dwell time T of (14) after each transmission

    def forms(self, design, cl, nz):
        """`(Qs, offsets)`: one quadratic form and offset per node."""
        raise NotImplementedError

    def reset_mask(self, nx, ny, nu) -> np.ndarray:
        """Rows: nodes; columns: which components of `z` a node's transmission sets to zero."""
        m = np.zeros((1, nx + ny + nu))
        m[0, nx:] = 1
        return m

    def default_step(self, design, T, lam) -> float:
        raise NotImplementedError


def _rule14_form(design, cl, nz):
    nx = cl.A1.shape[0]
    Q = np.zeros((nz, nz))
    Q[:nx, :nx] = -design.eps1 * cl.Cbar.T @ cl.Cbar  # -eps1 |y|^2, y = Cbar x
    Q[nx:, nx:] = design.gamma**2 * np.eye(nz - nx)  # gamma^2 |e|^2
    return Q


@dataclasses.dataclass(frozen=True)
class Rule14(Scheme):
    """The paper's rule (14): no transmission while `tau < T`; at `tau = T` one at once if
    `gamma^2 |e|^2 >= eps1 |y|^2` (jump priority on the boundary); else at the first crossing after."""

    kind = "continuous"
    uses_dwell = True

    def forms(self, design, cl, nz):
        return [_rule14_form(design, cl, nz)], [0.0]

    def default_step(self, design, T, lam):
        if not (math.isfinite(T) and T > 0):
            raise InputError(f"trigger.T: expected a positive dwell time for the rule (14), got {T}")
        return min(H_PER_T * T, 0.15 / lam)


@dataclasses.dataclass(frozen=True)
class Periodic(Scheme):
    """Time-triggered: a transmission every `h` (by default at the dwell time: the MASP of (15))."""

    kind = "periodic"
    sampled = True

    def forms(self, design, cl, nz):
        return [np.zeros((nz, nz))], [0.0]

    def default_step(self, design, T, lam):
        if T > 0:
            return T
        raise InputError("--h: mode periodic needs a sampling period h (none in the design's trigger)")


@dataclasses.dataclass(frozen=True)
class PETC(Scheme):
    """Periodic event-triggered control (Meng et al. 2014): rule (14)'s condition `phi >= 0` checked only
    at multiples of `h` (no dwell time besides `h`)."""

    kind = "petc"
    sampled = True

    def forms(self, design, cl, nz):
        return [_rule14_form(design, cl, nz)], [0.0]

    def default_step(self, design, T, lam):
        raise InputError("--h: mode petc needs a sampling period h (none in the design's trigger)")


@dataclasses.dataclass(frozen=True)
class Decentralized(Scheme):
    """Donkers & Heemels 2012: node `y` transmits when `|e_y|^2 > sigma_y |y|^2 + eps_y`, node `u` likewise
    with `u`, each resetting its own part of `e`. Absolute thresholds: not homogeneous."""

    kind = "decentralized"
    homogeneous = False
    sigma: tuple = (1e-3, 1e-3)
    eps: tuple = (1e-3, 1e-3)

    def forms(self, design, cl, nz):
        nx, ny, nu = cl.A1.shape[0], cl.ny, cl.nu
        Cb = cl.Cbar
        Cu = np.hstack([np.zeros((nu, nx // 2)), design.controller.C])
        Qy = np.zeros((nz, nz))
        Qy[nx:nx + ny, nx:nx + ny] = np.eye(ny)
        Qy[:nx, :nx] = -self.sigma[0] * Cb.T @ Cb
        Qu = np.zeros((nz, nz))
        Qu[nx + ny:, nx + ny:] = np.eye(nu)
        Qu[:nx, :nx] = -self.sigma[1] * Cu.T @ Cu
        return [Qy, Qu], [self.eps[0], self.eps[1]]

    def reset_mask(self, nx, ny, nu):
        m = np.zeros((2, nx + ny + nu))
        m[0, nx:nx + ny] = 1
        m[1, nx + ny:] = 1
        return m

    def default_step(self, design, T, lam):
        return 0.05 / lam


def scheme_for(kind: str, trigger_extra: dict, sigma=None, eps=None) -> Scheme:
    kind = checks.mode(kind)
    if kind == "continuous":
        return Rule14()
    if kind == "periodic":
        return Periodic()
    if kind == "petc":
        return PETC()
    sig = checks.pair(trigger_extra.get("sigma", 1e-3) if sigma is None else sigma, "--sigma")
    ep = checks.pair(trigger_extra.get("eps", 1e-3) if eps is None else eps, "--eps")
    return Decentralized(sigma=tuple(sig), eps=tuple(ep))
