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


QUAD_RTOL = 1e-13  # the relative tolerance of every quadrature here


def _quad_cost(F, Qc, z, s):
    """`int_0^s z(r)' Qc z(r) dr` along the flow from `z` by adaptive quadrature (relative 1e-13)."""
    val, _ = scipy.integrate.quad(
        lambda r: float((v := scipy.linalg.expm(F * r) @ z) @ Qc @ v), 0.0, s, epsabs=0.0, epsrel=QUAD_RTOL, limit=200
    )
    return val


def _rule14_phi(design, cl, nx, ne):
    """Rule (14)'s `phi = gamma^2 |e|^2 - eps1 |y|^2` as a form over `z` (a transmission where it is >= 0)."""
    Q = np.zeros((nx + ne, nx + ne))
    Q[:nx, :nx] = -design.eps1 * cl.Cbar.T @ cl.Cbar
    Q[nx:, nx:] = design.gamma**2 * np.eye(ne)
    return Q


def _figures_of_pieces(F, Qc, nx, pieces, horizon):
    """The cost over the pieces of flow `(start, state there, end)` by quadrature, and the decay rate from `|x|` at
    H/2 and H."""
    cost, probes = 0.0, {}
    for t0, za, t1 in pieces:
        if t1 > t0:
            cost += _quad_cost(F, Qc, za, t1 - t0)
        for name, tp in (("half", 0.5 * horizon), ("end", horizon)):
            if t0 < tp <= t1 and name not in probes:
                probes[name] = np.linalg.norm((scipy.linalg.expm(F * (tp - t0)) @ za)[:nx])
    return cost, (np.log(probes["end"]) - np.log(probes["half"])) / (0.5 * horizon)


def dense_cost(design, z0, events, horizon, Q=1.0, R=0.0):
    """The same cost by adaptive quadrature of the integrand on each interval (a check of `replay`)."""
    F, Qc, nx, ny, nu, _ = _blocks(design, Q, R)
    z = np.asarray(z0, float).copy()
    t = 0.0
    cost = 0.0
    for te in sorted(list(events) + [horizon]):
        s = min(te, horizon) - t
        if s > 0:
            cost += _quad_cost(F, Qc, z, s)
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
    return sum(
        scipy.integrate.quad(f, a, b, epsabs=0.0, epsrel=QUAD_RTOL, limit=200)[0] for a, b in zip(pts[:-1], pts[1:])
    )


def delayed_update(design, z_k, z_d):
    """The held values take at `t_k + d` the values sampled at `t_k`: `y_hat = Cp xp(t_k)`, `u_hat = Cc xc(t_k)`;
    `e = (y_hat - y, u_hat - u)` at `t_k + d` from the states `z_k` (at `t_k`) and `z_d` (at `t_k + d`), written
    from the definition of `e` (model (5))."""
    n = design.plant.n
    Cp, Cc = design.plant.C, design.controller.C
    ny = Cp.shape[0]
    z = np.array(z_d, float)
    z[2 * n : 2 * n + ny] = Cp @ z_k[:n] - Cp @ z_d[:n]
    z[2 * n + ny :] = Cc @ z_k[n : 2 * n] - Cc @ z_d[n : 2 * n]
    return z


def reference_delay(design, z0, d, horizon=20.0, scan=None, Q=1.0, R=0.0):
    """Rule (14) with a constant delay `d < T` of the held values' updates, afresh: after a transmission at `t_k`
    (nothing changes then) the state flows for `d`, the held values take the values sampled at `t_k`
    (`delayed_update`), the state flows on; no transmission before `t_k + T`, one at `t_k + T` if `phi >= 0` there,
    else at the first crossing after (a scan of step `scan`, brentq). The cost by adaptive quadrature on every
    piece of flow, `|x|` at H/2 and H. Returns `(events, cost, decay_rate)` over `[0, horizon]`."""
    import scipy.optimize

    F, Qc, nx, ny, nu, cl = _blocks(design, Q, R)
    Qphi = _rule14_phi(design, cl, nx, ny + nu)
    T = design.T
    scan = scan or T / 64

    def flow(z, s):
        return scipy.linalg.expm(F * s) @ z

    def phi(z):
        return float(z @ Qphi @ z)

    def next_event(zs, ts, t):
        """The next transmission after the one at `t` (the flow from `zs` at `ts`), or inf beyond the horizon."""
        if t + T > horizon:
            return np.inf
        if phi(flow(zs, t + T - ts)) >= 0:
            return t + T
        a = T
        while phi(flow(zs, t + a + scan - ts)) < 0:
            a += scan
            if t + a > horizon:
                return np.inf
        return t + scipy.optimize.brentq(
            lambda s: phi(flow(zs, t + s - ts)), a, a + scan, xtol=1e-14, rtol=4 * np.finfo(float).eps
        )

    pieces, events = [], []  # pieces: (start, state there, end) of the flow between breakpoints
    z, t, pending = np.asarray(z0, float), 0.0, False
    while True:
        if pending:  # the update of the transmission at t comes at t + d
            if t + d >= horizon:
                pieces.append((t, z, horizon))
                break
            pieces.append((t, z, t + d))
            zs, ts = delayed_update(design, z, flow(z, d)), t + d
        else:
            zs, ts = z, t
        te = next_event(zs, ts, t)
        if te > horizon:
            pieces.append((ts, zs, horizon))
            break
        pieces.append((ts, zs, te))
        events.append(te)
        z, t, pending = flow(zs, te - ts), te, True
    cost, decay = _figures_of_pieces(F, Qc, nx, pieces, horizon)
    return np.array(events), cost, decay


def reference_delay_sampled(design, z0, d, h, horizon, always=False, Q=1.0, R=0.0):
    """PETC (rule (14)'s condition `phi >= 0` at the samples `k h`; every sample when `always`, periodic) with a
    delay `d < h` of the held values' updates, afresh: the sample indices of the transmissions, the cost by
    quadrature, the decay rate from `|x|` at H/2 and H."""
    F, Qc, nx, ny, nu, cl = _blocks(design, Q, R)
    Qphi = _rule14_phi(design, cl, nx, ny + nu)

    def flow(z, s):
        return scipy.linalg.expm(F * s) @ z

    pieces, idx = [], []
    z, t, pending, k = np.asarray(z0, float), 0.0, False, 0
    while t < horizon:
        if pending:
            pieces.append((t, z, min(t + d, horizon)))
            zs, ts = delayed_update(design, z, flow(z, d)), t + d
        else:
            zs, ts = z, t
        t1 = (k + 1) * h
        if ts < horizon:
            pieces.append((ts, zs, min(t1, horizon)))
        if t1 > horizon:
            break
        z, t, k = flow(zs, t1 - ts), t1, k + 1
        pending = always or float(z @ Qphi @ z) >= 0
        if pending:
            idx.append(k)
    cost, decay = _figures_of_pieces(F, Qc, nx, pieces, horizon)
    return np.array(idx), cost, decay
