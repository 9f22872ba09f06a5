"""The kernel: lanes of the hybrid model (5)-(6) advanced in lockstep, each with its own clock.

Rule (14) (`continuous`), jump priority on the boundary: no transmission while `tau < T`; at `tau = T` a
transmission at once if `phi = gamma^2 |e|^2 - eps1 |y|^2 >= 0`; otherwise at the first instant after
`T` where `phi >= 0`. After a transmission a lane makes one iteration that applies `exp(F T)` (so
`tau = T` is always on a step) and checks the step `[T, T + h]`; later iterations check steps
`[tau, tau + h]` with `exp(F h)`. The decentralised rule has no dwell time and resets per node.

Inside a step, between transmissions, `z(s) = sum_k s^k E_k z(0)` (`tables`), so the trigger function is
a power series in `sigma = s / h` whose coefficients are quadratic forms of the state at the step's start.
The kernel takes the polynomial of degree `degree` (the smallest of DEGREE_CHOICES whose tail is below
1e-15 of the series' size) and `delta`, a bound on `|phi - p|` on the step from that tail and from the
rounding of the coefficients. From one matrix product per step (`parts.trigger_poly`) it gets `p` in the
monomial and in the Bernstein basis:
- no crossing in the step where every Bernstein coefficient but the last is below `-delta` and the last,
  `p(1)`, is below 0 (`parts.bernstein_clear`);
- a crossing where `p(1) >= 0`: if the Bernstein coefficients change sign once, none within `delta` of 0,
  the step holds exactly one root (Descartes' rule for the Bernstein basis), found by safeguarded Newton
  (`parts.fast_roots`, error below 1e-12 s).
Any other step (a possible excursion above 0 between the ends, several roots, no convergence) goes to the
slow path (`parts.slow_roots`), on lanes compacted into a buffer of `capacity` lanes (a lane beyond it
waits one iteration, its state unchanged, no event lost or moved). What it cannot settle is counted in
`unresolved_scans`. The state at the transmission is the series of the flow (`parts.state_at`).

The trigger and the flow are homogeneous of degree 2 and 1: the host starts every lane from
`z(0) / |z(0)|` and the kernel renormalises a lane by a power of two (exact) when `|z|^2` leaves
[RESCALE_LO, RESCALE_HI] (`parts.rescale`, rare), which changes no event time and keeps numbers in range
for any horizon and any initial size (not for `decentralized`, whose absolute thresholds are not
homogeneous). The square of the state's scale, a power of two, is kept for the figures that need it
(cost, decay rate) in one (2, N) array `scale`: as a float (`scale[0]`: the cost's contributions, which
underflow harmlessly) and as its exponent (`scale[1]`: its logarithm for the decay rate, for any
horizon). Lane states are kept in few arrays: on XLA CPU each carried array costs a kernel of its own per
iteration.

A queue of `Nq` initial conditions runs on `N` lanes: a lane whose trajectory is finished writes its
figures out and takes the next condition (at most `refill` lanes per iteration), so that lanes do not wait
for the slowest of their batch (`sim/queue.py`: the lanes' state, their first values, the hand-in and the refill). The kernel runs in slices (`step(..., it_end)`): the host calls it until
every condition is done, reports progress and checks for Ctrl-C between slices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..status import Status
from . import parts
from .accumulators import FlowStep, SampledStep, Transmission
from .queue import Carry, Cfg, LaneQueue, Lanes

# the status codes the kernel writes, as Python ints (constants of the compiled step)
OK, NON_FINITE, MAX_STEPS, EVENTS_FULL = (
    int(s) for s in (Status.OK, Status.NON_FINITE, Status.MAX_STEPS, Status.EVENTS_FULL)
)

__all__ = ["Cfg", "Lanes", "Carry", "make_kernel", "TRACE_COUNT"]

# the loop over a queue stops after (rounds + 2) * max_steps * QUEUE_SLACK iterations whatever happens (the
# per-condition limit is `max_steps` of its own progress; iterations a lane waits for the slow path's
# buffer do not count there, so the loop's own bound leaves room for them)
QUEUE_SLACK = 4
TRACE_COUNT = {"n": 0}  # incremented each time a kernel step is traced (tests check no recompilation)


def make_kernel(cfg: Cfg):
    """`(init, step, finish)` for one configuration:
    - `init(p, z0, valid) -> carry` (z0: (Nq, nz) the queue, renormalised by the host);
    - `step(p, carry, z0, valid, horizon, max_steps, it_end, k_last) -> (carry, more, finished)`: iterations
      until every condition is done or the iteration count reaches `it_end`; whether there is more to do, and
      how many conditions are finished (for the host's loop over slices and its progress);
    - `finish(p, carry, z0, horizon) -> outputs`: the per-condition figures (dict of (Nq, ...) arrays) and the pooled ones.
    """
    dt = jnp.dtype(cfg.dtype)
    nz = cfg.nz
    cap = cfg.capacity
    deg = cfg.degree
    D1 = deg + 1
    queue = LaneQueue(cfg)  # the lanes' first state, the hand-in of finished conditions and the refill (sim/queue.py)
    accs = queue.accs
    nsym = nz * (nz + 1) // 2
    rnd = 4 * (nsym + D1) * jnp.finfo(dt).eps  # relative rounding of a Bernstein coefficient

    lo, hi = (2.0**-200, 2.0**200) if cfg.dtype == "float64" else (2.0**-20, 2.0**20)

    def renormalised(L: Lanes, z, active, eta=None):
        if not cfg.homogeneous:
            return dict(z=z) if eta is None else dict(z=z, eta=eta)
        if cfg.memory:
            z, scale, eta = parts.rescale(z, L.scale, active, lo, hi, eta)
            return dict(z=z, scale=scale, eta=eta)
        z, scale = parts.rescale(z, L.scale, active, lo, hi)
        return dict(z=z, scale=scale)

    def delivered(p, c: Carry, fire, nodes):
        """The nodes whose transmission arrives (all of them without lost packets, jaxetc.channel), the lanes'
        updated run of losses (a dict for `Lanes._replace`, empty when there is none) and the lanes whose
        transmission is lost (None without lost packets; `accumulators.Losses` counts them)."""
        if not cfg.loss:
            return nodes, {}, None
        L = c.lanes
        u = parts.loss_draw(L.key, c.acc[0]["n_ev"])
        lo = fire & (u < p["loss_p"])
        upd = {}
        if cfg.loss_max:
            lo = lo & (L.lost_run < cfg.loss_max)
            upd["lost_run"] = jnp.where(fire, jnp.where(lo, L.lost_run + 1, 0), L.lost_run)
        return nodes & ~lo[None], upd, lo

    def on_steps(c: Carry, step_ctx):
        """Every accumulator's view of one piece (lists, for `apply` to go on with, or to put back as tuples)."""
        acc, pooled = list(c.acc), list(c.pooled)
        for i, a in enumerate(accs):
            acc[i], pooled[i] = a.on_step(acc[i], pooled[i], step_ctx)
        return acc, pooled

    def apply(c: Carry, step_ctx, tr_ctx):
        acc, pooled = on_steps(c, step_ctx)
        tr = tr_ctx._replace(n_before=acc[0]["n_ev"], t_last=acc[0]["t_last"])
        for i, a in enumerate(accs):
            acc[i], pooled[i] = a.on_transmission(acc[i], pooled[i], tr)
        return tuple(acc), tuple(pooled)

    def flow_piece(p, L: Lanes, covered, s_len, t_end, final, horizon):
        """The accumulators' view of a piece in which no trigger is checked, from the lanes' `t` and `z`, `s_len`
        long (`dwell_boundary`, `env_sampled_body`)."""
        N = L.t.shape[0]
        no = jnp.zeros((N,), bool)
        return FlowStep(
            covered=covered,
            t0=L.t,
            z0=L.z,
            dwell=no,
            ta=L.t,
            za=L.z,
            sig_hi=jnp.where(covered, s_len / p["h"], 0.0),
            t_end=t_end,
            final=final,
            scale=L.scale,
            horizon=horizon,
            unresolved=jnp.zeros((N,), jnp.int64),
            loc_err=jnp.zeros((N,), dt),
            found=no,
            params=p,
        )

    # where the fast path's Newton starts from the root of p's quadratic part (parts.quadratic_start): under a signal
    # (env_body) and for rules without a dwell time, whose check starts at the transmission; there the trigger often
    # falls and then rises steeply within a step, and from the false position five steps left 155231 of 321945
    # checked steps of the decentralised rule unconverged (paper-21b, radius 25), against 2 from there: the slow
    # path's buffer then held the lanes back (1714 iterations over 5 s took 20488 with 1024 lanes, 32 in the
    # buffer), and a default run of 8192 conditions stopped 1366 at the step limit. Rule (14) and the dynamic rule
    # keep the false position (none of their nominal crossings is left unconverged; their figures stay bit-identical)
    quadratic_nominal = not cfg.dwell

    def localise(p, P, Bc, pa, pb, delta, stepl, cross, h, tol, r=None):
        """The crossings of a step's polynomials (`P` monomial, `Bc` Bernstein, `(nn, D1, N)`), in units of the step:
        per node its root (inf: none) and its error (s), their first, the lanes deferred for want of room in the
        slow path's buffer and the sub-intervals it left unresolved. A crossing step with one sign change of the
        Bernstein coefficients, none of them within `delta` of 0, holds exactly one root, found by Newton from the
        false position (the fast path; `r`: the step is `r h` long, which scales its error; with `r`, or for a rule
        without a dwell time, Newton starts from the root of p's quadratic part, `parts.quadratic_start`); a step
        where a crossing cannot be excluded, or whose crossing is not simple or not converged, goes to the slow
        path, on compacted lanes."""
        N = P.shape[-1]
        nn = P.shape[0]
        clear = parts.bernstein_clear(Bc, delta)
        sgn = Bc >= 0
        simple = (parts.rows_sum((sgn[:, 1:] != sgn[:, :-1]).astype(jnp.int32), 1) == 1) & ~parts.rows_any(
            jnp.abs(Bc[:, 1:deg]) <= delta[:, None], 1
        )
        sg, err_m = parts.fast_roots(P, pa, pb, h, quadratic=r is not None or quadratic_nominal)
        if r is not None:
            err_m = err_m * r[None]
        s_m = jnp.where(cross, sg, jnp.inf)
        slow = stepl & parts.rows_any((~cross & ~clear) | (cross & ~(simple & (err_m <= tol))), 0)
        idx = jnp.nonzero(slow, size=cap, fill_value=N)[0]

        def fast_path(_):
            return (
                jnp.full((nn, N), jnp.inf, dt),
                jnp.zeros((nn, N), dt),
                jnp.zeros((N,), bool),
                jnp.zeros((N,), jnp.int64),
            )

        s_sl, e_sl, proc, nofound = jax.lax.cond(
            jnp.any(slow), lambda _: parts.slow_roots(P, delta, p["SB"], idx, N, h, tol), fast_path, None
        )
        use_sl = proc[None]
        s_node = jnp.where(use_sl, s_sl, s_m)  # in units of the step
        e_node = jnp.where(use_sl, e_sl, jnp.where(cross, err_m, 0.0))
        return s_node, e_node, parts.rows_min(s_node, 0), slow & ~proc, nofound

    def sample_rule(p, L: Lanes, z, sample, k1):
        """A sampled rule at the sampling instant `k1` of the lanes `sample`, on their state `z` there: the nodes that
        transmit, the lanes that do, and the kmax counter's update (a transmission forced, by every node, kmax periods
        after the last)."""
        N = z.shape[-1]
        upd: dict = {}
        if cfg.always:
            return jnp.ones((1, N), bool), sample, upd
        nodes = parts.phi_at(p["Q"], p["off"][:, None], z) >= 0
        fire = sample & jnp.any(nodes, axis=0)
        if cfg.kmax:
            forced = sample & (k1 - L.k_tx >= cfg.kmax)
            nodes = nodes | forced[None]
            fire = fire | forced
            upd["k_tx"] = jnp.where(fire, k1, L.k_tx)
        return nodes, fire, upd

    def sampled_body(p, c: Carry, horizon, k_last):
        """Periodic and PETC: one period per iteration; `t = k h` exactly, the last sampling instant within
        the horizon `k_last h` (computed on the host)."""
        L = c.lanes
        h = p["h"]
        keep = 1.0 - p["reset"]
        active = ~L.done
        z = L.z
        pend = None
        if cfg.delay:  # a period that follows a delivered transmission holds its update, d after it
            pend = active & L.pend
            z1 = jnp.where(pend[None], p["delay_DT"] @ z, p["Phi_h"] @ z)
        else:
            z1 = p["Phi_h"] @ z
        k1 = L.k + 1
        t1 = k1.astype(dt) * h
        inside = active & (k1 <= k_last)
        nodes, fire, kmax_upd = sample_rule(p, L, z1, inside, k1)
        # a lost transmission used the channel but changed no held value
        sent, upd, lost = delivered(p, c, fire, nodes)
        upd.update(kmax_upd)
        # with a delay nothing changes at the sample: the update comes d later, within the next period
        zn = z1 if cfg.delay else jnp.where(fire[None], parts.jump(z1, sent, keep), z1)
        final = active & (k1 >= k_last + 1)  # this period holds the horizon (k_last h <= H < k1 h)
        ctx = SampledStep(
            covered=active, t0=L.t, z0=z, t_end=t1, final=final, scale=L.scale, horizon=horizon, params=p, pend=pend
        )
        acc, pooled = apply(c, ctx, Transmission(ev=fire, t_ev=t1, nodes=nodes, n_before=None, t_last=None, lost=lost))
        done = L.done | (active & (k1 >= k_last))
        if cfg.control:
            done = L.done | final  # the last period to the horizon is covered for the cost and decay rate
        move = active & ~final if cfg.control else active  # a lane's last period leaves its state at its start
        if cfg.delay:  # a lane that does not move keeps its state, and the update pending in it
            upd["pend"] = jnp.where(move, fire & parts.rows_any(sent, 0), L.pend)
        lanes = L._replace(
            k=jnp.where(move, k1, L.k),
            t=jnp.where(move, t1, L.t),
            done=done,
            **renormalised(L, jnp.where(move[None], zn, z), move),
            **upd,
        )
        return c._replace(lanes=lanes, acc=acc, pooled=pooled), active, active

    def flow_body(p, c: Carry, horizon):
        """Rule (14) and the decentralised rule: one step (after the dwell time, if due) per iteration."""
        L = c.lanes
        N = L.t.shape[0]
        Q = p["Q"]
        nn = Q.shape[0]
        off = p["off"][:, None]
        h = p["h"]
        T = p["T"]
        keep = 1.0 - p["reset"]
        # convergence of the localisation: 1e-12 s in float64 (the contract is 1e-10 s)
        tol = jnp.maximum(jnp.asarray(1e-12, dt), 64 * jnp.finfo(dt).eps * h)
        active = ~L.done
        z, t = L.z, L.t
        dwell = L.dwell & active
        if cfg.delay:  # after a delivered transmission the dwell time holds the update of the held values
            pend = dwell & L.pend
            zT = jnp.where(pend[None], p["delay_DT"] @ z, p["Phi_T"] @ z)
            za = jnp.where(dwell[None], zT, z)
        else:
            pend = None
            za = jnp.where(dwell[None], p["Phi_T"] @ z, z)  # start of the step to check
        zb = p["Phi_h"] @ za  # its end, h later
        ta = jnp.where(dwell, t + T, t)
        P, Bc, nrm2 = parts.trigger_poly(p["WB"], off, p["off_basis"], za, nn, D1)
        if cfg.memory:
            # a dynamic rule: psi = theta phi - eta with eta(sigma) = e^{-lam sigma h} eta_a + a form of za (in
            # WB): eta_a enters the polynomial as a per-lane multiple of e^{-lam sigma h}'s coefficients
            eta_a = jnp.where(dwell[None], L.eta * p["mem_decay_T"], L.eta)  # eta' = -lam eta inside the dwell
            P = P - eta_a[:, None, :] * p["mem_ex"][None, :, None]
            Bc = Bc - eta_a[:, None, :] * p["mem_exB"][None, :, None]
        pa = Bc[:, 0]
        pb = Bc[:, deg]
        # at tau = T (dwell lanes), or at the start of a regular step: transmit at once if phi >= 0 (jump
        # priority on the boundary)
        at_a = active & parts.rows_any(pa >= 0, 0)
        stepl = active & ~at_a
        cross = pb >= 0  # (nn, N)
        # |phi_q - p_q| <= delta on the step: the series' tail and the rounding of the coefficients
        delta = (p["tail"][:, None] + rnd * p["rsum"][:, None]) * nrm2[None] + rnd * off
        if cfg.memory:
            delta = delta + (p["mem_tail"] + rnd * p["mem_rsum"]) * jnp.abs(eta_a)
        s_node, e_node, s_ev, deferred, nofound = localise(p, P, Bc, pa, pb, delta, stepl, cross, h, tol)
        found = stepl & ~deferred & jnp.isfinite(s_ev)
        s_safe = jnp.where(found, s_ev, 0.0) * h
        first_node = s_node <= s_ev[None]
        fire = at_a | found
        fire_t = jnp.where(at_a, ta, ta + s_safe)
        nodes = jnp.where(at_a[None], pa >= 0, first_node)
        adv = stepl & ~deferred & ~found
        z_star = parts.state_at(p["Wt"], p["R"], za, s_safe, cfg.taylor)
        # a lost transmission used the channel (tau resets) but changed no held value (e kept)
        sent, upd, lost = delivered(p, c, fire, nodes)
        if cfg.delay:  # nothing changes at the transmission: the update comes d later, inside the dwell time
            zj = jnp.where(at_a[None], za, z_star)
            pend_next = jnp.where(fire, parts.rows_any(sent, 0), L.pend & deferred)
        else:
            zj = parts.jump(jnp.where(at_a[None], za, z_star), sent, keep)
        in_h = fire_t <= horizon
        z_next = jnp.where(fire[None], zj, jnp.where(adv[None], zb, z))
        eta_next = None
        if cfg.memory:
            # eta at the step's end: e^{-lam h} eta_a + za' K za (Van Loan, exact); at a crossing inside the step
            # the identity eta = theta phi(z) - psi at the crossing; unchanged by the transmission itself
            prods, _ = parts.packed_products(za)
            eta_b = p["mem_decay_h"] * eta_a + parts.small_matmul(p["mem_K"], jnp.stack(prods))
            sg_ev = jnp.broadcast_to(jnp.where(found, s_ev, 0.0)[None], (nn, N))
            eta_ev = p["mem_theta"] * parts.phi_at(Q, off, z_star) - parts.horner(P, sg_ev)[0]
            eta_fire = jnp.where(at_a[None], eta_a, eta_ev)
            eta_next = jnp.where(fire[None], eta_fire, jnp.where(adv[None], eta_b, L.eta))
        t_next = jnp.where(fire, fire_t, jnp.where(adv, ta + h, t))
        covered = active & ~deferred
        final = covered & ((fire & ~in_h) | (t_next >= horizon))
        le = parts.rows_min(jnp.where(first_node, e_node, jnp.inf), 0)
        sig_hi = jnp.where(fire, jnp.where(at_a, 0.0, s_ev), 1.0)
        t_end = jnp.where(fire, fire_t, ta + h)
        ctx = FlowStep(
            covered=covered,
            t0=t,
            z0=z,
            dwell=dwell & covered,
            ta=ta,
            za=za,
            sig_hi=jnp.where(covered, sig_hi, 0.0),
            t_end=t_end,
            final=final,
            scale=L.scale,
            horizon=horizon,
            unresolved=nofound,
            loc_err=le,
            found=found & in_h,
            params=p,
            pend=None if pend is None else pend & covered,
        )
        ev = fire & in_h
        acc, pooled = apply(
            c, ctx, Transmission(ev=ev, t_ev=fire_t, nodes=nodes, n_before=None, t_last=None, lost=lost)
        )
        move = active & ~final if cfg.control else active  # a lane's last piece leaves its state at its start
        if cfg.delay:  # a lane that does not move keeps its state, and the update pending in it
            upd["pend"] = jnp.where(move, pend_next, L.pend)
        lanes = L._replace(
            t=jnp.where(move, t_next, t),
            dwell=jnp.where(active, (fire & cfg.dwell) | (dwell & deferred), L.dwell),
            done=L.done | (active & ((fire & ~in_h) | (t_next >= horizon))),
            **renormalised(
                L,
                jnp.where(move[None], z_next, z),
                move,
                None if eta_next is None else jnp.where(move[None], eta_next, L.eta),
            ),
            **upd,
        )
        # a lane that waited for the slow path's buffer made no progress: it does not count against its steps
        return c._replace(lanes=lanes, acc=acc, pooled=pooled), active, covered

    def env_signal(p, L: Lanes, name: str):
        """The next boundary (N,) of a held signal of the environment, or None."""
        kind = getattr(cfg, f"env_{name}")
        if not kind:
            return None
        j = getattr(L, f"j{name}")
        return parts.held_boundary(kind, j, p[f"env_{name}_hold"], p[f"env_{name}_at"], p[f"env_{name}_width"], dt)

    def env_jumps(p, L: Lanes, z, moved, t_next, tbs):
        """The held values whose boundary the lanes `moved` reached (`t_next >= tb`) take the next interval's
        values; a held noise shifts the error the trigger reads, `e_y -= dv`. Returns `z` and the new indices."""
        upd = {}
        for name, stream in (("w", 1), ("v", 2)):
            kind = getattr(cfg, f"env_{name}")
            if not kind:
                continue
            j = getattr(L, f"j{name}")
            hit = moved & (t_next >= tbs[name])
            idx = getattr(cfg, f"env_{name}_idx")
            new = parts.held_values(
                kind,
                parts.stream_key(L.key, stream),
                j + 1,
                len(idx),
                p[f"env_{name}_std"],
                p[f"env_{name}_at"],
                p[f"env_{name}_width"],
                dt,
            )
            # only the rows that change are written (in place), not the whole state rebuilt row by row
            for q, i in enumerate(idx):
                if name == "v":  # e_y = y_hat - (y + v)
                    ey = cfg.env_ey[q]
                    z = z.at[ey].set(jnp.where(hit, z[ey] - p["env_v_cvh"][q] * (new[q] - z[i]), z[ey]))
                z = z.at[i].set(jnp.where(hit, new[q], z[i]))
            upd[f"j{name}"] = jnp.where(hit, j + 1, j)
        return z, upd

    def dwell_boundary(p, c: Carry, horizon):
        """The first piece of an iteration under a held signal with a dwell time: a lane inside the dwell time whose
        next boundary of a held value (or delayed update) comes before the dwell time ends flows to it, its held
        values change there, and the iteration goes on from there (`env_body`). The trigger is not checked inside
        the dwell time, so such a piece needs no polynomial: it is the piece `env_body` would make of it, computed as
        that one is (the same series, the same jumps, the same accumulators), in the same iteration as the next."""
        L = c.lanes
        N = L.t.shape[0]
        h = p["h"]
        active = ~L.done
        z, t = L.z, L.t
        tbs = {k: env_signal(p, L, k) for k in ("w", "v")}
        tp = t + h
        for v in tbs.values():
            if v is not None:
                tp = jnp.minimum(tp, v)
        if cfg.env_delay:
            tp = jnp.minimum(tp, L.t_up)
        # the piece env_body would make, wholly inside the dwell time and before the horizon
        pre = active & (t < L.t_dw) & (tp <= L.t_dw) & (tp < horizon)
        s_len = jnp.maximum(tp - t, 0.0)
        pre, s_len, tp = parts.materialise((pre, s_len, tp), h)  # once, not in every row that reads them
        z_end = parts.state_at(p["Wt"], p["R"], z, s_len, cfg.taylor)
        upd = {}
        if cfg.env_delay:
            due = pre & (tp >= L.t_up)
            z_end = jnp.where(due[None], z_end + L.dz, z_end)
            upd["t_up"] = jnp.where(due, jnp.inf, L.t_up)
        if cfg.memory:  # eta' = -lam eta inside the dwell time
            upd["eta"] = jnp.where(pre[None], L.eta * jnp.exp(-p["mem_lam"] * s_len)[None], L.eta)
        acc, pooled = on_steps(c, flow_piece(p, L, pre, s_len, tp, jnp.zeros((N,), bool), horizon))
        z_new, jupd = env_jumps(p, L, jnp.where(pre[None], z_end, z), pre, tp, tbs)
        lanes = L._replace(t=jnp.where(pre, tp, t), z=z_new, **upd, **jupd)
        return c._replace(lanes=lanes, acc=tuple(acc), pooled=tuple(pooled))

    def env_body(p, c: Carry, horizon):
        """With a disturbance or noise (`jaxetc.environment`): one piece per iteration, ending at the step's end `h`
        or at the next boundary of a held value, whichever comes first (and, for a dynamic rule, at the end of the
        dwell time); a piece that holds the end of the dwell time is checked from there on (the polynomial shifted
        to it, `parts.taylor_shift`), so the dwell time costs no piece of its own. The flow is
        the series of the augmented loop (`parts.state_at`); outside the dwell time the trigger's polynomial on the
        piece is that of the step rescaled to it (`p(r sigma)`, `r` the piece over `h`), with its own Bernstein
        coefficients; the localisation is the flow kernel's (fast path, slow path). With a dwell time, a hold short
        against it or a delay (`cfg.env_pre`), a piece inside the dwell time that ends at a boundary comes first, in
        the same iteration (`dwell_boundary`)."""
        if cfg.dwell and cfg.env_pre:
            c = dwell_boundary(p, c, horizon)
        L = c.lanes
        N = L.t.shape[0]
        Q = p["Q"]
        nn = Q.shape[0]
        off = p["off"][:, None]
        h = p["h"]
        T = p["T"]
        keep = 1.0 - p["reset"]
        tol = jnp.maximum(jnp.asarray(1e-12, dt), 64 * jnp.finfo(dt).eps * h)
        active = ~L.done
        z, t = L.z, L.t
        tbs = {k: env_signal(p, L, k) for k in ("w", "v")}
        te = t + h
        for v in tbs.values():
            if v is not None:
                te = jnp.minimum(te, v)
        in_dw = jnp.zeros((N,), bool)
        merged = cfg.dwell and not cfg.memory
        if cfg.dwell:
            in_dw = active & (t < L.t_dw)
            if not merged:  # a dynamic rule's memory flows otherwise inside the dwell time: a piece ends there
                te = jnp.where(in_dw, jnp.minimum(te, L.t_dw), te)
        if cfg.env_delay:  # the update of the held values, d after a transmission (within the dwell), ends a piece
            te = jnp.minimum(te, L.t_up)
        s_len = jnp.maximum(te - t, 0.0)
        r = s_len / h
        # the trigger is checked on [s0, s_len] of the piece: a piece that starts inside the dwell time runs on
        # past its end (to the step's end or a boundary) and is checked from the dwell time's end on (s0 > 0)
        s0 = jnp.zeros_like(t)
        whole = in_dw
        if merged:
            whole = in_dw & (L.t_dw >= te)  # the piece lies inside the dwell time
            s0 = jnp.where(in_dw & ~whole, L.t_dw - t, 0.0)
        rc = (s_len - s0) / h  # the checked part over h
        # the lane's piece computed once, not in every row and coefficient that reads it (parts.materialise)
        te, s_len, r, s0, rc, in_dw, whole = parts.materialise((te, s_len, r, s0, rc, in_dw, whole), h)
        prods, nrm2 = parts.packed_products(z)
        P = (p["WM"] @ jnp.stack(prods)).reshape(nn, D1, N) - off[:, :, None] * p["off_basis"][0][None, :, None]
        if cfg.memory:
            P = P - L.eta[:, None, :] * p["mem_ex"][None, :, None]

        def powers(x):  # (D1, N): x^0 .. x^deg, for the coefficients of p(x sigma)
            xp = [jnp.ones_like(x)]
            for _ in range(deg):
                xp.append(xp[-1] * x)
            return jnp.stack(xp)[None]

        if merged:
            # |the shift's rounding| on the checked part (below): at most 4 D1 eps sum_k |c_k| r^k, with
            # C(k, j) alpha^(k-j) beta^j summing to (alpha + beta)^k = r^k <= 1 over j
            shift_err = jnp.where(s0 > 0, 4 * D1 * jnp.finfo(dt).eps * parts.rows_sum(jnp.abs(P) * powers(r), 1), 0.0)
            P = parts.taylor_shift(P, s0 / h)  # p(alpha + x) in sigma = s / h, alpha = s0 / h (exact where s0 = 0)
        P = P * powers(rc)  # p(rc sigma): the checked part in its own sigma in [0, 1]
        Bc = jnp.stack([parts.small_matmul(p["Bmat"], P[q]) for q in range(nn)])
        pa = Bc[:, 0]
        pb = Bc[:, deg]
        check = active & ~whole
        at_a = check & parts.rows_any(pa >= 0, 0)
        stepl = check & ~at_a
        cross = pb >= 0
        # |phi - p| on the piece: the series' tail, the rounding of the monomial coefficients, of their rescaling
        # and of the Bernstein product (a row of the Bernstein matrix sums to at most D1)
        eps = jnp.finfo(dt).eps
        delta = (p["tail"][:, None] + D1 * rnd * p["rsum_m"][:, None]) * nrm2[None] + D1 * rnd * off
        delta = delta + 4 * D1 * eps * parts.rows_sum(jnp.abs(P), 1)
        if cfg.memory:
            delta = delta + (p["mem_tail"] + D1 * rnd * p["mem_rsum"]) * jnp.abs(L.eta)
        if merged:
            delta = delta + shift_err
        # the fast path's error in seconds of the checked part (rc h long)
        s_node, e_node, s_ev, deferred, nofound = localise(p, P, Bc, pa, pb, delta, stepl, cross, h, tol, rc)
        found = stepl & ~deferred & jnp.isfinite(s_ev)
        s_off = s0 + jnp.where(found, s_ev, 0.0) * (s_len - s0)  # seconds into the piece
        first_node = s_node <= s_ev[None]
        fire = at_a | found
        fire_t = t + s_off
        nodes = jnp.where(at_a[None], pa >= 0, first_node)
        adv = active & ~deferred & ~fire  # the piece covered to its end (the dwell time's pieces too)
        # what the lane does, once (XLA CPU would recompute these chains in every row of the selects below)
        found, fire, adv, at_a, s_off, fire_t, deferred, nodes = parts.materialise(
            (found, fire, adv, at_a, s_off, fire_t, deferred, nodes), h
        )
        # one series per lane: to the transmission where it fires, else to the piece's end (z_star, z_end: the
        # same array, read only where each applies)
        z_star = z_end = parts.state_at(p["Wt"], p["R"], z, jnp.where(fire, s_off, s_len), cfg.taylor)
        sent, upd, lost = delivered(p, c, fire, nodes)
        in_h = fire_t <= horizon
        if cfg.env_delay:
            # the update at t_k + d: e <- e - e(t_k) on the components sent (y_hat, u_hat take the values sampled at
            # t_k; the trigger is not checked then, within the dwell time); nothing changes at the transmission
            due = adv & (te >= L.t_up)
            z_end = jnp.where(due[None], z_end + L.dz, z_end)
            got = fire & parts.rows_any(sent, 0)
            z_next = jnp.where(fire[None], z_star, jnp.where(adv[None], z_end, z))
        else:
            z_next = jnp.where(fire[None], parts.jump(z_star, sent, keep), jnp.where(adv[None], z_end, z))
        t_next = jnp.where(fire, fire_t, jnp.where(adv, te, t))
        eta_next = None
        if cfg.memory:
            # eta = theta phi - psi at the crossing or the piece's end; within the dwell time eta' = -lam eta
            sg_ev = jnp.broadcast_to(jnp.where(found, s_ev, 1.0)[None], (nn, N))
            zz = jnp.where(found[None], z_star, z_end)
            eta_f = p["mem_theta"] * parts.phi_at(Q, off, zz) - parts.horner(P, sg_ev)[0]
            eta_d = L.eta * jnp.exp(-p["mem_lam"] * s_len)[None]
            eta_adv = jnp.where(in_dw[None], eta_d, eta_f)
            eta_next = jnp.where(at_a[None], L.eta, jnp.where((found | adv)[None], eta_adv, L.eta))
        covered = active & ~deferred
        final = covered & ((fire & ~in_h) | (t_next >= horizon))
        le = parts.rows_min(jnp.where(first_node, e_node, jnp.inf), 0)
        t_end = jnp.where(fire, fire_t, te)
        covered, final, t_next, t_end, in_h = parts.materialise((covered, final, t_next, t_end, in_h), h)
        ctx = FlowStep(
            covered=covered,
            t0=t,
            z0=z,
            dwell=jnp.zeros((N,), bool),
            ta=t,
            za=z,
            sig_hi=jnp.where(covered, jnp.where(fire, s_off, s_len) / h, 0.0),
            t_end=t_end,
            final=final,
            scale=L.scale,
            horizon=horizon,
            unresolved=nofound,
            loc_err=le,
            found=found & in_h,
            params=p,
        )
        ev = fire & in_h
        acc, pooled = apply(
            c, ctx, Transmission(ev=ev, t_ev=fire_t, nodes=nodes, n_before=None, t_last=None, lost=lost)
        )
        move = active & ~final if cfg.control else active
        z_new = jnp.where(move[None], z_next, z)
        z_new, jupd = env_jumps(p, L, z_new, move & (fire | adv), t_next, tbs)
        upd.update(jupd)
        if cfg.dwell:
            upd["t_dw"] = jnp.where(move & fire, fire_t + T, L.t_dw)
        if cfg.env_delay:
            t_up = jnp.where(due, jnp.inf, L.t_up)
            upd["t_up"] = jnp.where(move, jnp.where(got, fire_t + p["delay_d"], t_up), L.t_up)
            upd["dz"] = jnp.where((move & got)[None], parts.jump(z_star, sent, keep) - z_star, L.dz)
        if eta_next is not None:
            upd["eta"] = jnp.where(move[None], eta_next, L.eta)
        lanes = L._replace(
            t=jnp.where(move, t_next, t),
            z=z_new,
            done=L.done | (active & ((fire & ~in_h) | (t_next >= horizon))),
            **upd,
        )
        return c._replace(lanes=lanes, acc=acc, pooled=pooled), active, covered

    def env_sampled_body(p, c: Carry, horizon):
        """A sampled rule (periodic, PETC, a rule with `h`) under a disturbance or noise: one piece per iteration,
        ending at the series' step `h`, at the next boundary of a held value or at the next sampling instant
        `(k + 1) period` (formed as the sampled kernel forms it), whichever comes first. At a piece's end the held
        values that change there change first (the signals are right-continuous); at a sampling instant the rule is
        then checked on that state, as the sampled kernel checks it."""
        L = c.lanes
        h = p["h"]
        keep = 1.0 - p["reset"]
        active = ~L.done
        z, t = L.z, L.t
        tbs = {k: env_signal(p, L, k) for k in ("w", "v")}
        k1 = L.k + 1
        ts = k1.astype(dt) * p["period"]
        te = jnp.minimum(t + h, ts)
        for v in tbs.values():
            if v is not None:
                te = jnp.minimum(te, v)
        if cfg.env_delay:  # the update of the held values, d after a transmission, ends a piece too
            te = jnp.minimum(te, L.t_up)
        s_len = jnp.maximum(te - t, 0.0)
        z_end = parts.state_at(p["Wt"], p["R"], z, s_len, cfg.taylor)
        dl_upd = {}
        if cfg.env_delay:  # e <- e - e(t_k) on the components sent: y_hat, u_hat take the values sampled at t_k
            due = active & (te >= L.t_up)
            z_end = jnp.where(due[None], z_end + L.dz, z_end)
        covered = active
        final = covered & (te >= horizon)
        move = active & ~final if cfg.control else active  # a lane's last piece leaves its state at its start
        # the held values that change at the piece's end, then the rule at a sampling instant within the horizon
        zb, jupd = env_jumps(p, L, z_end, active, te, tbs)
        sample = active & (te >= ts) & (ts <= horizon)
        nodes, fire, kmax_upd = sample_rule(p, L, zb, sample, k1)
        sent, upd, lost = delivered(p, c, fire, nodes)
        upd.update(kmax_upd)
        ctx = flow_piece(p, L, covered, s_len, te, final, horizon)
        acc, pooled = apply(c, ctx, Transmission(ev=fire, t_ev=ts, nodes=nodes, n_before=None, t_last=None, lost=lost))
        if cfg.env_delay:  # nothing changes at the sample: the update comes d later, within the period
            got = fire & parts.rows_any(sent, 0)
            z_next = zb
            t_up = jnp.where(due, jnp.inf, L.t_up)
            dl_upd["t_up"] = jnp.where(move, jnp.where(got, ts + p["delay_d"], t_up), L.t_up)
            dl_upd["dz"] = jnp.where((move & got)[None], parts.jump(zb, sent, keep) - zb, L.dz)
        else:
            z_next = jnp.where(fire[None], parts.jump(zb, sent, keep), zb)
        upd.update(dl_upd)
        upd.update({k: jnp.where(move, v, getattr(L, k)) for k, v in jupd.items()})
        lanes = L._replace(
            k=jnp.where(move & sample, k1, L.k),
            t=jnp.where(move, te, t),
            z=jnp.where(move[None], z_next, z),
            done=L.done | (active & (te >= horizon)),
            **upd,
        )
        return c._replace(lanes=lanes, acc=acc, pooled=pooled), active, covered

    def step(p, c: Carry, z0, valid, horizon, max_steps, it_end, k_last):
        TRACE_COUNT["n"] += 1
        Nq, N, refill = queue.sizes(z0)
        fresh = None
        if refill:  # what a lane starts a new condition with
            fresh = queue.init(p, z0[:N], jnp.ones((N,), bool))
            fresh = fresh._replace(lanes=fresh.lanes._replace(steps=jnp.zeros((N,), jnp.int64)))

        def body(c):
            if refill:
                # lanes whose condition ended in the last iteration hand it in and take the next one first:
                # the figures are read from the carried buffers, so XLA does not fuse (and recompute) this
                # iteration's updates into the hand-in
                # only in an iteration after which a lane has a condition to hand in (in most iterations none has:
                # the work of the hand-in is skipped, not only its effect)
                c = jax.lax.cond(
                    jnp.any(c.lanes.done & (c.lanes.ic < Nq)),
                    lambda c: queue.take_next(c, z0, valid, fresh.lanes, fresh.acc),
                    lambda c: c,
                    c,
                )
            if cfg.sampled:
                c, active, progressed = sampled_body(p, c, horizon, k_last)
            elif cfg.env_sampled:
                c, active, progressed = env_sampled_body(p, c, horizon)
            elif cfg.env:
                c, active, progressed = env_body(p, c, horizon)
            else:
                c, active, progressed = flow_body(p, c, horizon)
            L = c.lanes
            bad = active & ~parts.rows_all(jnp.isfinite(L.z), 0)
            if cfg.memory:  # a rule's internal variable beyond the dtype is a non-finite state too
                bad = bad | (active & ~parts.rows_all(jnp.isfinite(L.eta), 0))
            status = jnp.where(bad, NON_FINITE, L.status)
            done = L.done | bad
            if refill:
                steps = L.steps + progressed  # the condition's own steps, whatever its batch (not the waits)
                over = active & ~done & (steps >= max_steps)  # MAX_STEPS when written out
                L = L._replace(status=jnp.where(over, MAX_STEPS, status), done=done | over, steps=steps)
                return c._replace(lanes=L, it=c.it + 1)
            return c._replace(lanes=L._replace(status=status, done=done), it=c.it + 1)

        def cond(c):
            return more_to_do(c, Nq, N, refill, max_steps) & (c.it < it_end)

        c = jax.lax.while_loop(cond, body, c)
        return (c,) + pending(c, z0, max_steps)

    def more_to_do(c: Carry, Nq, N, refill, max_steps):
        """A lane still running or a condition still queued, within the loop's own bound on iterations."""
        if refill:
            return jnp.any(~c.lanes.done | (c.lanes.ic < Nq)) & (c.it < (Nq // N + 2) * max_steps * QUEUE_SLACK)
        return jnp.any(~c.lanes.done) & (c.it < max_steps)

    def pending(c: Carry, z0, max_steps):
        """Whether the kernel has more to do (the host's loop over slices), and how many conditions are
        finished (lanes that are done, padding included, without a queue)."""
        Nq, N, refill = queue.sizes(z0)
        more = more_to_do(c, Nq, N, refill, max_steps)
        if refill:
            return more, c.finished + jnp.sum(c.lanes.done & (c.lanes.ic < Nq))
        return more, jnp.sum(c.lanes.done)

    def finish(p, c: Carry, z0, horizon):
        Nq, N, refill = queue.sizes(z0)
        per = {}
        if refill:
            c = queue.flush(c, jnp.arange(N), c.lanes.ic)  # anything left (only after the step limit)
            lay, rows = queue.layout(queue.gathered(c, jnp.arange(N)))
            for _i, k, g, off, r, shp in lay:
                per[k] = c.results[g][off : off + r].reshape(shp + (Nq,))
            status = c.results["int32"][rows["int32"] - 1]
        else:
            for v in queue.gathered(c, jnp.arange(N)):
                per.update(v)
            status = jnp.where(~c.lanes.done, MAX_STEPS, c.lanes.status)
        if cfg.max_events:
            status = jnp.where((status == OK) & (per["n_ev"] > cfg.max_events), EVENTS_FULL, status)
        per["status"] = status
        for a in accs:
            per = a.finish(per, p, cfg, horizon)
        per = {k: (v.T if v.ndim == 2 else v) for k, v in per.items()}  # conditions first, for the host
        pooled = {}
        for pl in c.pooled:
            pooled.update(pl)
        return {"per": per, "pooled": pooled, "iterations": c.it}

    return queue.init, step, finish
