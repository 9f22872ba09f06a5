"""An independent, slow reference simulator in NumPy/SciPy (not used by jaxetc itself).

Exact flow with `scipy.linalg.expm` evaluated afresh at every time asked for, a fine scan for the
first sign change of the trigger function after the dwell time, and `scipy.optimize.brentq` for the
crossing. Rule (14) with jump priority: at tau = T a transmission if phi >= 0, else at the first
crossing after T.
"""

import math
import warnings

import numpy as np
import scipy.linalg
import scipy.optimize

from jaxetc.model import closed_loop


def reference_events(design, z0, n_events=50, horizon=20.0, scan=None, xtol=1e-14, lost=None):
    """Rule (14)'s transmission times; `lost(k)`: whether transmission k (0, 1, ...) is lost (its clock resets, the
    held values, hence e, do not change)."""
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix
    nx = cl.A1.shape[0]
    ne = cl.B1.shape[1]
    Q = np.zeros((nx + ne, nx + ne))
    Q[:nx, :nx] = -design.eps1 * cl.Cbar.T @ cl.Cbar
    Q[nx:, nx:] = design.gamma**2 * np.eye(ne)
    T = design.T
    scan = scan or T / 64

    def phi(z):
        return float(z @ Q @ z)

    def flow(z, s):
        return scipy.linalg.expm(F * s) @ z

    z = np.asarray(z0, float)
    t = 0.0
    events = []
    while len(events) < n_events and t < horizon:
        zT = flow(z, T)
        if phi(zT) >= 0:
            tau = T
        else:
            a = T
            while True:
                b = a + scan
                if phi(flow(z, b)) >= 0:
                    break
                a = b
                if t + a > horizon:
                    return np.array(events)
            tau = scipy.optimize.brentq(lambda s: phi(flow(z, s)), a, b, xtol=xtol, rtol=4 * np.finfo(float).eps)  # noqa: B023 (called within the iteration)
        t += tau
        if t > horizon:
            break
        events.append(t)
        z = flow(z, tau)
        if lost is None or not lost(len(events) - 1):
            z[nx:] = 0.0
        z = z / np.linalg.norm(z)
    return np.array(events)


def reference_decentralized(design, z0, n_events=10, sigma=(1e-3, 1e-3), eps=(1e-3, 1e-3), scan=1e-5, horizon=5.0):
    """Decentralised rule of Donkers & Heemels 2012: node y transmits when |e_y|^2 > sigma_y |y|^2 + eps_y,
    node u when |e_u|^2 > sigma_u |u|^2 + eps_u; each resets its own part of e. Events of either node."""
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix
    nx = cl.A1.shape[0]
    ny = cl.ny
    Cy = cl.Cbar
    Cu = np.hstack([np.zeros((cl.nu, nx // 2)), design.controller.C])

    def phis(z):
        x, ey, eu = z[:nx], z[nx : nx + ny], z[nx + ny :]
        return np.array(
            [ey @ ey - sigma[0] * (Cy @ x) @ (Cy @ x) - eps[0], eu @ eu - sigma[1] * (Cu @ x) @ (Cu @ x) - eps[1]]
        )

    def flow(z, s):
        return scipy.linalg.expm(F * s) @ z

    z = np.asarray(z0, float)
    t = 0.0
    events = []
    while len(events) < n_events and t < horizon:
        a = 0.0
        while True:
            b = a + scan
            if np.max(phis(flow(z, b))) >= 0:
                break
            a = b

        def f(s):
            return np.max(phis(flow(z, s)))  # noqa: B023 (called within the iteration)

        # a node already at its threshold right after the other one's reset transmits at once
        tau = 0.0 if f(a) >= 0 else scipy.optimize.brentq(f, a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps)
        t += tau
        events.append(t)
        z = flow(z, tau)
        hit = phis(z) >= -1e-12 * (1 + np.abs(phis(z)))
        if hit[0]:
            z[nx : nx + ny] = 0.0
        if hit[1]:
            z[nx + ny :] = 0.0
    return np.array(events)


def _slack_form(design, cl):
    """`s(x, e) = eps1 |y|^2 - gamma^2 |e|^2` as a form over z (the negative of rule (14)'s phi)."""
    nx = cl.A1.shape[0]
    ne = cl.B1.shape[1]
    S = np.zeros((nx + ne, nx + ne))
    S[:nx, :nx] = design.eps1 * cl.Cbar.T @ cl.Cbar
    S[nx:, nx:] = -(design.gamma**2) * np.eye(ne)
    return S


ETA_QUAD_RTOL = 1e-13  # eta_along's relative tolerance of its quadrature


def eta_along(F, S, lam, z, eta, a, b):
    """eta(b) from eta(a) along the flow from z = z(a): e^{-lam (b - a)} eta(a) + int_a^b e^{-lam (b - r)}
    s(z(r)) dr, the integral by adaptive quadrature (scipy.integrate.quad) of the exact flow."""
    import scipy.integrate

    if b <= a:
        return eta

    def f(r):
        zr = scipy.linalg.expm(F * (r - a)) @ z
        return math.exp(-lam * (b - r)) * float(zr @ S @ zr)

    with warnings.catch_warnings():  # "roundoff error is detected" near the requested 1e-13: still within 1e-12
        warnings.simplefilter("ignore", scipy.integrate.IntegrationWarning)
        val, _ = scipy.integrate.quad(f, a, b, epsabs=0.0, epsrel=ETA_QUAD_RTOL, limit=200)
    return math.exp(-lam * (b - a)) * eta + val


def reference_dynamic(design, z0, lam, theta, eta0=0.0, n_events=30, horizon=20.0, scan=None, xtol=1e-14):
    """The dynamic rule (jaxetc/rules/dynamic.py) afresh: no transmission while tau < T (eta decays,
    eta' = -lam eta); at tau = T one if psi = -(eta + theta s) >= 0; else at the first crossing of psi after T
    (a scan of step `scan`, then brentq), eta integrated by quadrature. Returns the transmission times."""
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix
    nx = cl.A1.shape[0]
    S = _slack_form(design, cl)
    T = design.T
    scan = scan or T / 64
    return _filtered_events(F, nx, S, T, z0, (lam, theta, eta0), n_events, horizon, scan, xtol)


def _filtered_events(F, nx, S, T, z0, memory, n_events, horizon, scan, xtol):
    """The transmission times of a rule with the slack form `S` (`s = z' S z`) afresh: no transmission while
    `tau < T` (`eta' = -lam eta`); at `tau = T` (when `T > 0`) one if `psi >= 0` already, else at the first sign
    change of `psi` after (a scan of step `scan`, then brentq); `psi = -(eta + theta s)` with `memory = (lam, theta,
    eta0)` (`eta' = -lam eta + s`, by quadrature, `eta_along`), `psi = -s` without. A transmission resets `e` (the
    components past `nx`); the state is renormalised, `eta` with it (degree 2, like `|z|^2`)."""

    def flow(z, s):
        return scipy.linalg.expm(F * s) @ z

    def psi(zs, eta_s):  # >= 0: a transmission
        return -(eta_s + theta * float(zs @ S @ zs)) if memory is not None else -float(zs @ S @ zs)

    lam, theta, eta0 = memory if memory is not None else (0.0, 1.0, 0.0)
    z = np.asarray(z0, float)
    eta = float(eta0)
    t = 0.0
    events = []
    while len(events) < n_events and t < horizon:
        a, za = T, flow(z, T)
        eta_a = math.exp(-lam * T) * eta
        if T > 0 and psi(za, eta_a) >= 0:
            tau, eta_ev = T, eta_a
        else:
            while True:
                b = a + scan
                zb = flow(z, b)
                eta_b = eta_along(F, S, lam, za, eta_a, a, b) if memory is not None else 0.0
                if psi(zb, eta_b) >= 0:
                    break
                a, za, eta_a = b, zb, eta_b
                if t + a > horizon:
                    return np.array(events)

            def g(s, z=z, a=a, za=za, eta_a=eta_a):
                eta_s = eta_along(F, S, lam, za, eta_a, a, s) if memory is not None else 0.0
                return psi(flow(z, s), eta_s)

            lo = a if a > 0 else 1e-300
            tau = scipy.optimize.brentq(g, lo, b, xtol=xtol, rtol=4 * np.finfo(float).eps)
            eta_ev = eta_along(F, S, lam, za, eta_a, a, tau) if memory is not None else 0.0
        t += tau
        if t > horizon:
            break
        events.append(t)
        z = flow(z, tau)
        z[nx:] = 0.0
        nrm2 = float(z @ z)
        z, eta = z / math.sqrt(nrm2), eta_ev / nrm2
    return np.array(events)


def state_feedback_flow(A, B, K):
    """`F` of `z = (x, e)`, `e = x_hat - x`, for `u = K x_hat` on `x' = A x + B u` (C = I), built here from its
    definition: `x' = (A + B K) x + B K e`, `e' = -x'`."""
    A, B, K = (np.asarray(M, float) for M in (A, B, K))
    top = np.hstack([A + B @ K, B @ K])
    return np.vstack([top, -top])


def reference_relative(A, B, K, sigma, z0, n_events=50, horizon=20.0, T=0.0, scan=1e-3, xtol=1e-14, memory=None):
    """Tabuada's rule `|e|^2 >= sigma^2 |x|^2` checked continuously (after a dwell time `T` if given: at `tau = T`
    a transmission at once if it holds), afresh: `expm` at every time asked for, a scan of step `scan` for the
    first sign change, brentq. `memory = (lam, theta, eta0)`: Girard's rule, a transmission when
    `eta + theta s <= 0`, `s = sigma^2 |x|^2 - |e|^2`, `eta' = -lam eta + s` (after T; `-lam eta` within it),
    eta by quadrature (`eta_along`). Returns the transmission times."""
    F = state_feedback_flow(A, B, K)
    n = F.shape[0] // 2
    S = np.zeros_like(F)
    S[:n, :n] = sigma**2 * np.eye(n)
    S[n:, n:] = -np.eye(n)
    return _filtered_events(F, n, S, T, z0, memory, n_events, horizon, scan, xtol)


def reference_relative_sampled(A, B, K, sigma, h, z0, n_samples=400, kmax=0):
    """Tabuada's rule checked at multiples of `h` only (PETC), a sample forced `kmax h` after the last when
    `kmax > 0`: the sample indices of the transmissions, by stepping `expm(F h)` afresh."""
    F = state_feedback_flow(A, B, K)
    n = F.shape[0] // 2
    Ph = scipy.linalg.expm(F * h)
    z = np.asarray(z0, float)
    last, out = 0, []
    for k in range(1, n_samples + 1):
        z = Ph @ z
        fire = float(z[n:] @ z[n:]) >= sigma**2 * float(z[:n] @ z[:n]) or (kmax and k - last >= kmax)
        if fire:
            out.append(k)
            last = k
            z[n:] = 0.0
        z = z / np.linalg.norm(z)
    return np.array(out)
