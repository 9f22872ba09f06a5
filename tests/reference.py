"""An independent, slow reference simulator in NumPy/SciPy (not used by jaxetc itself).

Exact flow with `scipy.linalg.expm` evaluated afresh at every time asked for, a fine scan for the
first sign change of the trigger function after the dwell time, and `scipy.optimize.brentq` for the
crossing. Rule (14) with jump priority: at tau = T a transmission if phi >= 0, else at the first
crossing after T.
"""

import numpy as np
import scipy.linalg
import scipy.optimize

from jaxetc._model import closed_loop


def reference_events(design, z0, n_events=50, horizon=20.0, scan=None, xtol=1e-14):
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
            tau = scipy.optimize.brentq(lambda s: phi(flow(z, s)), a, b, xtol=xtol, rtol=4 * np.finfo(float).eps)
        t += tau
        if t > horizon:
            break
        events.append(t)
        z = flow(z, tau)
        z[nx:] = 0.0
        z = z / np.linalg.norm(z)
    return np.array(events)
