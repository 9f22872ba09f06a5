"""JAX hybrid simulator of the closed loop (5)-(6) under the triggering rule (14) and the schemes
the paper compares with. Never imports cvxpy.

The state of a lane is `z = (x, e)` with its clock; the flow is linear, `z' = F z`,
`F = [[A1, B1], [A2, B2]]`, and is propagated EXACTLY from step to step with matrix exponentials
computed once on the host (`scipy.linalg.expm`, float64), never with an ODE integrator.

Rule (14) (`kind="continuous"`), jump priority on the boundary: no transmission while `tau < T`; at
`tau = T` a transmission at once if `phi = gamma^2 |e|^2 - eps1 |y|^2 >= 0`; otherwise at the first
instant after `T` where `phi >= 0`. After a transmission a lane makes one iteration that applies
`exp(F T)` (so `tau = T` is always on a step) and checks the step `[T, T + h]` with `exp(F (T+h))`;
later iterations check steps `[tau, tau + h]` with `exp(F h)`.

Inside a step, between transmissions, `e(s) = e + G (x(s) - x)` and `x(s) = x + d(s)` with the exact
series `d(s) = sum_k s^k M^(k-1) [A1 B1] z / k!`, `M = diag(Ap, Ac)`; `K` terms with
`(|M| h)^K/(K+1)! <= 1e-15` (`|M| h <= 1` is enforced). Event localisation in a step where
`phi(0) < 0 <= phi(h)`: the root of the cubic Hermite interpolant of `phi` (from `phi, phi'` at both
ends) starts `NEWTON` safeguarded Newton steps on the series (bracket kept, bisection when Newton
leaves it). The estimated error `step^2 / h` must be below 1e-12 s; lanes where it is not go to the
slow path, which iterates to that tolerance (`loc_err` reports the estimate per lane; tests compare
with an independent SciPy reference to 1e-8 s over whole trajectories).

A crossing that goes up and back down inside a step: with `H` the cubic Hermite interpolant,
`|phi - H| <= h^4/384 sup|phi^(4)|`, and `sup|phi^(4)|` is bounded per lane from the norms of the
series' coefficients (`hump_bound`). Where `max H + bound < 0`, `phi < 0` on the whole step; where
the Hermite interpolant of `phi'` (from `phi'`, `phi''` at both ends) minus its own error bound
(from the fifth derivative) keeps one sign, `phi` is monotone on the step and its maximum is at an
end, so again `phi < 0` on all of it. In both cases no crossing can be missed. Elsewhere the step
goes to the slow path: it is scanned at `N_SUB`
sub-points with the series and the first sub-interval whose right end has `phi >= 0` is refined. Only
an excursion that starts and ends between two sub-points of such a step could still be missed; the
number of scanned steps in which no crossing was found is reported (`unresolved_scans`).

Lanes run in lockstep, each with its own clock. The slow path runs on lanes compacted into a buffer of
`capacity` lanes; a lane beyond it waits one iteration (its state unchanged, no event lost or moved).

The trigger and the flow are homogeneous of degree 2 and 1: at each transmission the state is
renormalised to `|z| = 1`, which changes no event time and keeps numbers in range for any horizon
(not for `decentralized`, whose absolute thresholds are not homogeneous).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

if "jax" not in sys.modules and not os.environ.get("JAXETC_NO_HOST_DEVICES"):
    # one XLA host device per core so that Monte Carlo batches are sharded over both cores
    _flag = "--xla_force_host_platform_device_count"
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {_flag}={os.cpu_count() or 1}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

jax.config.update("jax_enable_x64", True)

from ._document import Design, load_design  # noqa: E402
from ._errors import InputError  # noqa: E402
from ._model import closed_loop, positive_number  # noqa: E402

__all__ = ["HybridSystem", "simulate", "SimulationResult", "STATUS", "MODES"]

MODES = ("continuous", "periodic", "petc", "decentralized")
# status codes, one per lane
STATUS = {0: "ok", 1: "non-finite state", 2: "maximum number of steps reached; increase max_steps",
          3: "event buffer full; increase max_events (statistics are still complete)"}
N_SUB = 8  # sub-points of the scan of a step where a crossing cannot be excluded
NEWTON = 2  # safeguarded Newton iterations with the exact series after the Hermite start (fast path)
REFINE_MAX = 80  # iterations of the slow path's safeguarded Newton/bisection, until |step| <= tol
# terms of the series of the flow inside a step: the smallest of these whose truncation bound
# (|M| h)^K / (K+1)! is below 1e-15 (a static shape: few values, few compilations); |M| h <= 1
TAYLOR_CHOICES = (4, 6, 8, 10, 12, 14, 16, 18)


def _expm(M):
    return scipy.linalg.expm(M)


@dataclasses.dataclass(frozen=True, eq=False)
class HybridSystem:
    """Everything the JAX engine needs, computed once on the host (NumPy, float64).

    Static (shape-defining, compiled into the kernel): `nz`, `kind`, `taylor`.
    Traced (a sweep over designs of one size does not recompile): every matrix and threshold.
    """

    kind: str
    nx: int
    ny: int
    nu: int
    T: float
    h: float
    params: dict  # name -> np.ndarray, the traced inputs of the kernel
    homogeneous: bool
    taylor: int = 14
    design: Design | None = None

    @property
    def nz(self) -> int:
        return self.nx + self.ny + self.nu

    @classmethod
    def from_design(cls, design, mode: str | None = None, h: float | None = None, sigma=None, eps=None,
                    T: float | None = None) -> "HybridSystem":
        """Build the simulator's matrices for a design.

        - `mode`: `continuous` (rule (14)), `periodic` (transmit every `h`), `petc` (rule (14)'s
          condition `phi >= 0` checked only at multiples of `h`), `decentralized` (Donkers & Heemels
          2012: node `y` transmits when `|e_y|^2 > sigma_y |y|^2 + eps_y`, node `u` likewise with
          `u`, each resetting its own part of `e`). Default: the design's `trigger.kind`, else continuous.
        - `h`: the step (continuous, decentralized) or the period (periodic, petc). Default for
          continuous: `min(1.5 T, 0.15 / lambda)`, `lambda` the largest modulus of the eigenvalues of
          `A1` and of the open-loop `diag(Ap, Ac)` (the flow's fastest time scale), and at most
          `1 / |diag(Ap, Ac)|`; decentralized: `min(0.05 / lambda, 1 / |diag(Ap, Ac)|)`; periodic: `T`.
        """
        design = load_design(design)
        tr = design.trigger_extra
        kind = mode or tr.get("kind", "continuous")
        if kind not in MODES:
            raise InputError(f"mode: expected one of {', '.join(MODES)}, got {kind!r}")
        cl = closed_loop(design.plant, design.controller)
        nx, ny, nu = cl.A1.shape[0], cl.ny, cl.nu
        ne = ny + nu
        F = cl.flow_matrix
        nz = nx + ne
        Tdw = float(design.T if T is None else T)
        if h is None:
            h = tr.get("h")
        user_h = h is not None
        lam = max(np.max(np.abs(np.linalg.eigvals(cl.A1))),
                  np.max(np.abs(np.linalg.eigvals(np.block([[design.plant.A, np.zeros((nx // 2, nx // 2))],
                                                             [np.zeros((nx // 2, nx // 2)), design.controller.A]])))),
                  1e-12)
        if kind == "continuous":
            if not (math.isfinite(Tdw) and Tdw > 0):
                raise InputError(f"trigger.T: expected a positive dwell time for the rule (14), got {Tdw}")
            if h is None:
                h = min(1.5 * Tdw, 0.15 / lam)
        elif kind in ("periodic", "petc"):
            if h is None:
                if kind == "periodic" and Tdw > 0:
                    h = Tdw
                else:
                    raise InputError(f"--h: mode {kind} needs a sampling period h (none in the design's trigger)")
        else:  # decentralized
            if h is None:
                h = 0.05 / lam
        h = float(h)
        if not (math.isfinite(h) and h > 0):
            raise InputError(f"--h: expected a positive step/period, got {h}")
        # quadratic forms
        Q = np.zeros((nz, nz))
        Cb = cl.Cbar
        Qs, offsets = [], []
        if kind in ("continuous", "petc"):
            Q[:nx, :nx] = -design.eps1 * Cb.T @ Cb
            Q[nx:, nx:] = design.gamma**2 * np.eye(ne)
            Qs.append(Q)
            offsets.append(0.0)
        elif kind == "decentralized":
            sig = tr.get("sigma", 1e-3) if sigma is None else sigma
            ep = tr.get("eps", 1e-3) if eps is None else eps
            sig = _pair(sig, "--sigma")
            ep = _pair(ep, "--eps")
            Cu = np.hstack([np.zeros((nu, nx // 2)), design.controller.C])
            Qy = np.zeros((nz, nz))
            Qy[nx:nx + ny, nx:nx + ny] = np.eye(ny)
            Qy[:nx, :nx] = -sig[0] * Cb.T @ Cb
            Qu = np.zeros((nz, nz))
            Qu[nx + ny:, nx + ny:] = np.eye(nu)
            Qu[:nx, :nx] = -sig[1] * Cu.T @ Cu
            Qs += [Qy, Qu]
            offsets += [ep[0], ep[1]]
        else:
            Qs.append(Q)
            offsets.append(0.0)
        homogeneous = kind != "decentralized"
        # the series of the flow inside a step, d(s) = sum_k s^k M^(k-1) [A1 B1] z / k!, needs |M| h <= 1
        G = np.zeros((ne, nx))
        G[:ny, : nx // 2] = -design.plant.C
        G[ny:, nx // 2:] = -design.controller.C
        M = cl.A1 + cl.B1 @ G  # = diag(Ap, Ac): x flows open-loop between transmissions
        Mn = float(np.linalg.norm(M, 2))
        if kind in ("continuous", "decentralized") and Mn * h > 1.0:
            if user_h:
                raise InputError(f"--h: a step of {h:g} s is too long for the flow's time scale (at most {1.0 / Mn:.4g} s)")
            h = 1.0 / Mn
        AB = np.hstack([cl.A1, cl.B1])
        Wt = []
        Mk = np.eye(nx)
        taylor = next((k for k in TAYLOR_CHOICES if (Mn * h) ** k / math.factorial(k + 1) <= 1e-15), TAYLOR_CHOICES[-1])
        for k in range(1, taylor + 1):
            Wt.append((Mk @ AB).T / math.factorial(k))
            Mk = M @ Mk
        Dcoef = np.zeros((taylor, 6))
        for k in range(1, taylor + 1):
            for i in range(6):
                if k >= i:
                    Dcoef[k - 1, i] = math.factorial(k) / math.factorial(k - i) * h ** (k - i)
        R = np.vstack([np.eye(nx), G])
        Phi_h = _expm(F * h)
        params = {
            "Phi_h": Phi_h,
            "Phi3": np.vstack([_expm(F * Tdw), _expm(F * (Tdw + h)), Phi_h])
            if kind == "continuous" else np.vstack([np.eye(nz), Phi_h, Phi_h]),
            "Q": np.stack(Qs),
            "QQ1": np.vstack(Qs + [q @ F + F.T @ q for q in Qs] + [F.T @ (q @ F + F.T @ q) + (q @ F + F.T @ q) @ F for q in Qs]),
            "off": np.asarray(offsets, float),
            "h": np.float64(h),
            "T": np.float64(Tdw if kind == "continuous" else 0.0),
            "Wt": np.hstack(Wt).T.copy(),
            "R": R,
            "DcoefT": Dcoef.T.copy(),
            "Ksum": np.kron(np.eye(taylor), np.ones((1, nx))),
            "rn": np.float64(np.linalg.norm(R, 2)),
            "qn": np.asarray([np.linalg.norm(q, 2) for q in Qs]),
        }
        return cls(kind=kind, nx=nx, ny=ny, nu=nu, T=Tdw, h=h, params=params, taylor=taylor,
                   homogeneous=homogeneous, design=design)

    def reset_mask(self) -> np.ndarray:
        """Rows: nodes; columns: which components of z a node's transmission sets to zero."""
        nz, nx, ny = self.nz, self.nx, self.ny
        if self.kind == "decentralized":
            m = np.zeros((2, nz))
            m[0, nx:nx + ny] = 1
            m[1, nx + ny:] = 1
            return m
        m = np.zeros((1, nz))
        m[0, nx:] = 1
        return m


def _pair(v, what):
    if isinstance(v, (int, float)):
        v = [v, v]
    try:
        v = [float(x) for x in v]
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected one number or two (y node, u node), got {v!r}") from None
    if len(v) == 1:
        v = v * 2
    if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
        raise InputError(f"{what}: expected one or two numbers >= 0, got {v!r}")
    return v


# ----------------------------------------------------------------------------------------------
# the kernel


@dataclasses.dataclass(frozen=True)
class _Cfg:
    kind: str
    nz: int
    nx: int
    n_nodes: int
    taylor: int
    homogeneous: bool
    capacity: int
    max_events: int  # 0: no buffer
    histogram: bool  # pool all inter-transmission times into a log-binned histogram (a scatter per step)
    dtype: str


HIST_LO, HIST_HI, HIST_PER_DECADE = -8.0, 3.0, 20
HIST_BINS = int((HIST_HI - HIST_LO) * HIST_PER_DECADE)


def hist_edges() -> np.ndarray:
    return 10.0 ** np.linspace(HIST_LO, HIST_HI, HIST_BINS + 1)


def _make_kernel(cfg: _Cfg):
    """The lockstep kernel. Layout: states are stored lane-minor, `z` of shape (nz, N), so that every
    operation vectorises over the lanes (XLA on CPU vectorises the minor dimension)."""
    dt = jnp.dtype(cfg.dtype)
    kind = cfg.kind
    nz, nx = cfg.nz, cfg.nx
    cap = cfg.capacity
    K = cfg.max_events
    Kt = cfg.taylor

    def kernel(p, z0, valid, horizon, max_steps):
        N = z0.shape[0]
        Q = p["Q"]  # (nn, nz, nz)
        nn = Q.shape[0]
        QQ = p["QQ1"]  # (3 nn nz, nz): the forms of phi_k, phi_k' and phi_k'' stacked
        off = p["off"][:, None]  # (nn, 1)
        h = p["h"]
        T = p["T"]
        R = p["R"]  # (nz, nx): z(s) = z(0) + R d(s), d the increment of x
        keep = 1.0 - p["reset"]  # (nn, nz)
        # convergence of the localisation: 1e-12 s in float64 (the contract is 1e-10 s)
        tol = jnp.maximum(jnp.asarray(1e-12, dt), 64 * jnp.finfo(dt).eps * h)

        def forms(z):
            """phi_k, phi_k' and phi_k'' at states z (nz, M) -> three arrays (nn, M)."""
            y = (QQ @ z).reshape(3, nn, nz, z.shape[-1])
            v = jnp.sum(y * z[None, None], axis=2)
            return v[0] - off, v[1], v[2]

        def phi_only(z):
            y = (QQ[: nn * nz] @ z).reshape(nn, nz, z.shape[-1])
            return jnp.sum(y * z[None], axis=1) - off

        def d_eval(c, sv):
            """d(s), d'(s) for times sv (nn, M); c (K, nx, M) -> (nn, nx, M) each. Horner."""
            s3 = sv[:, None, :]
            d = jnp.zeros((sv.shape[0], nx, sv.shape[1]), dt)
            dd = jnp.zeros_like(d)
            for k in range(Kt, 0, -1):
                ck = c[k - 1][None]
                d = d * s3 + ck
                dd = dd * s3 + k * ck
            return d * s3, dd

        def node_forms(zs, zds):
            """phi_k(zs_k) and phi_k'(zs_k) = 2 zs_k' Q_k zs'_k for per-node states (nn, nz, M)."""
            Qz = jnp.einsum("kij,kjm->kim", Q, zs)
            return jnp.sum(Qz * zs, axis=1) - off, 2.0 * jnp.sum(Qz * zds, axis=1)

        def lift(za, d):
            """z(s) = za + R d for per-node increments d (nn, nx, M)."""
            return za[None] + jnp.einsum("ij,kjm->kim", R, d)

        def hermite_start(lo, hi, plo, dlo, phi_, dhi):
            """Root of the cubic Hermite interpolant of phi on [lo, hi] (3 scalar Newton steps)."""
            w = hi - lo
            m0, m1 = dlo * w, dhi * w
            sig = jnp.clip(plo / jnp.where(plo - phi_ != 0, plo - phi_, 1.0), 0.0, 1.0)
            for _ in range(3):
                H = (2 * sig**3 - 3 * sig**2 + 1) * plo + (sig**3 - 2 * sig**2 + sig) * m0 \
                    + (-2 * sig**3 + 3 * sig**2) * phi_ + (sig**3 - sig**2) * m1
                dH = (6 * sig**2 - 6 * sig) * plo + (3 * sig**2 - 4 * sig + 1) * m0 \
                    + (6 * sig - 6 * sig**2) * phi_ + (3 * sig**2 - 2 * sig) * m1
                nxt = sig - H / jnp.where(dH > 0, dH, 1.0)
                sig = jnp.where((dH > 0) & (nxt >= 0) & (nxt <= 1), nxt, sig)
            return lo + sig * w

        def newton_step(za, c, sv, a, b):
            """One safeguarded Newton step with the exact series; returns the new iterate, the
            updated bracket, |step| (or the bracket width after a bisection) and the state at the
            new iterate (first-order from the evaluation point: error O(step^2))."""
            d, dd = d_eval(c, sv)
            zds = jnp.einsum("ij,kjm->kim", R, dd)
            zs = lift(za, d)
            ph, dph = node_forms(zs, zds)
            a = jnp.where(ph < 0, jnp.maximum(a, sv), a)
            b = jnp.where(ph >= 0, jnp.minimum(b, sv), b)
            nxt = sv - ph / jnp.where(dph > 0, dph, 1.0)
            ok = (dph > 0) & (nxt >= a) & (nxt <= b)
            nxt = jnp.where(ok, nxt, 0.5 * (a + b))
            # Newton's error after this step is about |phi''/(2 phi')| step^2, and |phi''/phi'| is of
            # the order of the inverse of the interval's time scale, at most 1/h here: estimate step^2/h
            err = jnp.where(ok, (nxt - sv) ** 2 / h, b - a)
            zn = zs + zds * (nxt - sv)[:, None, :]
            return nxt, a, b, err, zn

        def newton(za, c, lo, hi, plo, dlo, phi_, dhi, iters):
            sv = hermite_start(lo, hi, plo, dlo, phi_, dhi)
            a, b = lo, hi
            for _ in range(iters):
                sv, a, b, err, zn = newton_step(za, c, sv, a, b)
            return sv, a, b, err, zn

        def hump_bound(c, nrm_za):
            """Bounds over the step, per node and lane, from the norms of the series' coefficients:
            h^4/384 sup|phi_k^(4)| and h^4/384 sup|phi_k^(5)| (the errors of the cubic Hermite
            interpolants of phi_k and of phi_k')."""
            nk = jnp.sqrt(p["Ksum"] @ (c * c).reshape(Kt * nx, c.shape[-1]))  # (K, M): |c_k|
            D = p["DcoefT"] @ nk  # (6, M): bounds on |d^(i)(s)|, s in [0, h], i = 0..5
            rn = p["rn"]
            zs = nrm_za + rn * D[0]
            b4 = 2 * zs * rn * D[4] + 8 * rn**2 * D[1] * D[3] + 6 * rn**2 * D[2] ** 2
            b5 = 2 * zs * rn * D[5] + 10 * rn**2 * D[1] * D[4] + 20 * rn**2 * D[2] * D[3]
            w = (h**4 / 384.0) * p["qn"][:, None]
            return w * b4[None, :], w * b5[None, :]

        def hermite_max(p0, d0, p1, d1):
            """Max over [0, h] of the cubic Hermite interpolant (endpoints and critical points)."""
            m0, m1 = d0 * h, d1 * h
            A = 6 * p0 + 3 * m0 - 6 * p1 + 3 * m1
            B = -6 * p0 - 4 * m0 + 6 * p1 - 2 * m1
            C = m0
            best = jnp.maximum(p0, p1)
            disc = B * B - 4 * A * C
            sq = jnp.sqrt(jnp.maximum(disc, 0.0))
            lin = jnp.abs(A) <= 1e-14 * (jnp.abs(B) + jnp.abs(C))
            safeA = jnp.where(A != 0, 2 * A, 1.0)
            for r in (jnp.where(lin, -C / jnp.where(B != 0, B, 1.0), (-B + sq) / safeA),
                      jnp.where(lin, -1.0, (-B - sq) / safeA)):
                okr = (disc >= 0) & (r > 0) & (r < 1)
                Hr = (2 * r**3 - 3 * r**2 + 1) * p0 + (r**3 - 2 * r**2 + r) * m0 \
                    + (-2 * r**3 + 3 * r**2) * p1 + (r**3 - r**2) * m1
                best = jnp.where(okr, jnp.maximum(best, Hr), best)
            return best

        zeros = jnp.zeros((N,), dt)
        state = dict(
            z=z0.astype(dt).T,
            t=zeros,
            k=jnp.zeros((N,), jnp.int64),  # step counter (periodic, petc: t = k h exactly)
            dwell=jnp.full((N,), kind == "continuous"),
            n_ev=jnp.zeros((N,), jnp.int64),
            t_first=jnp.full((N,), jnp.inf, dt),
            t_last=jnp.full((N,), jnp.nan, dt),
            iet_min=jnp.full((N,), jnp.inf, dt),
            iet_max=jnp.zeros((N,), dt),
            unresolved=jnp.zeros((N,), jnp.int64),
            loc_err=jnp.zeros((N,), dt),
            status=jnp.zeros((N,), jnp.int32),
            done=~valid,
            hist=jnp.zeros((HIST_BINS,), jnp.int64),
            it=jnp.asarray(0, jnp.int64),
        )
        if K:
            state["buf"] = jnp.full((N, K), jnp.inf, dt)

        def record(s, ev, t_ev):
            """Statistics of the transmissions at t_ev in the lanes ev (already within horizon)."""
            iet = t_ev - s["t_last"]
            has_iet = ev & (s["n_ev"] >= 1)
            iet_safe = jnp.where(has_iet, iet, 1.0)
            if cfg.histogram:
                b = jnp.clip(jnp.floor((jnp.log10(iet_safe) - HIST_LO) * HIST_PER_DECADE), 0, HIST_BINS - 1).astype(jnp.int32)
            out = dict(
                n_ev=s["n_ev"] + ev,
                t_first=jnp.where(ev & (s["n_ev"] == 0), t_ev, s["t_first"]),
                t_last=jnp.where(ev, t_ev, s["t_last"]),
                iet_min=jnp.where(has_iet, jnp.minimum(s["iet_min"], iet), s["iet_min"]),
                iet_max=jnp.where(has_iet, jnp.maximum(s["iet_max"], iet), s["iet_max"]),
                hist=s["hist"].at[b].add(has_iet.astype(jnp.int64)) if cfg.histogram else s["hist"],
            )
            if K:
                ar = jnp.arange(N)
                idx = jnp.minimum(s["n_ev"], K - 1)
                cur = s["buf"][ar, idx]
                out["buf"] = s["buf"].at[ar, idx].set(jnp.where(ev & (s["n_ev"] < K), t_ev, cur))
            return out

        def jump(z, nodes):
            """Reset the error of the transmitting nodes (nodes: (nn, N) bool), renormalise."""
            m = jnp.prod(jnp.where(nodes[:, None, :], keep[:, :, None], 1.0), axis=0)
            z = z * m
            if cfg.homogeneous:
                nrm = jnp.sqrt(jnp.sum(z * z, axis=0))
                z = jnp.where(nrm > 0, z / jnp.where(nrm > 0, nrm, 1.0), z)
            return z

        def body(s):
            active = ~s["done"]
            z = s["z"]
            t = s["t"]
            new = {}
            if kind in ("periodic", "petc"):
                z1 = p["Phi_h"] @ z
                k1 = s["k"] + 1
                t1 = k1.astype(dt) * h
                inside = active & (t1 <= horizon)
                if kind == "periodic":
                    nodes = jnp.ones((1, N), bool)
                    fire = inside
                else:
                    nodes = phi_only(z1) >= 0
                    fire = inside & jnp.any(nodes, axis=0)
                zn = jnp.where(fire[None], jump(z1, nodes), z1)
                new.update(record(s, fire, t1))
                new["z"] = jnp.where(active[None], zn, z)
                new["k"] = jnp.where(active, k1, s["k"])
                new["t"] = jnp.where(active, t1, t)
                done = s["done"] | (active & (t1 + h > horizon * (1 + 1e-12)))
            else:
                dwell = s["dwell"] & active
                Z3 = p["Phi3"] @ z  # (3 nz, N): exp(F T) z, exp(F (T + h)) z, exp(F h) z
                za = jnp.where(dwell[None], Z3[:nz], z)  # start of the step to check
                zb = jnp.where(dwell[None], Z3[nz:2 * nz], Z3[2 * nz:])  # its end, h later
                ta = jnp.where(dwell, t + T, t)
                pa, da, dda = forms(za)
                pb, db, ddb = forms(zb)
                # at tau = T (dwell lanes), or at the start of a regular step: transmit at once if
                # phi >= 0 (jump priority on the boundary)
                at_a = active & jnp.any(pa >= 0, axis=0)
                stepl = active & ~at_a
                cross = pb >= 0  # (nn, N)
                c = (p["Wt"] @ za).reshape(Kt, nx, N)  # series of the flow from za
                b4, b5 = hump_bound(c, jnp.sqrt(jnp.sum(za * za, axis=0)))
                # no crossing can hide in the step if the Hermite interpolant of phi plus its error
                # bound stays below 0, or if phi is monotone on it (the interpolant of phi' minus its
                # error bound keeps one sign), since then max phi = max(phi(0), phi(h)) < 0
                rises = -hermite_max(-da, -dda, -db, -ddb) - b5 > 0
                falls = hermite_max(da, dda, db, ddb) + b5 < 0
                flag = stepl[None] & ~cross & (hermite_max(pa, da, pb, db) + b4 >= 0) & ~rises & ~falls
                zero = jnp.zeros_like(pa)
                s_m, a_m, b_m, err_m, zn_m = newton(za, c, zero, zero + h, pa, da, pb, db, NEWTON)
                s_m = jnp.where(cross, s_m, jnp.inf)
                # slow path, on compacted lanes: a step where a crossing cannot be excluded is scanned
                # at N_SUB sub-points; a crossing whose Newton step did not converge is refined
                slow = stepl & (jnp.any(flag, axis=0) | jnp.any(cross & (err_m > tol), axis=0))
                idx = jnp.nonzero(slow, size=cap, fill_value=N)[0]
                valid_c = idx < N

                def slow_path(_):
                    gi = jnp.minimum(idx, N - 1)
                    zc, cc = za[:, gi], c[:, :, gi]
                    grid = jnp.arange(1, N_SUB + 1, dtype=dt) * (h / N_SUB)

                    def at(sv):
                        d, dd = d_eval(cc, jnp.full((nn, cap), sv, dt))
                        return node_forms(lift(zc, d), jnp.einsum("ij,kjm->kim", R, dd))

                    pg, dpg = jax.vmap(at)(grid)  # (N_SUB, nn, cap)
                    anyg = jnp.any(pg >= 0, axis=1)  # (N_SUB, cap)
                    fnd = jnp.any(anyg, axis=0)
                    j = jnp.argmax(anyg, axis=0)
                    ar = jnp.arange(cap)
                    jm = jnp.maximum(j - 1, 0)
                    first = (j == 0)[None]
                    lo = jnp.broadcast_to(jnp.where(j == 0, 0.0, grid[jm])[None], (nn, cap))
                    hi = jnp.broadcast_to(grid[j][None], (nn, cap))
                    plo = jnp.where(first, pa[:, gi], pg[jm, :, ar].T)
                    dlo = jnp.where(first, da[:, gi], dpg[jm, :, ar].T)
                    phi_ = pg[j, :, ar].T
                    dhi = dpg[j, :, ar].T
                    hit = (phi_ >= 0) & fnd[None]
                    sv = hermite_start(lo, hi, plo, dlo, phi_, dhi)
                    init = (sv, lo, hi, jnp.where(hit, hi - lo, 0.0), jnp.zeros((nn, nz, cap), dt),
                            jnp.asarray(0, jnp.int32))

                    def rcond(st):
                        return (st[5] < REFINE_MAX) & jnp.any(st[3] > tol)

                    def rbody(st):
                        sv, a, b, err, zn, i = st
                        sv2, a2, b2, err2, zn2 = newton_step(zc, cc, sv, a, b)
                        return sv2, a2, b2, jnp.where(hit, err2, 0.0), zn2, i + 1

                    sv, _, _, err, zn, _ = jax.lax.while_loop(rcond, rbody, init)
                    sf = jnp.where(hit, sv, jnp.inf)
                    s_full = jnp.full((nn, N), jnp.inf, dt).at[:, idx].set(sf, mode="drop")
                    e_full = jnp.zeros((nn, N), dt).at[:, idx].set(err, mode="drop")
                    z_full = jnp.zeros((nn, nz, N), dt).at[:, :, idx].set(zn, mode="drop")
                    proc = jnp.zeros((N,), bool).at[idx].set(valid_c, mode="drop")
                    nf = jnp.zeros((N,), bool).at[idx].set(valid_c & ~fnd, mode="drop")
                    return s_full, e_full, z_full, proc, nf

                def fast_path(_):
                    return (jnp.full((nn, N), jnp.inf, dt), jnp.zeros((nn, N), dt), jnp.zeros((nn, nz, N), dt),
                            jnp.zeros((N,), bool), jnp.zeros((N,), bool))

                s_sl, e_sl, z_sl, proc, nofound = jax.lax.cond(jnp.any(slow), slow_path, fast_path, None)
                deferred = slow & ~proc
                use_sl = proc[None]
                s_node = jnp.where(use_sl, s_sl, s_m)
                e_node = jnp.where(use_sl, e_sl, jnp.where(cross, err_m, 0.0))
                z_node = jnp.where(use_sl[:, None], z_sl, zn_m)
                s_ev = jnp.min(s_node, axis=0)
                found = stepl & ~deferred & jnp.isfinite(s_ev)
                s_safe = jnp.where(found, s_ev, 0.0)
                # the state at the event: that of the first node to fire
                kfirst = jnp.argmin(s_node, axis=0)
                z_ev = jnp.take_along_axis(z_node, kfirst[None, None, :], axis=0)[0] if nn > 1 else z_node[0]
                first_node = s_node <= s_ev[None]
                fire = at_a | found
                fire_t = jnp.where(at_a, ta, ta + s_safe)
                nodes = jnp.where(at_a[None], pa >= 0, first_node)
                zj = jump(jnp.where(at_a[None], za, z_ev), nodes)
                adv = stepl & ~deferred & ~found
                in_h = fire_t <= horizon
                z_next = jnp.where(fire[None], zj, jnp.where(adv[None], zb, z))
                t_next = jnp.where(fire, fire_t, jnp.where(adv, ta + h, t))
                new.update(record(s, fire & in_h, fire_t))
                new["z"] = jnp.where(active[None], z_next, z)
                new["t"] = jnp.where(active, t_next, t)
                new["dwell"] = jnp.where(active, (fire & (kind == "continuous")) | (dwell & deferred), s["dwell"])
                new["unresolved"] = s["unresolved"] + nofound
                le = jnp.min(jnp.where(first_node, e_node, jnp.inf), axis=0)
                new["loc_err"] = jnp.maximum(s["loc_err"], jnp.where(found & in_h, le, 0.0))
                done = s["done"] | (active & ((fire & ~in_h) | (t_next >= horizon)))
            bad = active & ~jnp.all(jnp.isfinite(new["z"]), axis=0)
            out = dict(s)
            out.update(new)
            out["status"] = jnp.where(bad, 1, s["status"])
            out["done"] = done | bad
            out["it"] = s["it"] + 1
            return out

        def cond(s):
            return jnp.any(~s["done"]) & (s["it"] < max_steps)

        s = jax.lax.while_loop(cond, body, state)
        status = jnp.where(~s["done"], 2, s["status"])
        if K:
            status = jnp.where((status == 0) & (s["n_ev"] > K), 3, status)
        res = dict(n_ev=s["n_ev"], t_first=s["t_first"], t_last=s["t_last"], iet_min=s["iet_min"],
                   iet_max=s["iet_max"], unresolved=s["unresolved"], loc_err=s["loc_err"], status=status,
                   hist=s["hist"], iterations=s["it"])
        if K:
            res["buf"] = s["buf"]
        return res

    return kernel


_KERNELS: dict = {}
TRACE_COUNT = {"n": 0}  # incremented each time a kernel is traced (tests check no recompilation)


def get_kernel(cfg: _Cfg, n_devices: int):
    key = (cfg, n_devices)
    if key not in _KERNELS:
        raw = _make_kernel(cfg)

        def counted(p, z0, valid, horizon, max_steps):
            TRACE_COUNT["n"] += 1
            return raw(p, z0, valid, horizon, max_steps)

        if n_devices > 1:
            _KERNELS[key] = jax.pmap(counted, in_axes=(None, 0, 0, None, None))
        else:
            _KERNELS[key] = jax.jit(counted)
    return _KERNELS[key]


def kernel_params(system: HybridSystem, dtype) -> dict:
    p = {k: np.asarray(v, dtype=dtype) for k, v in system.params.items()}
    p["reset"] = system.reset_mask().astype(dtype)
    return p


def make_cfg(system: HybridSystem, capacity: int, max_events: int, dtype: str, histogram: bool = False) -> _Cfg:
    n_nodes = system.params["Q"].shape[0]
    return _Cfg(kind=system.kind, nz=system.nz, nx=system.nx, n_nodes=n_nodes, taylor=system.taylor,
                homogeneous=system.homogeneous, capacity=int(capacity), max_events=int(max_events),
                histogram=bool(histogram), dtype=dtype)


def default_max_steps(system: HybridSystem, horizon: float) -> int:
    # each pair of iterations advances a lane by at least min(T, h) unless it waits for the buffer
    base = horizon / system.h
    if system.kind == "continuous":
        base += 2 * horizon / max(system.T, 1e-300)
    return int(4 * base + 1000)


def check_horizon(horizon) -> float:
    return positive_number(horizon, "horizon (seconds)")


def check_z0(z0, nz: int, what: str = "z0") -> np.ndarray:
    try:
        a = np.asarray(z0, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected numbers, got {z0!r}") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != nz:
        raise InputError(f"{what}: expected {nz} values (x then e, as in (5)) per initial condition, got shape {np.shape(z0)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: expected finite values, got NaN or inf")
    return a


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """One trajectory: transmission times within the horizon and a status."""

    event_times: np.ndarray
    status: str
    horizon: float
    mode: str
    T: float
    n_events: int
    unresolved_scans: int

    @property
    def inter_event_times(self) -> np.ndarray:
        return np.diff(self.event_times)

    def to_dict(self) -> dict:
        return {"event_times": self.event_times.tolist(), "inter_event_times": self.inter_event_times.tolist(),
                "status": self.status, "horizon": self.horizon, "mode": self.mode, "T": self.T,
                "n_events": self.n_events, "unresolved_scans": self.unresolved_scans}

    def plot(self, path=None, ax=None, title=None):
        """Inter-transmission times against time, like the paper's Figure 2."""
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        own = ax is None
        if own:
            fig, ax = plt.subplots(figsize=(7, 3.5))
        ev = self.event_times
        ax.plot(ev[1:], np.diff(ev), ".", ms=3, label="inter-transmission time")
        if self.T > 0:
            ax.axhline(self.T, color="C3", lw=1, ls="--", label=f"T = {self.T:.4g} s")
        ax.set_xlabel("time t of the transmission (s)")
        ax.set_ylabel("t_i - t_(i-1) (s)")
        ax.set_title(title or f"inter-transmission times ({self.mode}, {self.n_events} transmissions)")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        if own and path is not None:
            fig.tight_layout()
            fig.savefig(path, dpi=120)
            plt.close(fig)
        return ax


def simulate(design, z0, horizon: float = 20.0, mode: str | None = None, h: float | None = None, sigma=None,
             eps=None, max_events: int = 200_000, dtype: str = "float64", max_steps: int | None = None) -> SimulationResult:
    """Simulate one trajectory from `z0 = (x(0), e(0))`, `tau(0) = 0`, and return its transmissions."""
    system = design if isinstance(design, HybridSystem) else HybridSystem.from_design(design, mode, h, sigma, eps)
    horizon = check_horizon(horizon)
    z = check_z0(z0, system.nz)
    if z.shape[0] != 1:
        raise InputError(f"z0: expected one initial condition, got {z.shape[0]}")
    _check_dtype(dtype)
    if not (isinstance(max_events, int) and max_events > 0):
        raise InputError(f"max_events: expected a positive integer, got {max_events!r}")
    ms = max_steps or default_max_steps(system, horizon)
    cfg = make_cfg(system, capacity=1, max_events=max_events, dtype=dtype)
    kern = get_kernel(cfg, 1)
    out = jax.device_get(kern(kernel_params(system, dtype), jnp.asarray(z, dtype), jnp.ones((1,), bool),
                              jnp.asarray(horizon, dtype), jnp.asarray(ms, jnp.int64)))
    n = int(out["n_ev"][0])
    ev = np.asarray(out["buf"][0, : min(n, max_events)], dtype=np.float64)
    return SimulationResult(event_times=ev, status=STATUS[int(out["status"][0])], horizon=horizon, mode=system.kind,
                            T=system.T if system.kind == "continuous" else (system.h if system.kind == "periodic" else 0.0),
                            n_events=n, unresolved_scans=int(out["unresolved"][0]))


def _check_dtype(dtype):
    if dtype not in ("float64", "float32"):
        raise InputError(f"dtype: expected 'float64' or 'float32', got {dtype!r}")
