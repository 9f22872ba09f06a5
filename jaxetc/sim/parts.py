"""The jittable pieces of the simulator's kernel, at module level (pure functions of arrays).

Layout: a batch of lanes is stored lane-minor, a state `z` of shape (nz, N) and a polynomial `P` of shape
(nn, D + 1, N) (nodes, coefficients, lanes), so that every operation vectorises over the lanes (XLA on
CPU vectorises the minor dimension). Short reductions (over nodes, coefficients, components) are written
out as elementwise chains (`rows_*`): XLA fuses them with their neighbours, where a reduction over a short
axis would become a separate, slow kernel.

- `trigger_poly`: from one matrix product with the packed `za za'`, the trigger's polynomial on the step
  in the monomial and in the Bernstein basis;
- `horner`, `newton_step`, `false_position`: evaluation and a safeguarded Newton step on a polynomial;
- `bernstein_clear`: the exclusion test `phi < 0` on an interval;
- `fast_roots`: the crossing of a step with exactly one simple root (`quadratic_start`: where it may start);
- `slow_roots`: the scan of a step in `N_SUB` sub-intervals (short excursions, several roots);
- `state_at`: the state inside a step, from the series of the flow;
- `jump`: a transmission (reset of the transmitting nodes' error); `rescale`: the renormalisation.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "small_matmul",
    "rows_sum",
    "rows_max",
    "rows_min",
    "rows_all",
    "rows_any",
    "packed_products",
    "trigger_poly",
    "horner",
    "newton_step",
    "false_position",
    "taylor_shift",
    "materialise",
    "bernstein_clear",
    "state_at",
    "phi_at",
    "fast_roots",
    "quadratic_start",
    "slow_roots",
    "jump",
    "rescale",
    "lane_keys",
    "loss_draw",
    "splitmix64",
    "stream_key",
    "held_values",
    "held_boundary",
    "NEWTON",
    "REFINE_MAX",
    "N_SUB",
]

from .tables import N_SUB

NEWTON = 4  # safeguarded Newton steps on the trigger polynomial before the last one (fast path)
REFINE_MAX = 80  # iterations of the slow path's safeguarded Newton/bisection, until |step| <= tol


def _rows(op):
    return lambda x, axis: functools.reduce(op, [jax.lax.index_in_dim(x, i, axis, False) for i in range(x.shape[axis])])


rows_sum, rows_max, rows_min = _rows(jnp.add), _rows(jnp.maximum), _rows(jnp.minimum)
rows_all, rows_any = _rows(jnp.logical_and), _rows(jnp.logical_or)


def small_matmul(A, x):
    """`A @ x` for a small matrix A (r, k) and lanes x (k, M), written out as elementwise chains: XLA fuses
    it with its neighbours (a dot this small is a separate kernel whose call costs more than its work)."""
    r, k = A.shape
    return jnp.stack([functools.reduce(jnp.add, [A[i, j] * x[j] for j in range(k)]) for i in range(r)])


def packed_products(za):
    """The packed upper triangle of `za za'` (row by row: no gather), and `|za|^2`."""
    nz = za.shape[0]
    iu, ju = np.triu_indices(nz)
    prods = [za[i] * za[j] for i, j in zip(iu, ju)]
    diag = [k for k in range(iu.size) if iu[k] == ju[k]]
    return prods, functools.reduce(jnp.add, [prods[k] for k in diag])


def trigger_poly(WB, off, off_basis, za, nn, D1):
    """The coefficients in sigma = s / h of the trigger functions on the step from `za`, in the monomial
    and in the Bernstein basis, (nn, D1, M) each, from one product; and `|za|^2`."""
    prods, nrm2 = packed_products(za)
    PB = (WB @ jnp.stack(prods)).reshape(2, nn, D1, za.shape[-1]) - off[None, :, :, None] * off_basis[:, None, :, None]
    return PB[0], PB[1], nrm2


def horner(P, sg):
    """p(sigma) and p'(sigma) for P (nn, D1, M) at sg (nn, M)."""
    deg = P.shape[1] - 1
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


def taylor_shift(P, alpha):
    """The coefficients of `p(alpha + x)` from those of `p(x)` (P (nn, D1, M), alpha (M,)): synthetic division,
    `D (D + 1) / 2` multiply-adds per node and lane; exact where `alpha = 0`."""
    c = [P[:, m] for m in range(P.shape[1])]
    deg = len(c) - 1
    for i in range(deg):
        for j in range(deg - 1, i - 1, -1):
            c[j] = c[j] + alpha * c[j + 1]
    return jnp.stack(c, axis=1)


def materialise(x, h):
    """`x` computed once: without this XLA fuses the Newton chain into every row of the state updates
    that depend on the roots and recomputes it there (`optimization_barrier` is dropped by XLA CPU). The same
    for a lane's masks and times (`loop.env_body`): XLA CPU fuses their chains of compares and selects into
    every (nz, N) select that reads them, once per row."""
    return jax.lax.cond(h > 0, lambda v: v, lambda v: jax.tree.map(jnp.zeros_like, v), x)


def false_position(a, b, pa_, pb_):
    return a + (b - a) * jnp.clip(pa_ / jnp.where(pa_ - pb_ != 0, pa_ - pb_, 1.0), 0.0, 1.0)


def bernstein_clear(Bc, delta):
    """phi_q < 0 on the interval (to the rounding floor): the Bernstein coefficients but the last
    below -delta (|phi - p| <= delta there) and the last, p at the right end, below 0."""
    deg = Bc.shape[1] - 1
    return (rows_max(Bc[:, :deg], 1) + delta < 0) & (Bc[:, deg] < 0)


def state_at(Wt, R, za, sv, taylor):
    """z(s) = za + R d(s) at times sv (M,) in seconds: the series of the flow, Horner."""
    nx = R.shape[1]
    c = (Wt @ za).reshape(taylor, nx, za.shape[-1])
    d = c[taylor - 1]
    for k in range(taylor - 2, -1, -1):
        d = d * sv + c[k]
    return za + R @ (d * sv)


def phi_at(Q, off, z):
    """phi_q(z) for states z (nz, M) -> (nn, M)."""
    Qz = jnp.einsum("qij,jm->qim", Q, z)
    return jnp.sum(Qz * z[None], axis=1) - off


def quadratic_start(P, pa, pb):
    """Where the safeguarded Newton of `fast_roots` starts under a held signal and for rules without a dwell time
    (`loop.localise`): the root in (0, 1] of the polynomial's quadratic part `c0 + c1 sigma + c2 sigma^2` (the smaller
    of two; Vieta's stable form), else the false position.
    A boundary of a held value bends the trigger: a piece often starts with `p` falling and then rises steeply
    (`c2` large against `c1`), and from the false position, near 0, Newton first meets a negative slope (a
    bisection) and then halves its error for steps; five steps left 2965 of 17439 simple crossings unconverged
    (paper-21b, gauss:std=1 held 0.01 s, conditions of radius 1), against 4 from here."""
    c0, c1, c2 = P[:, 0], P[:, 1], P[:, 2]
    disc = c1 * c1 - 4.0 * c0 * c2
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -0.5 * (c1 + jnp.where(c1 >= 0, sq, -sq))
    r1 = jnp.where(c2 != 0, q / jnp.where(c2 != 0, c2, 1.0), jnp.inf)
    r2 = jnp.where(q != 0, c0 / jnp.where(q != 0, q, 1.0), jnp.inf)
    inside = lambda r: jnp.where((r > 0) & (r <= 1), r, jnp.inf)  # noqa: E731
    cand = jnp.minimum(inside(r1), inside(r2))
    zero = jnp.zeros_like(pa)
    return jnp.where((disc >= 0) & jnp.isfinite(cand), cand, false_position(zero, zero + 1.0, pa, pb))


def fast_roots(P, pa, pb, h, quadratic=False):
    """The root of each node's polynomial in [0, 1] by safeguarded Newton from the false position, or with
    `quadratic` from `quadratic_start` (`NEWTON` steps and one more whose size bounds the error before it),
    materialised; and that error in seconds. Meaningful where the step holds exactly one simple root."""
    zero = jnp.zeros_like(pa)
    start = quadratic_start(P, pa, pb) if quadratic else false_position(zero, zero + 1.0, pa, pb)
    sg, a_n, b_n = start, zero, zero + 1.0
    for _ in range(NEWTON):
        sg, a_n, b_n, _e = newton_step(P, sg, a_n, b_n)
    sg, a_n, b_n, err_m = newton_step(P, sg, a_n, b_n)  # its |step| bounds the error before it
    return materialise((sg, err_m * h), h)


def slow_roots(P, delta, SB, idx, N, h, tol):
    """The slow path for the compacted lanes `idx` (indices into N lanes; N means none): the step split
    into N_SUB sub-intervals with their own Bernstein coefficients; the first whose right end has
    phi >= 0 is refined; in the first sub-interval before it that can neither be excluded nor shows a
    sign change, the maximum of phi (bisection on phi' where it goes from + to -): phi >= 0 there is the
    crossing, in [left end, maximum]; phi < 0 there with phi' changing sign once excludes it. Returns
    per lane (scattered back to N): the roots in units of h (inf: none), their error in seconds, which
    lanes were processed, and the sub-intervals left unresolved."""
    dt = P.dtype
    nn, D1 = P.shape[0], P.shape[1]
    deg = D1 - 1
    valid_c = idx < N
    gi = jnp.minimum(idx, N - 1)
    Pc, dc = P[:, :, gi], delta[:, gi]
    Bs = jnp.einsum("jab,qbn->jqan", SB, Pc)  # (N_SUB, nn, D1, cap)
    right = Bs[:, :, deg]
    clear_j = jax.vmap(bernstein_clear, in_axes=(0, None))(Bs, dc)
    hitj = right >= 0
    fnd = jnp.any(hitj, axis=0)  # (nn, cap)
    jst = jnp.argmax(hitj, axis=0)
    before = jnp.arange(N_SUB)[:, None, None] < jnp.where(fnd, jst, N_SUB)[None]
    unc = before & ~clear_j & ~hitj  # neither excluded nor a sign change at the ends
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

    # the maximum's bisection only where a lane needs it: most steps here are simple crossings whose Newton did not
    # converge, and 60 rounds of tiny kernels cost more than the rest of the slow path (the bracket is read only where
    # `inner`, so skipping it elsewhere changes nothing)
    a_u, b_u = jax.lax.cond(
        jnp.any(inner), lambda ab: jax.lax.fori_loop(0, 60, bisect, ab), lambda ab: ab, (lo_u, hi_u)
    )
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
    init = (
        false_position(lo, hi, jnp.minimum(plo, 0.0), phi_),
        lo,
        hi,
        jnp.where(fnd, hi - lo, 0.0),
        jnp.asarray(0, jnp.int32),
    )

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


def jump(z, nodes, keep):
    """A transmission: reset the error of the transmitting nodes (nodes: (nn, N) bool)."""
    nn = nodes.shape[0]
    m = functools.reduce(jnp.multiply, [jnp.where(nodes[q][None], keep[q][:, None], 1.0) for q in range(nn)])
    return z * m


def rescale(z, scale, active, lo, hi, eta=None):
    """Renormalise lanes whose |z|^2 left [lo, hi] by a power of two (exact: no event time changes), and
    keep the scale: `scale` (2, N) holds the square of the state's scale, a power of two, as a float and
    as its exponent. Rare: the conditional only computes the factors (ones when no lane needs one), the
    scaling itself is an elementwise product that fuses with its neighbours. A dynamic rule's `eta` (nn, N),
    of degree 2 like `|z|^2`, is scaled by the square of the factor (returned third when given)."""
    nrm2 = rows_sum(z * z, 0)
    need = active & ((nrm2 > hi) | ((nrm2 < lo) & (nrm2 > 0)))

    def factors(_):
        _, e = jnp.frexp(nrm2)
        k = jnp.where(need, e // 2, 0)  # |z|^2 2^(-2k) in [0.25, 2)
        return jnp.ldexp(jnp.ones_like(nrm2), -k), (2 * k).astype(nrm2.dtype)

    f, dk = jax.lax.cond(jnp.any(need), factors, lambda _: (jnp.ones_like(nrm2), jnp.zeros_like(nrm2)), None)
    z = z * f[None]
    if scale is not None:
        scale = jnp.stack([scale[0] / (f * f), scale[1] + dk])
    if eta is not None:
        return z, scale, eta * (f * f)[None]
    return z, scale


def lane_keys(parts_):
    """A condition's 64-bit key from its KEY_PARTS 16-bit parts (floats, most significant first; `jaxetc.channel`)."""
    key = jnp.zeros(parts_.shape[1:], jnp.uint64)
    for q in range(parts_.shape[0]):
        key = (key << jnp.uint64(16)) | parts_[q].astype(jnp.uint64)
    return key


def splitmix64(x):
    """One step of SplitMix64 in uint64 arithmetic, which wraps (`jaxetc.channel.splitmix64`)."""
    x = x + jnp.uint64(0x9E3779B97F4A7C15)
    z = (x ^ (x >> jnp.uint64(30))) * jnp.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> jnp.uint64(27))) * jnp.uint64(0x94D049BB133111EB)
    return z ^ (z >> jnp.uint64(31))


def loss_draw(key, k):
    """`u = (splitmix64(key ^ k) >> 11) 2^-53` in [0, 1): the draw of transmission `k` of the condition of `key`
    (`jaxetc.channel.uniform`, the same in uint64 arithmetic, which wraps)."""
    z = splitmix64(key ^ k.astype(jnp.uint64))
    return (z >> jnp.uint64(11)).astype(jnp.float64) * (2.0**-53)


def stream_key(key, stream: int):
    """A condition's key for one of the environment's streams (`jaxetc.environment.stream_key`)."""
    from ..environment import _M64, _STREAM_MUL

    return splitmix64(key ^ jnp.uint64((stream * _STREAM_MUL) & _M64))


def held_values(kind: str, skey, j, nd: int, std, at, width, dt):
    """The held values (nd, N) of hold interval `j` (N,) of a model (`jaxetc.environment.held_value`, the same
    draws): Gaussian by Box and Muller from two uniforms, uniform on `[-sqrt(3) std, sqrt(3) std]`, a step, a pulse."""
    from ..environment import cos_2pi

    jj = j.astype(jnp.uint64)
    out = []
    for i in range(nd):
        if kind == "gauss":
            c = jnp.uint64(2) * (jj * jnp.uint64(nd) + jnp.uint64(i))
            u1 = loss_draw(skey, c)
            u2 = loss_draw(skey, c + jnp.uint64(1))
            g = jnp.sqrt(-2.0 * jnp.log(1.0 - u1)) * cos_2pi(u2, jnp)
            out.append((std * g).astype(dt))
        elif kind == "uniform":
            u = loss_draw(skey, jj * jnp.uint64(nd) + jnp.uint64(i))
            out.append((std * math.sqrt(3.0) * (2.0 * u - 1.0)).astype(dt))
        elif kind == "step":
            out.append(jnp.where(j >= 1, std, 0.0).astype(dt))
        else:  # pulse
            out.append(jnp.where(j == 1, std, 0.0).astype(dt))
    return jnp.stack(out)


def held_boundary(kind: str, j, hold, at, width, dt):
    """The end of hold interval `j` (`jaxetc.environment.boundary`; inf: none)."""
    if kind in ("gauss", "uniform"):
        return (j + 1).astype(dt) * hold
    if kind == "step":
        return jnp.where(j == 0, at, jnp.inf).astype(dt)
    return jnp.where(j == 0, at, jnp.where(j == 1, at + width, jnp.inf)).astype(dt)
