"""An independent reference for a disturbance and measurement noise (not used by jaxetc itself).

The loop is written afresh in its own coordinates, `s = (xp, xc, y_hat, u_hat, w, v)`: the plant
`xp' = Ap xp + Bp u_hat + E w`, the controller `xc' = Ac xc + Bc y_hat`, the held values, `w` and `v` constant
between their boundaries (`j hold`), where they take the values `w_of(j)`, `v_of(j)`. Rule (14) reads the measured
output `ym = Cp xp + v`: `phi = gamma^2 (|y_hat - ym|^2 + |u_hat - Cc xc|^2) - eps1 |ym|^2`; a transmission sets
`y_hat = ym`, `u_hat = Cc xc`. No transmission within `T` of the last (and of t = 0); after it, at the first instant
where `phi >= 0` (at once when it holds at the start of a segment). Exact flow by `scipy.linalg.expm` from each
segment's start, a scan of step `scan` and `brentq`.
"""

import math

import numpy as np
import scipy.linalg
import scipy.optimize


def _flow_matrix(design, E, omega):
    """The flow of `s = (xp, xc, y_hat, u_hat, w, v, o)`, `o` an oscillator `(sin, cos)` of `omega` rad/s per
    component of w, added to it."""
    P, K = design.plant, design.controller
    n, m, p = P.n, P.nu, P.ny
    nc = K.A.shape[0]
    nw = E.shape[1]
    sizes = [n, nc, p, m, nw, p, 2 * nw]
    off = np.cumsum([0] + sizes)
    F = np.zeros((off[-1], off[-1]))
    xp, xc, yh, uh, w, _v, o = (slice(off[i], off[i + 1]) for i in range(7))
    F[xp, xp] = P.A
    F[xp, uh] = P.B
    F[xp, w] = E
    F[xp, o] = np.kron(E, [[1.0, 0.0]])  # w + sin
    F[xc, xc] = K.A
    F[xc, yh] = K.B
    F[o, o] = np.kron(np.eye(nw), [[0.0, omega], [-omega, 0.0]])
    return F, off


def _start(design, E, z0, w_of, v_of, omega):
    """The flow, the slices of `s = (xp, xc, y_hat, u_hat, w, v, o)`, the state at t = 0 from `z0 = (xp, xc, e_y,
    e_u)` (`e` the true error) with the held values of interval 0, rule (14)'s `phi` on the measured output, and
    `v_of` (zero without noise)."""
    P, K = design.plant, design.controller
    F, off = _flow_matrix(design, E, omega)
    n, nc, p = P.n, K.A.shape[0], P.ny
    xp, xc, yh, uh, w, v, o = (slice(off[i], off[i + 1]) for i in range(7))
    g2, eps1 = design.gamma**2, design.eps1
    v_of = v_of or (lambda j: np.zeros(p))
    s = np.zeros(off[-1])
    z0 = np.asarray(z0, float)
    s[xp], s[xc] = z0[:n], z0[n : n + nc]
    s[yh] = z0[n + nc : n + nc + p] + P.C @ s[xp]
    s[uh] = z0[n + nc + p :] + K.C @ s[xc]
    s[w], s[v] = w_of(0), v_of(0)

    def phi(q):
        ym = P.C @ q[xp] + q[v]
        return g2 * (np.sum((q[yh] - ym) ** 2) + np.sum((q[uh] - K.C @ q[xc]) ** 2)) - eps1 * np.sum(ym**2)

    return F, (xp, xc, yh, uh, w, v, o), s, phi, v_of


def reference_env_events(
    design, z0, E, w_of, hold_w, v_of=None, hold_v=math.inf, n_events=40, horizon=2.0, scan=None, sine=None, delay=0.0
):
    """Rule (14)'s transmission times with a held disturbance `w_of(j)` (on `[j hold_w, (j + 1) hold_w)`) and a held
    noise `v_of(j)`; `z0 = (xp, xc, e_y, e_u)` with `e` the true error `y_hat - y` at t = 0. `sine = (amp, freq,
    phase)` adds `amp sin(2 pi freq t + phase)` to every component of w. `delay = d > 0`: the held values take the
    values sampled at a transmission `t_k` (`ym(t_k)`, `Cc xc(t_k)`) at `t_k + d`, within the dwell time."""
    P, K = design.plant, design.controller
    amp, freq, ph = sine or (0.0, 0.0, 0.0)
    F, (xp, xc, yh, uh, w, v, o), s, phi, v_of = _start(design, E, z0, w_of, v_of, 2 * math.pi * freq)
    T = design.T
    scan = scan or T / 64
    jw = jv = 0
    s[o] = np.tile([amp * math.sin(ph), amp * math.cos(ph)], E.shape[1])

    def flow(q, r):
        return scipy.linalg.expm(F * r) @ q

    t, tk, events, pend = 0.0, 0.0, [], None
    while t < horizon and len(events) < n_events:
        nb = min((jw + 1) * hold_w, (jv + 1) * hold_v)
        if pend is not None and pend[0] <= min(nb, horizon):  # the delayed update, before any check (d < T)
            s = flow(s, pend[0] - t)
            t = pend[0]
            s[yh], s[uh] = pend[1], pend[2]
            pend = None
            continue
        end = min(nb, horizon)
        start = max(t, tk + T)
        te = None
        if start <= end:
            q0 = flow(s, start - t)
            if phi(q0) >= 0:
                te = start
            else:
                a = start
                while a < end:
                    b = min(a + scan, end)
                    if phi(flow(s, b - t)) >= 0:
                        te = scipy.optimize.brentq(
                            lambda r: phi(flow(s, r - t)),  # noqa: B023 (called within the iteration)
                            a,
                            b,
                            xtol=1e-14,
                            rtol=4 * np.finfo(float).eps,
                        )
                        break
                    a = b
        if te is not None and te <= horizon:
            s = flow(s, te - t)
            if delay > 0:
                pend = (te + delay, P.C @ s[xp] + s[v], K.C @ s[xc])
            else:
                s[yh] = P.C @ s[xp] + s[v]
                s[uh] = K.C @ s[xc]
            t = tk = te
            events.append(te)
            continue
        s = flow(s, end - t)
        t = end
        if t >= horizon:
            break
        if t >= (jw + 1) * hold_w:
            jw += 1
            s[w] = w_of(jw)
        if t >= (jv + 1) * hold_v:
            jv += 1
            s[v] = v_of(jv)
    return np.array(events)


def reference_env_sampled(
    design, z0, E, w_of, hold_w, v_of=None, hold_v=math.inf, period=0.01, always=False, horizon=1.0, delay=0.0
):
    """A sampled rule's transmission times under a held disturbance and noise: at each `k period` (k >= 1, formed as
    the product `k * period`) within the horizon, after the held values that change at that instant have changed
    (right-continuous signals), a transmission when rule (14)'s `phi >= 0` (PETC) or always (`always`: periodic).
    Exact flow by `scipy.linalg.expm` between the instants where something changes, in time order. `delay = d`: the
    held values take the sampled values at `k period + d` (d below the period)."""
    P, K = design.plant, design.controller
    F, (xp, xc, yh, uh, w, v, _o), s, phi, v_of = _start(design, E, z0, w_of, v_of, 0.0)
    jw = jv = 0

    t, k, events, pend = 0.0, 1, [], None
    while True:
        ts = k * period
        nxt = min(ts, (jw + 1) * hold_w, (jv + 1) * hold_v, math.inf if pend is None else pend[0])
        if nxt > horizon:
            break
        s = scipy.linalg.expm(F * (nxt - t)) @ s
        t = nxt
        if pend is not None and t >= pend[0]:
            s[yh], s[uh] = pend[1], pend[2]
            pend = None
        if t >= (jw + 1) * hold_w:
            jw += 1
            s[w] = w_of(jw)
        if t >= (jv + 1) * hold_v:
            jv += 1
            s[v] = v_of(jv)
        if t >= ts:
            if always or phi(s) >= 0:
                if delay > 0:
                    pend = (ts + delay, P.C @ s[xp] + s[v], K.C @ s[xc])
                else:
                    s[yh] = P.C @ s[xp] + s[v]
                    s[uh] = K.C @ s[xc]
                events.append(ts)
            k += 1
    return np.array(events)


def reference_continuous_cost(
    design, E, x0, w_of, hold_w, horizon, v_of=None, hold_v=None, Q=None, R=0.0, sine=None, gl=12
):
    """The cost `int_0^H (xp' Q xp + u' R u) dt` of the same controller with continuous feedback (`y_hat = Cp xp + v`,
    `u = Cc xc` at all times), in the state `q = (xp, xc, w, v, o)` with `w`, `v` held on their grids (`j hold`; none
    where `hold_w` is None) and `o` an oscillator `(sin, cos)` per component of w for `sine = (amp, freq, phase)`
    (added to w), from `x0 = (xp, xc)`: each segment between boundaries, at most `1 / |F|` long, flows by
    `scipy.linalg.expm` from its start, and its cost is a `gl`-point Gauss-Legendre quadrature of the integrand at
    states `expm(F r) q` (the integrand is analytic and a segment short against its time scale: the quadrature's
    error is below the rounding). Returns the cost and the number of segments."""
    P, K = design.plant, design.controller
    n, nc, p = P.n, K.A.shape[0], P.ny
    nw = E.shape[1]
    off = np.cumsum([0, n, nc, nw, p, 2 * nw])
    xp, xc, w, v, o = (slice(off[i], off[i + 1]) for i in range(5))
    nq = off[-1]
    amp, freq, phase = sine or (0.0, 0.0, 0.0)
    om = 2.0 * math.pi * freq
    F = np.zeros((nq, nq))
    F[xp, xp] = P.A
    F[xp, xc] = P.B @ K.C
    F[xp, w] = E
    F[xp, o] = np.kron(E, [[1.0, 0.0]])
    F[xc, xp] = K.B @ P.C
    F[xc, xc] = K.A
    F[xc, v] = K.B
    F[o, o] = np.kron(np.eye(nw), [[0.0, om], [-om, 0.0]])
    Q = np.eye(n) if Q is None else np.asarray(Q, float)
    R = np.asarray(R, float) * np.eye(P.nu)
    v_of = v_of or (lambda j: np.zeros(p))
    grids = [(hw, sl, of) for hw, sl, of in ((hold_w, w, w_of), (hold_v, v, v_of)) if hw is not None]
    marks = sorted({(j + 1) * hw for hw, _, _ in grids for j in range(int(math.ceil(horizon / hw)) + 1)})
    times = [0.0] + [b for b in marks if b < horizon] + [horizon]
    q = np.zeros(nq)
    q[: n + nc] = x0
    if hold_w is not None:
        q[w] = w_of(0)
    q[v] = v_of(0)
    q[o] = np.tile([amp * math.sin(phase), amp * math.cos(phase)], nw)
    longest = 1.0 / np.linalg.norm(F, 2)
    nodes, weights = np.polynomial.legendre.leggauss(gl)
    cost, segments = 0.0, 0
    for a, b in zip(times[:-1], times[1:]):
        k = max(1, math.ceil((b - a) / longest))
        segments += k
        s = (b - a) / k
        for _ in range(k):
            for x_, wt in zip(nodes, weights):
                qr = scipy.linalg.expm(F * (0.5 * s * (x_ + 1.0))) @ q
                u = K.C @ qr[xc]
                cost += 0.5 * s * wt * (qr[xp] @ Q @ qr[xp] + u @ R @ u)
            q = scipy.linalg.expm(F * s) @ q
        for hw, sl, of in grids:  # the held values of the interval that starts at b
            j = int(round(b / hw))
            if abs(j * hw - b) <= 1e-12 * b and j * hw < horizon:
                q[sl] = of(j)
    return cost, segments
