"""What a control engineer would write instead, for the benchmark (`jaxetc bench`).

- `numpy_lockstep`: NumPy, all initial conditions in lockstep, exact flow `expm(F h)` with
  `h = T / 8`, and bisection on a table of `expm(F h / 2^j)` inside a step where `phi` changes sign.
- `scipy_events`: `scipy.integrate.solve_ivp` (RK45, rtol 1e-9, atol 1e-12) with a terminal event,
  looping over transmissions and initial conditions in Python.
- `diffrax_events` (optional, `pip install jaxetc[bench]`): diffrax Tsit5 with a PID controller at the
  same tolerances and `diffrax.Event` with a Newton root find (trigger function normalised by
  `mu |z|^2`), one inter-transmission interval per `diffeqsolve` inside a `lax.while_loop`,
  jit and vmap over initial conditions.

Each returns `(n_events (N,), first_events (N, K))`, the rule (14) with jump priority at `tau = T`.
"""

from __future__ import annotations

import numpy as np
import scipy.integrate
import scipy.linalg

from ..model import closed_loop

__all__ = ["numpy_lockstep", "scipy_events", "diffrax_events", "forms"]


def forms(design):
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix
    nx = cl.A1.shape[0]
    ne = cl.B1.shape[1]
    Q = np.zeros((nx + ne, nx + ne))
    Q[:nx, :nx] = -design.eps1 * cl.Cbar.T @ cl.Cbar
    Q[nx:, nx:] = design.gamma**2 * np.eye(ne)
    return F, Q, nx


def numpy_lockstep(design, z0, horizon=20.0, keep=50, sub=8, levels=34):
    F, Q, nx = forms(design)
    T = design.T
    h = T / sub
    Phi = scipy.linalg.expm(F * h)
    table = [scipy.linalg.expm(F * h / 2.0**j) for j in range(1, levels + 1)]
    Z = np.array(z0, float)
    N = Z.shape[0]
    k = np.zeros(N, int)  # steps since the last transmission: tau = k h exactly
    t0 = np.zeros(N)  # time of the last transmission (or 0)
    n = np.zeros(N, int)
    first = np.full((N, keep), np.inf)
    active = np.ones(N, bool)

    def phi(Y):
        return np.einsum("ni,ij,nj->n", Y, Q, Y)

    while active.any():
        idx = np.nonzero(active)[0]
        Y = Z[idx] @ Phi.T
        k1 = k[idx] + 1
        p1 = phi(Y)
        at_T = k1 == sub
        cross = (k1 > sub) & (p1 >= 0)
        fire_T = at_T & (p1 >= 0)
        tev = np.full(idx.size, np.inf)
        zev = Y.copy()
        tev[fire_T] = t0[idx[fire_T]] + T
        if cross.any():
            ci = np.nonzero(cross)[0]
            lo = Z[idx[ci]]
            slo = (k1[ci] - 1) * h
            for j, M in enumerate(table):
                mid = lo @ M.T
                up = phi(mid) < 0
                lo[up] = mid[up]
                slo[up] += h / 2.0 ** (j + 1)
            zev[ci] = lo @ table[-1].T
            tev[ci] = t0[idx[ci]] + slo + h / 2.0**levels
        ev = np.isfinite(tev)
        inside = ev & (tev <= horizon)
        for i in np.nonzero(inside)[0]:
            g = idx[i]
            if n[g] < keep:
                first[g, n[g]] = tev[i]
            n[g] += 1
        zj = zev.copy()
        zj[:, nx:] = 0.0
        zj /= np.linalg.norm(zj, axis=1, keepdims=True)
        newZ = np.where(ev[:, None], zj, Y)
        Z[idx] = newZ
        t0[idx] = np.where(ev, tev, t0[idx])
        k[idx] = np.where(ev, 0, k1)
        tnow = np.where(ev, tev, t0[idx] + k1 * h)
        active[idx] = ~((ev & ~inside) | (tnow >= horizon))
    return n, first


def scipy_events(design, z0, horizon=20.0, keep=50, rtol=1e-9, atol=1e-12):
    F, Q, nx = forms(design)
    T = design.T
    Z0 = np.atleast_2d(np.array(z0, float))
    N = Z0.shape[0]
    n = np.zeros(N, int)
    first = np.full((N, keep), np.inf)

    def rhs(_, z):
        return F @ z

    def ev(_, z):
        return z @ Q @ z / (design.gamma**2 * (z @ z))

    ev.terminal = True
    ev.direction = 1
    for i in range(N):
        z = Z0[i].copy()
        t = 0.0
        while t < horizon:
            s = scipy.integrate.solve_ivp(rhs, (0, T), z, method="RK45", rtol=rtol, atol=atol)
            z = s.y[:, -1]
            tau = T
            if z @ Q @ z < 0:
                s = scipy.integrate.solve_ivp(
                    rhs, (T, horizon - t + T), z, method="RK45", rtol=rtol, atol=atol, events=ev
                )
                if not s.t_events[0].size:
                    break
                tau = float(s.t_events[0][0])
                z = s.y_events[0][0]
            t += tau
            if t > horizon:
                break
            if n[i] < keep:
                first[i, n[i]] = t
            n[i] += 1
            z = z.copy()
            z[nx:] = 0.0
            z /= np.linalg.norm(z)
    return n, first


def diffrax_events(design, z0, horizon=20.0, keep=50, rtol=1e-9, atol=1e-12, max_events=4000):
    import diffrax  # optional
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from ..sim import jaxconf

    jaxconf.configure()  # float64 before the first array

    F, Q, nx = forms(design)
    T = float(design.T)
    Fj, Qj = jnp.asarray(F), jnp.asarray(Q)
    mu = float(design.gamma**2)
    term = diffrax.ODETerm(lambda t, y, args: Fj @ y)
    solver = diffrax.Tsit5()
    ctrl = diffrax.PIDController(rtol=rtol, atol=atol)

    def cond_fn(t, y, args, **kw):
        return (y @ Qj @ y) / (mu * (y @ y))

    event = diffrax.Event(cond_fn, root_finder=optx.Newton(rtol=1e-12, atol=1e-12))

    def one(z0):
        def body(c):
            z, t, n, buf = c
            s1 = diffrax.diffeqsolve(
                term, solver, 0.0, T, None, z, stepsize_controller=ctrl, max_steps=100_000, throw=False
            )
            zT = s1.ys[-1]
            s2 = diffrax.diffeqsolve(
                term,
                solver,
                T,
                T + horizon,
                None,
                zT,
                stepsize_controller=ctrl,
                event=event,
                max_steps=100_000,
                saveat=diffrax.SaveAt(t1=True),
                throw=False,
            )
            fire_T = zT @ Qj @ zT >= 0
            tau = jnp.where(fire_T, T, s2.ts[-1])
            zev = jnp.where(fire_T, zT, s2.ys[-1])
            t1 = t + tau
            ok = t1 <= horizon
            buf = jnp.where((jnp.arange(keep) == n) & ok, t1, buf)
            zj = zev.at[nx:].set(0.0)
            zj = zj / jnp.linalg.norm(zj)
            return zj, t1, n + ok, buf

        def cond(c):
            return (c[1] < horizon) & (c[2] < max_events)

        init = (z0, 0.0, 0, jnp.full((keep,), jnp.inf))
        z, t, n, buf = jax.lax.while_loop(cond, body, init)
        return n, buf

    import equinox as eqx

    f = eqx.filter_jit(jax.vmap(one))
    n, buf = f(jnp.asarray(np.atleast_2d(z0)))
    return np.asarray(n), np.asarray(buf)
