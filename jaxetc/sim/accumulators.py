"""Figures computed as the simulation runs: one accumulator a figure.

Every accumulator has two halves.

In the kernel (JAX, per lane; `loop` calls them):
- `init(N, dt, cfg)`: its lane state, of fixed shape (a dict of arrays whose last axis is the lane); `pooled_init(dt)`:
  what it pools over all lanes (e.g. a histogram), or `{}`;
- `on_step(st, pooled, c)`: one iteration of every lane (`c`: a `FlowStep` or a `SampledStep`, the piece
  of trajectory each lane covered);
- `on_transmission(st, pooled, c)`: the transmissions of this iteration (`c`: a `Transmission`);
- `write_out(vals, lane)`: what lanes hand in for their conditions when they take the next one;
  `refill(st, mask, fresh)`: lanes starting a new condition; `finish(res, p, cfg, horizon)`: the per-condition
  results once the kernel is done (vectorised over conditions).

On the host (NumPy, per chunk of initial conditions; `stats` calls them):
- `rows(out, info)`: the per-condition figures (arrays) from the kernel's outputs;
- `summarize(rows, pooled)`: a partial result of fixed size; `merge(a, b)`: two partial results, exact
  and associative (counts, sums, minima, maxima, fixed histograms, Chan's moments), which is what lets
  chunks from different machines combine; `finalize(partial)`: the reported numbers.

The per-condition figures these produce are described, summarised over conditions and written out by
`jaxetc.stats.figures` (one `Figure` each): a figure computed from the others is one `Figure` there, with no
accumulator; a figure that needs the trajectory is an accumulator here with its `Figure` entries.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import summaries as S
from ..status import STATUS
from ..summaries import HIST_BINS, HIST_LO, HIST_PER_DECADE, hist_edges
from .parts import packed_products, rows_sum, small_matmul

__all__ = [
    "FlowStep",
    "SampledStep",
    "Transmission",
    "Accumulator",
    "Transmissions",
    "Diagnostics",
    "PooledHistogram",
    "FirstEvents",
    "Probes",
    "Cost",
    "Decay",
    "Energy",
    "accumulators_for",
    "Losses",
    "HIST_BINS",
    "hist_edges",
    "STATUS",
]


class FlowStep(NamedTuple):
    """One iteration of the continuous-time kernel (rule (14), decentralised), per lane: the piece of
    trajectory from `t0` (where the state is `z0`) through the dwell time, if any, to `ta` (state `za`)
    and on to `ta + sig_hi h`."""

    covered: jax.Array  # the lane covered a piece of its trajectory (active, not deferred)
    t0: jax.Array  # the piece's start (before the dwell time, if any)
    z0: jax.Array  # (nz, N) the state there
    dwell: jax.Array  # the piece starts with the dwell time [t0, t0 + T]
    ta: jax.Array  # the step's start (after the dwell)
    za: jax.Array  # (nz, N) the state there
    sig_hi: jax.Array  # the piece ends at ta + sig_hi h (0 <= sig_hi <= 1)
    t_end: jax.Array  # = ta + sig_hi h
    final: jax.Array  # the piece reaches the horizon: the lane's last
    scale: jax.Array | None  # (2, N): the square of the state's scale (the renormalisation, a power of two)
    # and its exponent
    horizon: jax.Array
    unresolved: jax.Array  # sub-intervals the slow path could not settle in this step
    loc_err: jax.Array  # the error estimate of this step's localisation (0 where none)
    found: jax.Array  # a crossing was localised in this step (within the horizon)
    params: dict  # the kernel's traced inputs (HybridSystem.params)
    pend: jax.Array | None = None  # the dwell time holds a delayed update (jaxetc.channel; delay only)


class SampledStep(NamedTuple):
    """One period `[t0, t0 + h]` of a sampled scheme (periodic, PETC), per lane."""

    covered: jax.Array
    t0: jax.Array
    z0: jax.Array  # (nz, N) the state at t0 (after the transmission there, if any)
    t_end: jax.Array
    final: jax.Array
    scale: jax.Array | None
    horizon: jax.Array
    params: dict
    pend: jax.Array | None = None  # the period holds a delayed update d after t0 (jaxetc.channel; delay only)


class Transmission(NamedTuple):
    ev: jax.Array  # (N,) a transmission within the horizon in this iteration
    t_ev: jax.Array  # (N,) its time
    nodes: jax.Array  # (nn, N) which nodes transmit
    n_before: Any  # (N,) transmissions of the lane's condition before this one (None for the sampled schemes)
    t_last: Any  # (N,) the time of the previous one (NaN: none; None for the sampled schemes)
    lost: Any = None  # (N,) the transmission is lost (jaxetc.channel; None without lost packets)


class Accumulator:
    name = ""
    control = False  # needs the state's scale and the probes at H / 2 and H

    def init(self, N, dt, cfg):
        return {}

    def pooled_init(self, dt):
        return {}

    def on_step(self, st, pooled, c):
        return st, pooled

    def on_transmission(self, st, pooled, c):
        return st, pooled

    def write_out(self, vals, lane):
        """What lanes hand in for their conditions: `vals` their leaves (lane axis last); `lane` their
        count of transmissions `n_ev` and their final `z`, `t` and `scale`."""
        return vals

    def refill(self, st, mask, fresh):
        """Lanes `mask` (N,) start a new condition with the state `fresh` (that of init)."""
        return {k: jnp.where(mask, fresh[k], st[k]) for k in st}

    def finish(self, res, p, cfg, horizon):
        """Per-condition results once the kernel is done (JAX, vectorised over conditions)."""
        return res

    # host
    def rows(self, out: dict, info: dict) -> dict:
        return {}

    def summarize(self, rows: dict, pooled: dict) -> dict:
        return {}

    def merge(self, a: dict, b: dict) -> dict:
        return {}

    def finalize(self, p: dict) -> dict:
        return {}


class Transmissions(Accumulator):
    """Transmission counts and times per condition: `n_events`, `t_first`, `t_last`, `iet_min`, `iet_max`;
    pooled: `tau_min`, `tau_max`, `tau_avg` (all intervals pooled, `sum (t_n - t_1) / sum (n - 1)`, with
    its 95% delta-method interval), `tau_avg_per_ic` (the mean of per-condition averages, t interval),
    `events_per_ic`, quantiles."""

    name = "transmissions"

    def init(self, N, dt, cfg):
        return dict(
            n_ev=jnp.zeros((N,), jnp.int64),
            t_first=jnp.full((N,), jnp.inf, dt),
            t_last=jnp.full((N,), jnp.nan, dt),
            iet_min=jnp.full((N,), jnp.inf, dt),
            iet_max=jnp.zeros((N,), dt),
        )

    def on_transmission(self, st, pooled, c):
        ev, t_ev = c.ev, c.t_ev
        iet = t_ev - st["t_last"]
        has_iet = ev & (st["n_ev"] >= 1)
        return dict(
            n_ev=st["n_ev"] + ev,
            t_first=jnp.where(ev & (st["n_ev"] == 0), t_ev, st["t_first"]),
            t_last=jnp.where(ev, t_ev, st["t_last"]),
            iet_min=jnp.where(has_iet, jnp.minimum(st["iet_min"], iet), st["iet_min"]),
            iet_max=jnp.where(has_iet, jnp.maximum(st["iet_max"], iet), st["iet_max"]),
        ), pooled

    def rows(self, out, info):
        n = np.asarray(out["n_ev"], np.int64)
        t_first, t_last = np.asarray(out["t_first"], float), np.asarray(out["t_last"], float)
        two = n >= 2
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(two, (t_last - t_first) / np.maximum(n - 1, 1), np.nan)
        return {
            "n_events": n,
            "t_first": np.where(n >= 1, t_first, np.nan),
            "t_last": np.where(n >= 1, t_last, np.nan),
            "iet_min": np.where(two, np.asarray(out["iet_min"], float), np.nan),
            "iet_max": np.where(two, np.asarray(out["iet_max"], float), np.nan),
            "iet_mean": mean,
        }

    def summarize(self, rows, pooled):
        n = rows["n_events"]
        two = n >= 2
        S_ = np.where(two, rows["t_last"] - rows["t_first"], 0.0)
        M_ = np.where(two, n - 1, 0).astype(float)
        return {
            "samples": int(n.size),
            "transmissions": int(n.sum()),
            "pairs": S.comoments(S_, M_),
            "iet_min": S.figure_partial(rows["iet_min"]),
            "iet_max": S.moments(rows["iet_max"]),
            "iet_mean": S.figure_partial(rows["iet_mean"]),
            "events": S.figure_partial(n.astype(float)),
            "t_first": S.figure_partial(rows["t_first"]),
        }

    def merge(self, a, b):
        return {
            "samples": a["samples"] + b["samples"],
            "transmissions": a["transmissions"] + b["transmissions"],
            "pairs": S.merge_comoments(a["pairs"], b["pairs"]),
            "iet_min": S.figure_merge(a["iet_min"], b["iet_min"]),
            "iet_max": S.merge_moments(a["iet_max"], b["iet_max"]),
            "iet_mean": S.figure_merge(a["iet_mean"], b["iet_mean"]),
            "events": S.figure_merge(a["events"], b["events"]),
            "t_first": S.figure_merge(a["t_first"], b["t_first"]),
        }

    def finalize(self, p):
        tau_avg, ci = S.ratio_interval(p["pairs"])
        mean = p["iet_mean"]["m"]
        q = {k: S.figure_final(p[k], ci=False)["quantiles"] for k in ("iet_mean", "iet_min", "events", "t_first")}
        return {
            "samples": p["samples"],
            "tau_min": p["iet_min"]["m"]["min"] if p["iet_min"]["m"]["n"] else math.nan,
            "tau_max": p["iet_max"]["max"] if p["iet_max"]["n"] else math.nan,
            "tau_avg": tau_avg,
            "tau_avg_ci": list(ci),
            "tau_avg_per_ic": mean["mean"] if mean["n"] else math.nan,
            "tau_avg_per_ic_ci": list(S.t_interval(mean)),
            "events_per_ic": p["transmissions"] / p["samples"] if p["samples"] else math.nan,
            "transmissions": p["transmissions"],
            "quantiles": q,
        }


class Diagnostics(Accumulator):
    """What the engine could not settle: slow-path sub-intervals left unresolved, the largest error
    estimate of a localisation, and the status of each condition."""

    name = "diagnostics"

    def init(self, N, dt, cfg):
        return dict(unresolved=jnp.zeros((N,), jnp.int64), loc_err=jnp.zeros((N,), dt))

    def on_step(self, st, pooled, c):
        if not isinstance(c, FlowStep):
            return st, pooled
        return dict(
            unresolved=st["unresolved"] + c.unresolved,
            loc_err=jnp.maximum(st["loc_err"], jnp.where(c.found, c.loc_err, 0.0)),
        ), pooled

    def rows(self, out, info):
        return {
            "unresolved_scans": np.asarray(out["unresolved"], np.int64),
            "loc_err": np.asarray(out["loc_err"], float),
            "status": np.asarray(out["status"], np.int64),
        }

    def summarize(self, rows, pooled):
        st = rows["status"]
        return {
            "unresolved_scans": int(rows["unresolved_scans"].sum()),
            "loc_err_max": float(np.max(rows["loc_err"], initial=0.0)),
            "status": np.bincount(st, minlength=len(STATUS)).astype(np.int64),
        }

    def merge(self, a, b):
        return {
            "unresolved_scans": a["unresolved_scans"] + b["unresolved_scans"],
            "loc_err_max": max(a["loc_err_max"], b["loc_err_max"]),
            "status": a["status"] + b["status"],
        }

    def finalize(self, p):
        return {
            "unresolved_scans": p["unresolved_scans"],
            "loc_err_max": p["loc_err_max"],
            "status_counts": {STATUS[i]: int(c) for i, c in enumerate(p["status"]) if c},
        }


class PooledHistogram(Accumulator):
    """Every inter-transmission time of every condition in a log-binned histogram (HIST_PER_DECADE bins a
    decade from 10^HIST_LO to 10^HIST_HI s): a scatter per iteration, so optional."""

    name = "pooled_histogram"

    def pooled_init(self, dt):
        return {"hist": jnp.zeros((HIST_BINS,), jnp.int64)}

    def on_transmission(self, st, pooled, c):
        has_iet = c.ev & (c.n_before >= 1)
        iet_safe = jnp.where(has_iet, c.t_ev - c.t_last, 1.0)
        b = jnp.clip(jnp.floor((jnp.log10(iet_safe) - HIST_LO) * HIST_PER_DECADE), 0, HIST_BINS - 1).astype(jnp.int32)
        return st, {"hist": pooled["hist"].at[b].add(has_iet.astype(jnp.int64))}

    def summarize(self, rows, pooled):
        return {"hist": np.asarray(pooled["hist"], np.int64).reshape(-1, HIST_BINS).sum(axis=0)}

    def merge(self, a, b):
        return {"hist": a["hist"] + b["hist"]}

    def finalize(self, p):
        return {}


class FirstEvents(Accumulator):
    """The first K transmission times of every condition (and, for several nodes, which transmitted)."""

    name = "first_events"

    def __init__(self, K: int, nodes: int):
        self.K = int(K)
        self.nodes = int(nodes)

    def init(self, N, dt, cfg):
        st = {"buf": jnp.full((self.K, N), jnp.inf, dt)}
        if self.nodes > 1:
            st["node_buf"] = jnp.zeros((self.K, N), jnp.int8)
        return st

    def on_transmission(self, st, pooled, c):
        K = self.K
        N = c.ev.shape[0]
        # a scatter that never reads the buffer (lanes that do not record write out of range, dropped), so
        # that XLA updates it in place instead of copying it every iteration
        lanes = jnp.where(c.ev & (c.n_before < K), jnp.arange(N), N)
        slot = jnp.minimum(c.n_before, K - 1)
        out = {"buf": st["buf"].at[slot, lanes].set(c.t_ev, mode="drop")}
        if self.nodes > 1:
            bits = sum((c.nodes[q].astype(jnp.int8) << q) for q in range(self.nodes)).astype(jnp.int8)
            out["node_buf"] = st["node_buf"].at[slot, lanes].set(bits, mode="drop")
        return out, pooled

    def write_out(self, vals, lane):
        # the slots past a lane's count of transmissions are left from its previous condition (a lane's
        # buffer is not reset when it takes a new one): masked here
        kept = jnp.arange(self.K)[:, None] < lane["n_ev"][None, :]
        out = {"buf": jnp.where(kept, vals["buf"], jnp.inf)}
        if self.nodes > 1:
            out["node_buf"] = jnp.where(kept, vals["node_buf"], 0)
        return out

    def refill(self, st, mask, fresh):
        return st  # see write_out

    def rows(self, out, info):
        r = {"first_events": np.asarray(out["buf"], float)}
        if self.nodes > 1:
            r["first_nodes"] = np.asarray(out["node_buf"], np.int8)
        return r


def _poly_integral(C, x):
    """`x * sum_m C[m] x^m` for coefficients C (D1, N) at x (N,)."""
    v = C[C.shape[0] - 1]
    for m in range(C.shape[0] - 2, -1, -1):
        v = v * x + C[m]
    return v * x


def _cost_poly(p, z):
    """The coefficients (D1, M) of the cost's integral over a piece of a step from states z (nz, M): forms
    of the plant's `w = (xp, uhat)` (`tables.cost_rows`), far fewer products than of z."""
    prods, _ = packed_products(small_matmul(p["Cw"], z))
    return small_matmul(p["cost_rows"], jnp.stack(prods))


def _packed_dot(w, z):
    prods, _ = packed_products(z)
    return rows_sum(jnp.stack(prods) * w[:, None], 0)


class Probes(Accumulator):
    """The state at H / 2 and at H, exactly, and the cost of the last piece to the horizon.

    In the loop only the start of the piece that holds H / 2 is recorded (its state `z0`, the offset `r`
    of H / 2 from it, the exponent of the state's scale): two selects per lane. The piece
    that reaches the horizon is the lane's last: the loop leaves the lane's state at its start, so it is
    read when the lane hands its condition in. The evaluation runs once per condition when the kernel
    finishes (`finish`), vectorised over conditions: for the continuous-time schemes `k = floor(r / h)`
    periods `exp(F h)` and the series of the flow for the rest (`parts.state_at`; the cost over the same
    pieces: `K(h)` and the integral's polynomial); for the sampled schemes, whose probes all sit at the
    same offset from a sampling instant, `exp(F r)` and `K(r)` computed on the host."""

    name = "probes"
    control = True

    def init(self, N, dt, cfg):
        st = {"zh": jnp.zeros((cfg.nz, N), dt), "sh": jnp.stack([jnp.full((N,), jnp.nan, dt), jnp.zeros((N,), dt)])}
        if cfg.delay:
            st["ph"] = jnp.zeros((N,), bool)  # the piece holding H / 2 starts with a delayed update
        return st

    def on_step(self, st, pooled, c):
        half_t = 0.5 * c.horizon
        if isinstance(c, FlowStep):  # the piece (t0, t_end]
            half = c.covered & (c.t0 < half_t) & (half_t <= c.t_end)
        else:  # the period [t0, t0 + h): the probe's offset from t0 is the host's (run.kernel_params)
            half = c.covered & (c.t0 <= half_t) & (half_t < c.t_end)
        sh = jnp.stack([half_t - c.t0, c.scale[1]])
        out = {"zh": jnp.where(half[None], c.z0, st["zh"]), "sh": jnp.where(half[None], sh, st["sh"])}
        if "ph" in st:
            out["ph"] = jnp.where(half, c.pend, st["ph"])
        return out, pooled

    def write_out(self, vals, lane):
        out = {**vals, "ze": lane["z"], "se": jnp.concatenate([lane["t"][None], lane["scale"]])}
        if lane.get("pend") is not None:
            out["pe"] = lane["pend"]
        return out

    def finish(self, res, p, cfg, horizon):
        """`lnx_half`, `lnx_end` (log |x| with the state's scale) and `cost_end` (the cost over the last piece,
        in the initial state's scale) from the recorded pieces (res: per-condition arrays)."""
        zh, ze = res.pop("zh"), res.pop("ze")  # (nz, Nq)
        sh, se = res.pop("sh"), res.pop("se")
        rh, re = sh[0], horizon - se[0]
        nx = cfg.nx
        if cfg.sampled:
            xh = p["Phi_half"][:nx] @ zh
            xe = p["Phi_end"][:nx] @ ze
            ce = _packed_dot(p["K_end"], ze)
            if cfg.delay:  # the pieces that hold a delayed update (run.kernel_params)
                ph, pe = res.pop("ph"), res.pop("pe")
                xh = jnp.where(ph[None], p["delay_Phi_half"][:nx] @ zh, xh)
                xe = jnp.where(pe[None], p["delay_Phi_end"][:nx] @ ze, xe)
                ce = jnp.where(pe, _packed_dot(p["delay_K_end"], ze), ce)
        else:
            xh, _ = _advance(p, cfg, zh, jnp.nan_to_num(rh), cost=False, pend=res.pop("ph", None))
            xe, ce = _advance(p, cfg, ze, jnp.nan_to_num(re), cost=True, pend=res.pop("pe", None))
        ln2 = float(np.log(2.0))
        res["lnx_half"] = 0.5 * ln2 * sh[1] + 0.5 * jnp.log(rows_sum(xh * xh, 0))
        res["lnx_end"] = 0.5 * ln2 * se[2] + 0.5 * jnp.log(rows_sum(xe * xe, 0))
        res["cost_end"] = se[1] * ce
        return res


def _advance(p, cfg, z, r, cost, pend=None):
    """`x(r)` from states `z` (nz, M) flowing for `r` (M,) seconds without a transmission: `k = floor(r / h)`
    periods of `exp(F h)` (with `K(h)` for the cost), then the series of the flow over the rest; and the
    cost integral over `[0, r]`. `pend`: where a delayed update is due at `d` (`r >= d`), it is applied first
    (`J_d`, with the cost `K(d)` over `[0, d]`)."""
    from .parts import state_at

    c0 = None
    if pend is not None:
        d = p["delay_d"]
        go = pend & (r >= d)
        if cost:
            c0 = jnp.where(go, _packed_dot(p["delay_K"], z), 0.0)
        z = jnp.where(go[None], p["delay_J"] @ z, z)
        r = jnp.where(go, r - d, r)
    h = p["h"]
    k = jnp.floor(r / h).astype(jnp.int64)
    zero = jnp.zeros_like(r)

    def body(j, s):
        zz, cc = s
        go = j < k
        if cost:
            cc = cc + jnp.where(go, _packed_dot(p["K_h"], zz), 0.0)
        return jnp.where(go[None], p["Phi_h"] @ zz, zz), cc

    z, c = jax.lax.fori_loop(0, jnp.max(k, initial=0), body, (z, zero))
    rho = jnp.clip(r - k.astype(r.dtype) * h, 0.0, h)
    zr = state_at(p["Wt"], p["R"], z, rho, cfg.taylor)
    if cost:
        c = c + _poly_integral(_cost_poly(p, z), rho / h)
        if c0 is not None:
            c = c + c0
    return zr[: cfg.nx], c


class Cost(Accumulator):
    """`cost = int_0^H (xp' Q xp + uhat' R uhat) dt` per condition, `uhat = Cc xc + e_u` the input the
    plant receives; exact for the linear flow. Between transmissions `uhat` is held, so the integrand is a
    quadratic form of the plant's `w = (xp, uhat)` alone (3 numbers for the paper's plant): over a piece of
    a step, the integral's polynomial in sigma (`tables.cost_rows`); over the dwell time, a form of `w` after
    it (Van Loan); over a sampling period, `z' K(h) z`; over the last piece to the
    horizon, the probe (`Probes`). Accumulated in the scale of the renormalised state (`scale[0]`), multiplied
    by `|z(0)|^2` on the host (the kernel starts from `z(0) / |z(0)|`). With `cost_continuous` (the same
    controller with `e = 0`, a closed form, `HybridSystem.cost_continuous`) and
    `cost_ratio = cost / cost_continuous`."""

    name = "cost"
    control = True

    def init(self, N, dt, cfg):
        return {"cost": jnp.zeros((N,), dt)}

    def on_step(self, st, pooled, c):
        if isinstance(c, FlowStep):
            prods, _ = packed_products(small_matmul(c.params["Cw"], c.za))
            ww = jnp.stack(prods)
            dwell = small_matmul(c.params["cost_dwell_row"][None], ww)[0]
            if c.pend is not None:  # [t0, t0 + d] from the state at the transmission, [t0 + d, ta] from w at ta
                late = small_matmul(c.params["delay_dwell_row"][None], ww)[0] + _packed_dot(c.params["delay_K"], c.z0)
                dwell = jnp.where(c.pend, late, dwell)
            # under a signal the rows that count (`tables.significant_rows`), else all of them (today's figures)
            rows = c.params.get("cost_rows_env", c.params["cost_rows"])
            piece = _poly_integral(small_matmul(rows, ww), c.sig_hi) + jnp.where(c.dwell, dwell, 0.0)
        else:
            piece = _packed_dot(c.params["K_h"], c.z0)
            if c.pend is not None:  # the period holds a delayed update
                piece = jnp.where(c.pend, _packed_dot(c.params["delay_Kp"], c.z0), piece)
        # the last piece, to the horizon, comes from the probe
        return {"cost": st["cost"] + jnp.where(c.covered & ~c.final, c.scale[0] * piece, 0.0)}, pooled

    def rows(self, out, info):
        # the kernel's cost and the continuous baseline are both of the normalised condition z(0) / |z(0)|:
        # the ratio is formed from them (scale invariant: a condition of size 2^-996, whose cost underflows to
        # 0 in float64, keeps its ratio), the costs are then scaled by |z(0)|^2
        cn = np.asarray(out["cost"], float) + np.asarray(out["cost_end"], float)
        ccn = np.asarray(info["cost_continuous_normalised"], float)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ratio = np.where(ccn > 0, cn / np.where(ccn > 0, ccn, 1.0), np.nan)
            cost = cn * info["z0_norm2"]
            cc = ccn * info["z0_norm2"]
        return {"cost": cost, "cost_continuous": cc, "cost_ratio": ratio}


class Decay(Accumulator):
    """`decay_rate = (ln|x(H)| - ln|x(H/2)|) / (H/2)`, `x = (xp, xc)`: the convergence rate once the
    transient is over (negative: converging). `|x|` at H / 2 and H exactly (`Probes`), kept as logarithms
    (with the log-scale of the renormalised state), so no size of state overflows it."""

    name = "decay"
    control = True

    def rows(self, out, info):
        H = info["horizon"]
        with np.errstate(invalid="ignore"):  # a non-finite state (its own status): inf - inf is NaN
            return {"decay_rate": (np.asarray(out["lnx_end"], float) - np.asarray(out["lnx_half"], float)) / (H / 2)}


class Energy(Accumulator):
    """With a disturbance or noise (`jaxetc.environment`): `l2_x = int_0^H |xp|^2 dt`, `l2_w = int_0^H |w|^2 dt`
    (exact: forms of the plant's `(xp, uhat, a)` over each piece, as the cost), the empirical L2 gains
    `l2_gain = sqrt(l2_x / l2_w)` and `l2_gain_cost = sqrt(cost / l2_w)`, and `ultimate_bound`, the largest `|xp|` over
    `[H/2, H]` at the starts of the simulator's pieces and at `H` (pieces are at most `h` long and end at every
    transmission and every boundary of a held value: a lower bound on the supremum, sampled at least every `h`)."""

    name = "energy"
    control = True

    def init(self, N, dt, cfg):
        z = jnp.zeros((N,), dt)
        return {"l2x": z, "l2w": z, "ub": z}

    def on_step(self, st, pooled, c):
        p = c.params
        prods, _ = packed_products(small_matmul(p["Cw"], c.z0))
        ww = jnp.stack(prods)
        lx = _poly_integral(small_matmul(p["l2x_rows"], ww), c.sig_hi)
        lw = _poly_integral(small_matmul(p["l2w_rows"], ww), c.sig_hi)
        add = c.covered & ~c.final  # the last piece, to the horizon, in finish (from the probe's state)
        xp2 = small_matmul(p["xp_row"][None], ww)[0]
        late = c.covered & (c.t0 >= 0.5 * c.horizon)
        return {
            "l2x": st["l2x"] + jnp.where(add, lx, 0.0),
            "l2w": st["l2w"] + jnp.where(add, lw, 0.0),
            "ub": jnp.where(late, jnp.maximum(st["ub"], xp2), st["ub"]),
        }, pooled

    def finish(self, res, p, cfg, horizon):
        from .parts import state_at

        ze, se = res["ze"], res["se"]  # the probe's: the last piece's start (read before Probes takes them)
        rho = jnp.clip(horizon - se[0], 0.0, p["h"])
        prods, _ = packed_products(small_matmul(p["Cw"], ze))
        ww = jnp.stack(prods)
        res["l2x"] = res["l2x"] + _poly_integral(small_matmul(p["l2x_rows"], ww), rho / p["h"])
        res["l2w"] = res["l2w"] + _poly_integral(small_matmul(p["l2w_rows"], ww), rho / p["h"])
        zH = state_at(p["Wt"], p["R"], ze, rho, cfg.taylor)
        prods, _ = packed_products(small_matmul(p["Cw"], zH))
        res["ub"] = jnp.maximum(res["ub"], small_matmul(p["xp_row"][None], jnp.stack(prods))[0])
        return res

    def rows(self, out, info):
        lx, lw = np.asarray(out["l2x"], float), np.asarray(out["l2w"], float)
        cost = np.asarray(out["cost"], float) + np.asarray(out["cost_end"], float)
        with np.errstate(invalid="ignore", divide="ignore"):
            pos = lw > 0
            return {
                "l2_x": lx,
                "l2_w": lw,
                "l2_gain": np.where(pos, np.sqrt(np.maximum(lx, 0.0) / np.where(pos, lw, 1.0)), np.nan),
                "l2_gain_cost": np.where(pos, np.sqrt(np.maximum(cost, 0.0) / np.where(pos, lw, 1.0)), np.nan),
                "ultimate_bound": np.sqrt(np.asarray(out["ub"], float)),
            }


class Bursts(Accumulator):
    """With a disturbance or noise (`jaxetc.environment`): `bursts`, the count of inter-transmission times below
    `burst_below` seconds (`HybridSystem.burst_below`), per condition: where a relative rule without a dwell time
    loses its positive minimum time between transmissions under noise (Borgers and Heemels, IEEE TAC 59(10), 2014)."""

    name = "bursts"

    def __init__(self, below: float):
        self.below = float(below)

    def init(self, N, dt, cfg):
        return {"bursts": jnp.zeros((N,), jnp.int64)}

    def on_transmission(self, st, pooled, c):
        short = c.ev & (c.n_before >= 1) & (c.t_ev - c.t_last < self.below)
        return {"bursts": st["bursts"] + short}, pooled

    def rows(self, out, info):
        return {"bursts": np.asarray(out["bursts"], np.int64)}


class Losses(Accumulator):
    """With lost packets (`jaxetc.channel`): `lost`, the count of transmissions within the horizon whose packet was
    lost (the channel was used, `tau` reset, no held value changed), per condition; `n_events` counts them too."""

    name = "lost"

    def init(self, N, dt, cfg):
        return {"lost": jnp.zeros((N,), jnp.int64)}

    def on_transmission(self, st, pooled, c):
        return {"lost": st["lost"] + (c.ev & c.lost)}, pooled

    def rows(self, out, info):
        return {"lost": np.asarray(out["lost"], np.int64)}


def accumulators_for(
    first_events: int,
    histogram: bool,
    control: bool,
    nodes: int,
    env: bool = False,
    burst_below: float = 0.0,
    loss: bool = False,
) -> list:
    """The accumulators of a run, in the kernel's order (`Transmissions` first: the others read its count;
    `Energy` before `Probes`, whose finish takes the last piece's state)."""
    accs = [Transmissions(), Diagnostics()]
    if histogram:
        accs.append(PooledHistogram())
    if first_events:
        accs.append(FirstEvents(first_events, nodes))
    if loss:
        accs.append(Losses())
    if env:
        accs.append(Bursts(burst_below))
    if control:
        accs += ([Energy()] if env else []) + [Probes(), Cost(), Decay()]
    return accs
