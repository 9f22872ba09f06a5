"""An independent reference for the control figures (not used by jaxetc itself).

Given the transmission times of a trajectory (from the slow reference of `reference.py`, or periodic
instants), it rebuilds the trajectory with `scipy.linalg.expm` evaluated afresh for every interval, without
any renormalisation, and integrates the cost on each interval with Van Loan's block exponential (or, in
`dense_cost`, with adaptive quadrature of the integrand). The cost's integrand is written directly in the
variables of the model (5)-(6): `xp' Q xp + uhat' R uhat` with `uhat = Cc xc + e_u`.
"""

import numpy as np
import scipy.integrate
import scipy.linalg

from jaxetc.model import closed_loop


def _blocks(design, Q, R):
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix
    n, nu, ny = design.plant.n, design.plant.nu, design.plant.ny
    nx = 2 * n
    nz = nx + ny + nu
    Q = np.eye(n) * Q if np.ndim(Q) == 0 else np.asarray(Q, float)
    R = np.eye(nu) * R if np.ndim(R) == 0 else np.asarray(R, float)
    Sx = np.zeros((n, nz))
    Sx[:, :n] = np.eye(n)
    Su = np.zeros((nu, nz))
    Su[:, n:nx] = design.controller.C
    Su[:, nx + ny :] = np.eye(nu)
    Qc = Sx.T @ Q @ Sx + Su.T @ R @ Su
    return F, Qc, nx, ny, nu, cl


def _van_loan(F, Qc, s):
    m = F.shape[0]
    M = np.zeros((2 * m, 2 * m))
    M[:m, :m] = -F.T
    M[:m, m:] = Qc
    M[m:, m:] = F
    E = scipy.linalg.expm(M * s)
    return E[m:, m:].T @ E[:m, m:]


def replay(design, z0, events, horizon, Q=1.0, R=0.0, nodes=None):
    """Cost over [0, horizon], |x| at H/2 and at H, from the transmission times `events` (all nodes reset
    at each, or the node bits in `nodes`: 1 = y, 2 = u)."""
    F, Qc, nx, ny, nu, _ = _blocks(design, Q, R)
    z = np.asarray(z0, float).copy()
    t = 0.0
    cost = 0.0
    probes = {}
    stops = sorted(list(events) + [horizon])
    for i, te in enumerate(stops):
        for name, tp in (("half", 0.5 * horizon), ("end", horizon)):
            if t < tp <= te and name not in probes:
                probes[name] = np.linalg.norm((scipy.linalg.expm(F * (tp - t)) @ z)[:nx])
        s = min(te, horizon) - t
        if s > 0:
            cost += float(z @ _van_loan(F, Qc, s) @ z)
        if te >= horizon:
            break
        z = scipy.linalg.expm(F * (te - t)) @ z
        bits = 3 if nodes is None else int(nodes[i])
        if bits & 1:
            z[nx : nx + ny] = 0.0
        if bits & 2:
            z[nx + ny :] = 0.0
        t = te
    decay = (np.log(probes["end"]) - np.log(probes["half"])) / (0.5 * horizon)
    return cost, decay


def dense_cost(design, z0, events, horizon, Q=1.0, R=0.0):
    """The same cost by adaptive quadrature of the integrand on each interval (a check of `replay`)."""
    F, Qc, nx, ny, nu, _ = _blocks(design, Q, R)
    z = np.asarray(z0, float).copy()
    t = 0.0
    cost = 0.0
    for te in sorted(list(events) + [horizon]):
        s = min(te, horizon) - t
        if s > 0:
            zz = z
            val, _ = scipy.integrate.quad(
                lambda r: float((v := scipy.linalg.expm(F * r) @ zz) @ Qc @ v),  # noqa: B023 (called within the iteration)
                0.0,
                s,
                epsabs=0.0,
                epsrel=1e-13,
                limit=200,
            )
            cost += val
        if te >= horizon:
            break
        z = scipy.linalg.expm(F * (te - t)) @ z
        z[nx:] = 0.0
        t = te
    return cost


def continuous_cost(design, z0, horizon, Q=1.0, R=0.0):
    """The same controller with continuous feedback (e = 0) from the same x(0): quadrature of
    xp' Q xp + (Cc xc)' R (Cc xc) along x(t) = expm(A1 t) x(0)."""
    F, Qc, nx, ny, nu, cl = _blocks(design, Q, R)
    x0 = np.asarray(z0, float)[:nx]
    Qx = Qc[:nx, :nx]
    f = lambda r: float((v := scipy.linalg.expm(cl.A1 * r) @ x0) @ Qx @ v)  # noqa: E731
    pts = np.linspace(0.0, horizon, 41)
    return sum(scipy.integrate.quad(f, a, b, epsabs=0.0, epsrel=1e-13, limit=200)[0] for a, b in zip(pts[:-1], pts[1:]))
