"""JAX hybrid simulator of the closed loop (5)-(6) under the triggering rule (14) and the schemes
the paper compares with. Never imports cvxpy.

The state of a lane is `z = (x, e)` with its clock; the flow is linear, `z' = F z`,
`F = [[A1, B1], [A2, B2]]`, and is propagated EXACTLY from step to step with matrix exponentials
computed once on the host (`scipy.linalg.expm`, float64), never with an ODE integrator.

Rule (14) (`kind="continuous"`), jump priority on the boundary: no transmission while `tau < T`; at
`tau = T` a transmission at once if `phi = gamma^2 |e|^2 - eps1 |y|^2 >= 0`; otherwise at the first
instant after `T` where `phi >= 0`. After a transmission a lane makes one iteration that applies
`exp(F T)` (so `tau = T` is always on a step) and checks the step `[T, T + h]`; later iterations
check steps `[tau, tau + h]` with `exp(F h)`.

Inside a step, between transmissions, `z(s) = sum_k s^k E_k z(0)` (x flows open-loop while the
transmitted values are held), so the trigger function is a power series in `sigma = s / h` whose
coefficients are quadratic forms of the state at the step's start, `p_m = z' W_m z`, with the
`W_m` computed once on the host. The kernel takes the polynomial of degree `degree` (the smallest
of DEGREE_CHOICES whose tail is below 1e-15 of the series' size; the step is shortened if none is)
and `delta`, a bound on `|phi - p|` on the step from that tail and from the rounding of the
coefficients. From one matrix product per step it gets `p` in the monomial and in the Bernstein basis:
- no crossing in the step where every Bernstein coefficient but the last is below `-delta` and the
  last, `p(1)`, is below 0 (the polynomial lies below the maximum of its Bernstein coefficients);
- a crossing where `p(1) >= 0`: if the Bernstein coefficients change sign once, none within `delta`
  of 0, the step holds exactly one root (Descartes' rule for the Bernstein basis), found by
  safeguarded Newton on the polynomial from the false position (`NEWTON` steps and one more whose
  size bounds the error, below 1e-12 s).
Any other step (a possible excursion above 0 between the ends, several roots, no convergence) goes
to the slow path, on lanes compacted into a buffer of `capacity` lanes (a lane beyond it waits one
iteration, its state unchanged, no event lost or moved). There the step is split into N_SUB
sub-intervals, each with its own Bernstein coefficients; the first whose right end has `phi >= 0`
is refined to 1e-12 s. In the first sub-interval before it that can neither be excluded nor shows a
sign change, the maximum of `phi` is found (bisection on `phi'` where it goes from + to -): `phi >= 0`
there is the crossing, in `[left end, maximum]` (an excursion above 0 shorter than a sub-interval is
found); `phi < 0` with `phi'` changing sign once there (the differences of the Bernstein coefficients)
excludes it. What this cannot settle is counted in `unresolved_scans`.
The state at the transmission is the series of the flow, `za + R d(s)` (`taylor` terms,
`(|M| h)^K / (K+1)! <= 1e-15`). `loc_err` reports the error estimate of each localisation; tests
compare with an independent SciPy reference to 1e-8 s over whole trajectories.

Lanes run in lockstep, each with its own clock. The trigger and the flow are homogeneous of degree 2
and 1: at each transmission the state is renormalised to `|z| = 1`, which changes no event time and
keeps numbers in range for any horizon (not for `decentralized`, whose absolute thresholds are not
homogeneous).

Written for XLA on CPU: states are stored lane-minor, `(nz, N)`, so that every operation vectorises
over the lanes; short reductions are written out as elementwise chains (fused with their
neighbours), and the roots are materialised once (through a conditional) so that XLA does not
recompute the Newton chain inside every row of the state updates that use it.
"""

from __future__ import annotations

import dataclasses
import functools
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
N_SUB = 16  # sub-intervals of the slow path's scan of a step
NEWTON = 4  # safeguarded Newton steps on the trigger polynomial before the last one (fast path)
REFINE_MAX = 80  # iterations of the slow path's safeguarded Newton/bisection, until |step| <= tol
# terms of the series of the flow inside a step: the smallest of these whose truncation bound
# (|M| h)^K / (K+1)! is below 1e-15 (a static shape: few values, few compilations); |M| h <= 1
TAYLOR_CHOICES = (4, 6, 8, 10, 12, 14, 16, 18)
# degree of the trigger's polynomial on a step: the smallest of these whose tail is below 1e-15 of its
# size (static, like the number of terms of the series of the flow)
DEGREE_CHOICES = (8, 10, 12, 14, 16, 18, 20)
H_PER_T = 2.5  # default step of rule (14), in dwell times (at most 0.15 / lambda, see from_design)


def _expm(M):
    return scipy.linalg.expm(M)


def _trigger_polynomials(Qs, M, AB, R, h, extra=40):
    """The Taylor coefficients of the trigger functions on a step, in sigma = s / h.

    Between transmissions `z(s) = sum_k s^k E_k z(0)`, `E_0 = I`, `E_k = R M^(k-1) [A1 B1] / k!`
    (x flows open-loop while the transmitted values are held), so `phi_q(z(s)) = z(0)' (sum_m sigma^m
    W_q,m) z(0)` with `W_q,m = h^m sum_(i+j=m) E_i' Q_q E_j` (symmetric). Returns the coefficients up to
    the largest degree of DEGREE_CHOICES, shape (nn, D + 1, nz, nz), and `tail[q, m] >= sum_(m' > m)
    |W_q,m'|_2` (twice the sum of its `extra` next terms, which decay like 1/m!)."""
    nz = R.shape[0]
    n = DEGREE_CHOICES[-1] + extra
    E = [np.eye(nz)]
    Mk = np.eye(M.shape[0])
    for k in range(1, n + 1):
        E.append(R @ (Mk @ AB) * (h**k / math.factorial(k)))
        Mk = M @ Mk
    W, tail = [], []
    for Q in Qs:
        Wm = []
        for m in range(n + 1):
            acc = sum(E[i].T @ Q @ E[m - i] for i in range(m + 1))
            Wm.append(0.5 * (acc + acc.T))
        norms = np.array([np.linalg.norm(w, 2) for w in Wm])
        W.append(np.stack(Wm[: DEGREE_CHOICES[-1] + 1]))
        tail.append(2.0 * np.array([norms[m + 1:].sum() for m in range(DEGREE_CHOICES[-1] + 1)]))
    return np.stack(W), np.stack(tail)


def _bernstein_matrix(n):
    """b = B p: the Bernstein coefficients on [0, 1] of the polynomial sum_m p_m sigma^m of degree n;
    min b <= p(sigma) <= max b on [0, 1], and p has at most as many roots in (0, 1) as b has sign changes."""
    B = np.zeros((n + 1, n + 1))
    for j in range(n + 1):
        for m in range(j + 1):
            B[j, m] = math.comb(j, m) / math.comb(n, m)
    return B


def _shift_matrix(n, a, w):
    """q = S p: the coefficients of q(tau) = p(a + w tau)."""
    S = np.zeros((n + 1, n + 1))
    for m in range(n + 1):
        for k in range(m + 1):
            S[k, m] = math.comb(m, k) * a ** (m - k) * w**k
    return S


@dataclasses.dataclass(frozen=True, eq=False)
class HybridSystem:
    """Everything the JAX engine needs, computed once on the host (NumPy, float64).

    Static (shape-defining, compiled into the kernel): `nz`, `kind`, `taylor`, `degree`.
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
    degree: int = 12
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
          continuous: `min(H_PER_T T, 0.15 / lambda)`, `lambda` the largest modulus of the eigenvalues
          of `A1` and of the open-loop `diag(Ap, Ac)` (the flow's fastest time scale), and at most
          `1 / |diag(Ap, Ac)|`; decentralized: `min(0.05 / lambda, 1 / |diag(Ap, Ac)|)`; periodic: `T`.
          Continuous and decentralized: shortened (by factors 0.8) until the trigger's series is
          below 1e-15 of its size past degree DEGREE_CHOICES[-1]; a given `h` that needs it is refused.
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
                h = min(H_PER_T * Tdw, 0.15 / lam)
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
        R = np.vstack([np.eye(nx), G])  # z(s) = z(0) + R d(s)
        if kind in ("continuous", "decentralized"):
            # the trigger functions as polynomials in sigma = s / h on the step: the step is shortened
            # until the tail of their series past the largest degree is below 1e-15 of their size
            while True:
                W, tail = _trigger_polynomials(Qs, M, AB, R, h)
                size = float(np.max(np.linalg.norm(W, 2, axis=(2, 3))))
                ok = [d for d in DEGREE_CHOICES if np.max(tail[:, d]) <= 1e-15 * size]
                if ok:
                    degree = ok[0]
                    break
                if user_h:
                    raise InputError(f"--h: a step of {h:g} s is too long for the flow's time scale "
                                     f"(the trigger's series needs more than {DEGREE_CHOICES[-1]} terms)")
                h *= 0.8
        else:  # not used by the sampled schemes' kernel, kept for a uniform set of inputs
            W, tail = _trigger_polynomials(Qs, M, AB, R, min(h, 1.0 / max(Mn, 1e-300)))
            degree = DEGREE_CHOICES[0]
        W, tail = W[:, : degree + 1], tail[:, degree]
        Wt = []
        Mk = np.eye(nx)
        taylor = next((k for k in TAYLOR_CHOICES if (Mn * h) ** k / math.factorial(k + 1) <= 1e-15), TAYLOR_CHOICES[-1])
        for k in range(1, taylor + 1):
            Wt.append((Mk @ AB).T / math.factorial(k))
            Mk = M @ Mk
        iu, ju = np.triu_indices(nz)
        # p_q,m = za' W_q,m za and the Bernstein coefficients b_q = B p_q, both as one product with the
        # packed upper triangle of za za'
        Wsym = W[:, :, iu, ju] * np.where(iu == ju, 1.0, 2.0)  # (nn, D + 1, nsym)
        B = _bernstein_matrix(degree)
        BW = np.einsum("jm,qmk->qjk", B, Wsym)
        SB = np.stack([B @ _shift_matrix(degree, j / N_SUB, 1.0 / N_SUB) for j in range(N_SUB)])
        # rounding of the Bernstein coefficients, relative to |za|^2 and the unit roundoff
        rsum = np.max(np.sum(np.abs(BW), axis=2), axis=1)
        Phi_h = _expm(F * h)
        params = {
            "Phi_h": Phi_h,
            "Phi_T": _expm(F * Tdw) if kind == "continuous" else np.eye(nz),
            "Q": np.stack(Qs),
            "off": np.asarray(offsets, float),
            "h": np.float64(h),
            "T": np.float64(Tdw if kind == "continuous" else 0.0),
            "Wt": np.hstack(Wt).T.copy(),
            "R": R,
            "WB": np.concatenate([Wsym.reshape(-1, iu.size), BW.reshape(-1, iu.size)]),
            "off_basis": np.stack([np.eye(1, degree + 1)[0], np.ones(degree + 1)]),  # where -off enters P and b
            "SB": SB,
            "tail": np.asarray(tail),
            "rsum": rsum,
        }
        return cls(kind=kind, nx=nx, ny=ny, nu=nu, T=Tdw, h=h, params=params, taylor=taylor, degree=degree,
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
    degree: int
    homogeneous: bool
    capacity: int
    max_events: int  # 0: no buffer
    histogram: bool  # pool all inter-transmission times into a log-binned histogram (a scatter per step)
    dtype: str
    lanes: int = 0  # lanes that run a longer queue of initial conditions (0: one lane per condition)
    refill: int = 16  # at most this many lanes take a new condition per iteration


LANE_STATS = ("n_ev", "t_first", "t_last", "iet_min", "iet_max", "unresolved", "loc_err", "status")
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
        # z0 is a queue of Nq initial conditions run on N lanes: a lane whose trajectory is finished
        # writes its statistics out and takes the next condition of the queue (at most `n_take` lanes per
        # iteration), so that lanes do not wait in lockstep for the slowest of their batch
        Nq = z0.shape[0]
        N = min(cfg.lanes, Nq) if cfg.lanes else Nq
        refill = N < Nq
        n_take = max(1, min(N, cfg.refill))
        Q = p["Q"]  # (nn, nz, nz)
        nn = Q.shape[0]
        off = p["off"][:, None]  # (nn, 1)
        h = p["h"]
        T = p["T"]
        R = p["R"]  # (nz, nx): z(s) = z(0) + R d(s), d the increment of x
        keep = 1.0 - p["reset"]  # (nn, nz)
        # convergence of the localisation: 1e-12 s in float64 (the contract is 1e-10 s)
        tol = jnp.maximum(jnp.asarray(1e-12, dt), 64 * jnp.finfo(dt).eps * h)

        deg = cfg.degree
        D1 = deg + 1
        iu, ju = np.triu_indices(nz)
        diag = [k for k in range(iu.size) if iu[k] == ju[k]]
        rnd = 4 * (iu.size + D1) * jnp.finfo(dt).eps  # relative rounding of a Bernstein coefficient

        # small reductions written out as elementwise chains: XLA fuses them with their neighbours
        # (as reductions over a short axis they become separate, slow kernels)
        def rows(op):
            return lambda x, axis: functools.reduce(op, [jax.lax.index_in_dim(x, i, axis, False) for i in range(x.shape[axis])])

        rows_sum, rows_max, rows_min = rows(jnp.add), rows(jnp.maximum), rows(jnp.minimum)
        rows_all, rows_any = rows(jnp.logical_and), rows(jnp.logical_or)

        def phi_only(z):
            """phi_q(z) for states z (nz, M) -> (nn, M)."""
            Qz = jnp.einsum("qij,jm->qim", Q, z)
            return jnp.sum(Qz * z[None], axis=1) - off

        def trigger_poly(za):
            """The coefficients in sigma = s / h of the trigger functions on the step from za, in the
            monomial and in the Bernstein basis, (nn, D1, M) each; and |za|^2."""
            prods = [za[i] * za[j] for i, j in zip(iu, ju)]  # the packed za za' (row by row: no gather)
            PB = (p["WB"] @ jnp.stack(prods)).reshape(2, nn, D1, za.shape[-1]) - off[None, :, :, None] * p["off_basis"][:, None, :, None]
            return PB[0], PB[1], functools.reduce(jnp.add, [prods[k] for k in diag])

        def horner(P, sg):
            """p(sigma) and p'(sigma) for P (nn, D1, M) at sg (nn, M)."""
            v = P[:, deg]
            dv = jnp.zeros_like(v)
            for m in range(deg - 1, -1, -1):
                dv = dv * sg + v
                v = v * sg + P[:, m]
            return v, dv

        def newton_step(P, sg, a, b):
            """One safeguarded Newton step on the polynomial (bisection of the bracket [a, b] where Newton
            leaves it); returns the iterate, the bracket and |step| (the bracket's width after a bisection)."""
            v, dv = horner(P, sg)
            a = jnp.where(v < 0, jnp.maximum(a, sg), a)
            b = jnp.where(v >= 0, jnp.minimum(b, sg), b)
            nxt = sg - v / jnp.where(dv > 0, dv, 1.0)
            ok = (dv > 0) & (nxt >= a) & (nxt <= b)
            nxt = jnp.where(ok, nxt, 0.5 * (a + b))
            return nxt, a, b, jnp.where(ok, jnp.abs(nxt - sg), b - a)

        def materialise(x):
            return jax.lax.cond(h > 0, lambda v: v, lambda v: jax.tree.map(jnp.zeros_like, v), x)

        def false_position(a, b, pa_, pb_):
            return a + (b - a) * jnp.clip(pa_ / jnp.where(pa_ - pb_ != 0, pa_ - pb_, 1.0), 0.0, 1.0)

        def state_at(za, sv):
            """z(s) = za + R d(s) at times sv (M,) in seconds: the series of the flow, Horner."""
            c = (p["Wt"] @ za).reshape(Kt, nx, za.shape[-1])
            d = c[Kt - 1]
            for k in range(Kt - 2, -1, -1):
                d = d * sv + c[k]
            return za + R @ (d * sv)

        def bernstein_clear(Bc, delta):
            """phi_q < 0 on the interval (to the rounding floor): the Bernstein coefficients but the last
            below -delta (|phi - p| <= delta there) and the last, p at the right end, below 0."""
            return (rows_max(Bc[:, :deg], 1) + delta < 0) & (Bc[:, deg] < 0)

        zeros = jnp.zeros((N,), dt)
        state = dict(
            z=z0[:N].astype(dt).T,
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
            done=~valid[:N],
            hist=jnp.zeros((HIST_BINS,), jnp.int64),
            it=jnp.asarray(0, jnp.int64),
        )
        if K:
            state["buf"] = jnp.full((N, K), jnp.inf, dt)
        if refill:  # (without a queue, the loop's own count is every lane's step count)
            state["steps"] = jnp.zeros((N,), jnp.int64)  # iterations of the lane's current trajectory
            state["ic"] = jnp.arange(N)
            state["next"] = jnp.asarray(N, jnp.int64)
            for f in LANE_STATS:
                state["res_" + f] = jnp.zeros((Nq,), state[f].dtype)
            if K:
                state["res_buf"] = jnp.full((Nq, K), jnp.inf, dt)
        # what a lane starts a new condition with (its buffer row is not reset: the slots past its count
        # of transmissions are masked when written out, which spares a copy of the buffer per iteration)
        fresh = {f: v for f, v in state.items() if f in LANE_STATS + ("t", "k", "dwell", "steps")}

        def flush(s, lanes, ics):
            """Write the statistics of the lanes `lanes` to the results of the conditions `ics`
            (an index Nq is dropped)."""
            out = dict(s)
            st = jnp.where(~s["done"][lanes], 2, s["status"][lanes])  # still running: step limit
            for f in LANE_STATS:
                v = st if f == "status" else s[f][lanes]
                out["res_" + f] = s["res_" + f].at[ics].set(v, mode="drop")
            if K:
                kept = jnp.arange(K)[None, :] < s["n_ev"][lanes][:, None]
                out["res_buf"] = s["res_buf"].at[ics].set(jnp.where(kept, s["buf"][lanes], jnp.inf), mode="drop")
            return out

        def take_next(s):
            """Lanes whose condition is finished (at most n_take of them) write it out and start the next one."""
            fin = s["done"] & (s["ic"] < Nq)
            ridx = jnp.nonzero(fin, size=n_take, fill_value=N)[0]
            rv = ridx < N
            gi = jnp.minimum(ridx, N - 1)
            out = flush(s, gi, jnp.where(rv, s["ic"][gi], Nq))
            new_ic = s["next"] + jnp.arange(n_take)
            has_new = rv & (new_ic < Nq)
            nic = jnp.where(has_new, new_ic, Nq)
            src = jnp.minimum(nic, Nq - 1)
            out["ic"] = s["ic"].at[ridx].set(nic, mode="drop")
            out["z"] = s["z"].at[:, ridx].set(z0[src].astype(dt).T, mode="drop")
            for f, v0 in fresh.items():
                out[f] = s[f].at[ridx].set(v0[:n_take], mode="drop")
            out["done"] = s["done"].at[ridx].set(~(has_new & valid[src]), mode="drop")
            out["next"] = s["next"] + jnp.sum(rv)
            return out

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
                # a scatter that never reads the buffer (lanes that do not record write out of range,
                # dropped), so that XLA updates it in place instead of copying it every iteration
                rows = jnp.where(ev & (s["n_ev"] < K), jnp.arange(N), N)
                out["buf"] = s["buf"].at[rows, jnp.minimum(s["n_ev"], K - 1)].set(t_ev, mode="drop")
            return out

        def jump(z, nodes):
            """Reset the error of the transmitting nodes (nodes: (nn, N) bool), renormalise."""
            m = functools.reduce(jnp.multiply, [jnp.where(nodes[q][None], keep[q][:, None], 1.0) for q in range(nn)])
            z = z * m
            if cfg.homogeneous:
                nrm = jnp.sqrt(rows_sum(z * z, 0))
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
                za = jnp.where(dwell[None], p["Phi_T"] @ z, z)  # start of the step to check
                zb = p["Phi_h"] @ za  # its end, h later
                ta = jnp.where(dwell, t + T, t)
                P, Bc, nrm2 = trigger_poly(za)  # (nn, D1, N): monomial and Bernstein coefficients
                pa = Bc[:, 0]
                pb = Bc[:, deg]
                # at tau = T (dwell lanes), or at the start of a regular step: transmit at once if
                # phi >= 0 (jump priority on the boundary)
                at_a = active & rows_any(pa >= 0, 0)
                stepl = active & ~at_a
                cross = pb >= 0  # (nn, N)
                # |phi_q - p_q| <= delta on the step: the series' tail and the rounding of the coefficients
                delta = (p["tail"][:, None] + rnd * p["rsum"][:, None]) * nrm2[None] + rnd * off
                clear = bernstein_clear(Bc, delta)
                # a crossing step with one sign change of the Bernstein coefficients, none of them within
                # delta of 0: exactly one root in the step, found by Newton from the false position
                sgn = Bc >= 0
                simple = (rows_sum((sgn[:, 1:] != sgn[:, :-1]).astype(jnp.int32), 1) == 1) & \
                    ~rows_any(jnp.abs(Bc[:, 1:deg]) <= delta[:, None], 1)
                zero = jnp.zeros_like(pa)
                sg, a_n, b_n = false_position(zero, zero + 1.0, pa, pb), zero, zero + 1.0
                for _ in range(NEWTON):
                    sg, a_n, b_n, _e = newton_step(P, sg, a_n, b_n)
                sg, a_n, b_n, err_m = newton_step(P, sg, a_n, b_n)  # its |step| bounds the error before it
                # materialise the roots once: otherwise XLA fuses the Newton chain into every row of the
                # state updates that depend on it and recomputes it there
                sg, err_m = materialise((sg, err_m * h))
                s_m = jnp.where(cross, sg, jnp.inf)
                # slow path, on compacted lanes: a step where a crossing cannot be excluded, or whose
                # crossing is not simple or not converged, is split into N_SUB sub-intervals
                slow = stepl & rows_any((~cross & ~clear) | (cross & ~(simple & (err_m <= tol))), 0)
                idx = jnp.nonzero(slow, size=cap, fill_value=N)[0]
                valid_c = idx < N

                def slow_path(_):
                    gi = jnp.minimum(idx, N - 1)
                    Pc, dc = P[:, :, gi], delta[:, gi]
                    Bs = jnp.einsum("jab,qbn->jqan", p["SB"], Pc)  # (N_SUB, nn, D1, cap)
                    right = Bs[:, :, deg]
                    clear_j = jax.vmap(bernstein_clear, in_axes=(0, None))(Bs, dc)
                    hitj = right >= 0
                    fnd = jnp.any(hitj, axis=0)  # (nn, cap)
                    jst = jnp.argmax(hitj, axis=0)
                    before = jnp.arange(N_SUB)[:, None, None] < jnp.where(fnd, jst, N_SUB)[None]
                    unc = before & ~clear_j & ~hitj  # neither excluded nor a sign change at the ends
                    # the first such sub-interval: the maximum of phi there (bisection on phi' where it
                    # goes from + to -); phi >= 0 there is a crossing before it, in [left end, maximum];
                    # phi < 0 there and phi' with one sign change (its Bernstein coefficients, the
                    # differences of phi's) excludes a crossing in it
                    has_u = jnp.any(unc, axis=0)
                    ju = jnp.argmax(unc, axis=0)
                    Bu = jnp.take_along_axis(Bs, ju[None, :, None, :], axis=0)[0]  # (nn, D1, cap)
                    lo_u = ju.astype(dt) / N_SUB
                    hi_u = lo_u + 1.0 / N_SUB
                    d_lo = horner(Pc, lo_u)[1]
                    d_hi = horner(Pc, hi_u)[1]
                    inner = has_u & (d_lo > 0) & (d_hi < 0)

                    def bisect(_, ab):
                        a, b = ab
                        m = 0.5 * (a + b)
                        up = horner(Pc, m)[1] > 0
                        return jnp.where(up, m, a), jnp.where(up, b, m)

                    a_u, b_u = jax.lax.fori_loop(0, 60, bisect, (lo_u, hi_u))
                    c_u = 0.5 * (a_u + b_u)
                    p_c = horner(Pc, c_u)[0]
                    hump = inner & (p_c >= 0)
                    dif = Bu[:, 1:] - Bu[:, :-1]
                    one_crit = jnp.sum(((dif[:, 1:] >= 0) != (dif[:, :-1] >= 0)).astype(jnp.int32), axis=1) <= 1
                    settled = has_u & (hump | one_crit)
                    unres = jnp.sum(jnp.where(hump, 0, jnp.sum(unc, axis=0) - settled), axis=0)
                    fnd = fnd | hump
                    lo = jnp.where(hump, lo_u, jst.astype(dt) / N_SUB)
                    hi = jnp.where(hump, c_u, lo + 1.0 / N_SUB)
                    plo = jnp.where(hump, Bu[:, 0], jnp.take_along_axis(Bs[:, :, 0], jst[None], axis=0)[0])
                    phi_ = jnp.where(hump, p_c, jnp.take_along_axis(right, jst[None], axis=0)[0])
                    init = (false_position(lo, hi, jnp.minimum(plo, 0.0), phi_), lo, hi,
                            jnp.where(fnd, hi - lo, 0.0), jnp.asarray(0, jnp.int32))

                    def rcond(st):
                        return (st[4] < REFINE_MAX) & jnp.any(st[3] * h > tol)

                    def rbody(st):
                        sg, a, b, err, i = st
                        sg2, a2, b2, err2 = newton_step(Pc, sg, a, b)
                        return sg2, a2, b2, jnp.where(fnd, err2, 0.0), i + 1

                    sg, _, _, err, _ = jax.lax.while_loop(rcond, rbody, init)
                    sf = jnp.where(fnd, sg, jnp.inf)
                    s_full = jnp.full((nn, N), jnp.inf, dt).at[:, idx].set(sf, mode="drop")
                    e_full = jnp.zeros((nn, N), dt).at[:, idx].set(err * h, mode="drop")
                    proc = jnp.zeros((N,), bool).at[idx].set(valid_c, mode="drop")
                    nf = jnp.zeros((N,), jnp.int64).at[idx].set(jnp.where(valid_c, unres, 0), mode="drop")
                    return s_full, e_full, proc, nf

                def fast_path(_):
                    return (jnp.full((nn, N), jnp.inf, dt), jnp.zeros((nn, N), dt), jnp.zeros((N,), bool),
                            jnp.zeros((N,), jnp.int64))

                s_sl, e_sl, proc, nofound = jax.lax.cond(jnp.any(slow), slow_path, fast_path, None)
                deferred = slow & ~proc
                use_sl = proc[None]
                s_node = jnp.where(use_sl, s_sl, s_m)  # in units of h
                e_node = jnp.where(use_sl, e_sl, jnp.where(cross, err_m, 0.0))
                s_ev = rows_min(s_node, 0)
                found = stepl & ~deferred & jnp.isfinite(s_ev)
                s_safe = jnp.where(found, s_ev, 0.0) * h
                first_node = s_node <= s_ev[None]
                fire = at_a | found
                fire_t = jnp.where(at_a, ta, ta + s_safe)
                nodes = jnp.where(at_a[None], pa >= 0, first_node)
                adv = stepl & ~deferred & ~found
                zj = jump(jnp.where(at_a[None], za, state_at(za, s_safe)), nodes)
                in_h = fire_t <= horizon
                z_next = jnp.where(fire[None], zj, jnp.where(adv[None], zb, z))
                t_next = jnp.where(fire, fire_t, jnp.where(adv, ta + h, t))
                new.update(record(s, fire & in_h, fire_t))
                new["z"] = jnp.where(active[None], z_next, z)
                new["t"] = jnp.where(active, t_next, t)
                new["dwell"] = jnp.where(active, (fire & (kind == "continuous")) | (dwell & deferred), s["dwell"])
                new["unresolved"] = s["unresolved"] + nofound
                le = rows_min(jnp.where(first_node, e_node, jnp.inf), 0)
                new["loc_err"] = jnp.maximum(s["loc_err"], jnp.where(found & in_h, le, 0.0))
                done = s["done"] | (active & ((fire & ~in_h) | (t_next >= horizon)))
            bad = active & ~rows_all(jnp.isfinite(new["z"]), 0)
            out = dict(s)
            out.update(new)
            out["status"] = jnp.where(bad, 1, s["status"])
            out["done"] = done | bad
            out["it"] = s["it"] + 1
            if refill:
                out["steps"] = s["steps"] + active
                over = active & ~(done | bad) & (out["steps"] >= max_steps)  # status 2 when written out
                out["status"] = jnp.where(over, 2, out["status"])
                out["done"] = out["done"] | over
                out = take_next(out)
            return out

        def cond(s):
            if refill:
                return jnp.any(~s["done"] | (s["ic"] < Nq)) & (s["it"] < (Nq // N + 2) * max_steps)
            return jnp.any(~s["done"]) & (s["it"] < max_steps)

        s = jax.lax.while_loop(cond, body, state)
        if refill:
            s = flush(s, jnp.arange(N), s["ic"])  # anything left (only after the step limit)
            st = {f: s["res_" + f] for f in LANE_STATS}
        else:
            st = {f: s[f] for f in LANE_STATS}
            st["status"] = jnp.where(~s["done"], 2, s["status"])
            st["buf"] = s.get("buf")
        status = st["status"]
        if K:
            status = jnp.where((status == 0) & (st["n_ev"] > K), 3, status)
        res = dict(n_ev=st["n_ev"], t_first=st["t_first"], t_last=st["t_last"], iet_min=st["iet_min"],
                   iet_max=st["iet_max"], unresolved=st["unresolved"], loc_err=st["loc_err"], status=status,
                   hist=s["hist"], iterations=s["it"])
        if K:
            res["buf"] = s["res_buf"] if refill else s["buf"]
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


def make_cfg(system: HybridSystem, capacity: int, max_events: int, dtype: str, histogram: bool = False,
             lanes: int = 0) -> _Cfg:
    n_nodes = system.params["Q"].shape[0]
    return _Cfg(kind=system.kind, nz=system.nz, nx=system.nx, n_nodes=n_nodes, taylor=system.taylor, degree=system.degree,
                homogeneous=system.homogeneous, capacity=int(capacity), max_events=int(max_events),
                histogram=bool(histogram), dtype=dtype, lanes=int(lanes))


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
