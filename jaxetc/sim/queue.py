"""The lanes' state and the kernel's queue of initial conditions (moved out of `loop.make_kernel`).

`Cfg` is a kernel's static configuration, `Lanes` the evolving state of the lanes, `Carry` the loop's carry. A
queue of `Nq` initial conditions runs on `N` lanes (`Cfg.lanes`; 0: one lane per condition): a lane whose
trajectory is finished writes its figures out (`flush`, one scatter per dtype into `Carry.results`, laid out by
`layout`) and takes the next condition (`take_next`, at most `Cfg.refill` lanes per iteration), so that lanes do
not wait for the slowest of their batch. `LaneQueue` holds these pieces for one configuration; the kernel's bodies
(`loop.make_kernel`) only advance the lanes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..status import Status
from . import parts
from .accumulators import accumulators_for

__all__ = ["Cfg", "Lanes", "Carry", "LaneQueue"]

MAX_STEPS = int(Status.MAX_STEPS)


@dataclasses.dataclass(frozen=True)
class Cfg:
    """The static configuration of a kernel (one compilation each)."""

    kind: str  # the rule's kind (for the cache key and messages; the kernel reads the flags below)
    nz: int
    nx: int
    n_nodes: int
    taylor: int
    degree: int
    homogeneous: bool
    sampled: bool
    dwell: bool  # the rule's dwell time after each transmission (rule (14))
    always: bool  # a sampled rule that transmits at every sample (time-triggered)
    memory: bool  # a dynamic rule: an internal variable eta per node (rules.Memory), in the lanes' state
    capacity: int  # lanes of the slow path's buffer
    max_events: int  # 0: no buffer of transmission times
    histogram: bool  # pool all inter-transmission times into a log-binned histogram (a scatter per step)
    control: bool  # cost and decay rate (the state's scale, the probes at H / 2 and H)
    dtype: str
    lanes: int = 0  # lanes that run a longer queue of initial conditions (0: one lane per condition)
    refill: int = 16  # at most this many lanes take a new condition per iteration
    loss: bool = False  # lost packets (jaxetc.channel): each lane carries its condition's key
    loss_max: int = 0  # at most this many consecutive losses (0: no limit)
    kmax: int = 0  # a sampled rule's transmission forced kmax periods after the last (0: none)
    delay: bool = False  # a constant delay: the held values are updated d after a transmission (jaxetc.channel)
    # a disturbance and noise (jaxetc.environment): the kernel's pieces (`loop.env_body`); the held models of w and v
    # ("" none; gauss, uniform, step, pulse), the indices of their held values in z, the components of e_y in z, and
    # the hold interval at t = 0
    env: bool = False
    env_w: str = ""
    env_v: str = ""
    env_w_idx: tuple = ()
    env_v_idx: tuple = ()
    env_ey: tuple = ()
    env_j0: tuple = (0, 0)
    env_pre: bool = False  # an iteration's first piece inside the dwell time (loop.dwell_boundary; run.PRE_HOLD)
    env_sampled: bool = False  # a sampled rule under the environment: checked where a piece ends at a k period
    env_delay: bool = False  # a constant delay under the environment: the update is a piece's end (loop.env_body)
    burst_below: float = 0.0  # the environment's count of inter-transmission times below this (s; accumulators.Bursts)

    @property
    def keyed(self) -> bool:
        """Lanes carry their condition's key (lost packets, the environment's draws)."""
        return self.loss or self.env

    def accumulators(self):
        return accumulators_for(
            self.max_events, self.histogram, self.control, self.n_nodes, self.env, self.burst_below, self.loss
        )


class Lanes(NamedTuple):
    """The evolving state of the lanes."""

    z: jax.Array  # (nz, N): the state (x, e), lane-minor, renormalised
    t: jax.Array  # (N,): its time
    k: jax.Array  # (N,): sampled schemes: t = k h exactly
    dwell: jax.Array  # (N,) bool: the next iteration first applies the dwell time T
    done: jax.Array  # (N,) bool: the lane's trajectory is finished
    status: jax.Array  # (N,) int32
    # the optional parts are None where unused (Any: the kernel's code reads them only where they are set)
    scale: Any  # (2, N): the square of the state's scale (a power of two) and its exponent (control only)
    steps: Any  # (N,): iterations of the current condition (queue only)
    ic: Any  # (N,): the condition each lane runs (queue only)
    eta: Any = None  # (nn, N): a dynamic rule's internal variable (renormalised with z; memory only)
    key: Any = None  # (N,) uint64: the condition's key for its losses (jaxetc.channel; loss only)
    lost_run: Any = None  # (N,) int32: consecutive losses so far (loss with a limit only)
    k_tx: Any = None  # (N,) int64: the sample index of the last transmission (kmax only)
    pend: Any = None  # (N,) bool: the lane's dwell time holds the delayed update of its last transmission (delay only)
    jw: Any = None  # (N,) int64: the hold interval of the disturbance's held value (env with a held w only)
    jv: Any = None  # (N,) int64: the same for the noise (env with a held v only)
    t_dw: Any = None  # (N,): the end of the dwell time (env with a dwell time only: the dwell is split into pieces)
    t_up: Any = None  # (N,): when the held values take the last transmission's values (inf: none; env_delay only)
    dz: Any = None  # (nz, N): the change of z the update makes, -e(t_k) on the components sent (env_delay only)


class Carry(NamedTuple):
    lanes: Lanes
    acc: tuple  # one lane state (dict) per accumulator
    pooled: tuple  # one pooled state (dict) per accumulator
    results: Any  # per-condition results (queue only, else None): one (rows, Nq) buffer per dtype
    next: Any  # the next condition of the queue (queue only, else None)
    finished: jax.Array  # conditions finished (progress)
    it: jax.Array  # iterations


class LaneQueue:
    """The queue of one kernel configuration: the lanes' first state, the layout of the per-condition results, their
    hand-in and the refill of finished lanes."""

    def __init__(self, cfg: Cfg):
        self.cfg = cfg
        self.dt = jnp.dtype(cfg.dtype)
        self.nz = cfg.nz
        self.accs = cfg.accumulators()
        self.n_mem = cfg.n_nodes if cfg.memory else 0  # the queue's columns: z, then eta(0), then the loss key's parts

    def sizes(self, z0):
        Nq = z0.shape[0]
        N = min(self.cfg.lanes, Nq) if self.cfg.lanes else Nq
        return Nq, N, N < Nq

    def init(self, p, z0, valid) -> Carry:
        Nq, N, refill = self.sizes(z0)
        zeros = jnp.zeros((N,), self.dt)
        lanes = Lanes(
            z=z0[:N, : self.nz].astype(self.dt).T,
            eta=z0[:N, self.nz : self.nz + self.n_mem].astype(self.dt).T if self.cfg.memory else None,
            key=parts.lane_keys(z0[:N, self.nz + self.n_mem :].T) if self.cfg.keyed else None,
            lost_run=jnp.zeros((N,), jnp.int32) if self.cfg.loss and self.cfg.loss_max else None,
            k_tx=jnp.zeros((N,), jnp.int64) if self.cfg.kmax else None,
            pend=jnp.zeros((N,), bool) if self.cfg.delay else None,
            jw=jnp.full((N,), self.cfg.env_j0[0], jnp.int64) if self.cfg.env_w else None,
            jv=jnp.full((N,), self.cfg.env_j0[1], jnp.int64) if self.cfg.env_v else None,
            # tau(0) = 0: the dwell time holds from the start (as the flow kernel's first dwell)
            t_dw=zeros + p["T"] if self.cfg.env and self.cfg.dwell else None,
            t_up=zeros + jnp.inf if self.cfg.env_delay else None,
            dz=jnp.zeros((self.nz, N), self.dt) if self.cfg.env_delay else None,
            t=zeros,
            k=jnp.zeros((N,), jnp.int64),
            dwell=jnp.full((N,), self.cfg.dwell),
            done=~valid[:N],
            status=jnp.zeros((N,), jnp.int32),
            scale=jnp.stack([zeros + 1.0, zeros]) if self.cfg.control else None,
            steps=jnp.zeros((N,), jnp.int64) if refill else None,
            ic=jnp.arange(N) if refill else None,
        )
        acc = tuple(a.init(N, self.dt, self.cfg) for a in self.accs)
        pooled = tuple(a.pooled_init(self.dt) for a in self.accs)
        c = Carry(
            lanes=lanes,
            acc=acc,
            pooled=pooled,
            results=None,
            next=jnp.asarray(N, jnp.int64) if refill else None,
            finished=jnp.asarray(0, jnp.int64),
            it=jnp.asarray(0, jnp.int64),
        )
        if refill:
            _, rows = self.layout(self.gathered(c, jnp.arange(N)))
            c = c._replace(results={g: jnp.zeros((r, Nq), jnp.dtype(g)) for g, r in rows.items()})
        return c

    @staticmethod
    def layout(vals):
        """The static layout of the per-condition results (`vals`: what the accumulators hand in): for each
        dtype one (rows, Nq) buffer, and where each leaf sits in it (lane axis last everywhere)."""
        lay, rows = [], {}
        for i, st in enumerate(vals):
            for k, v in sorted(st.items()):  # sorted: the same whatever the order the dicts were built in
                g = jnp.dtype(v.dtype).name
                r = int(np.prod(v.shape[:-1], dtype=int))
                lay.append((i, k, g, rows.get(g, 0), r, v.shape[:-1]))
                rows[g] = rows.get(g, 0) + r
        rows["int32"] = rows.get("int32", 0) + 1  # the status, last row of the int32 buffer
        return lay, rows

    def gathered(self, c: Carry, lanes_idx):
        """Each accumulator's leaves at the lanes `lanes_idx`, as it hands them in (`write_out`), with the
        lanes' count of transmissions and their final state (a lane's last iteration leaves its state at
        the start of the piece that reaches the horizon)."""
        L = c.lanes
        lane = {
            "n_ev": c.acc[0]["n_ev"][lanes_idx],
            "z": L.z[:, lanes_idx],
            "t": L.t[lanes_idx],
            "scale": None if L.scale is None else L.scale[:, lanes_idx],
            # the last piece starts with a dwell time that holds a delayed update (delay only)
            "pend": None if L.pend is None else L.pend[lanes_idx],
        }
        return [a.write_out({k: v[..., lanes_idx] for k, v in s.items()}, lane) for a, s in zip(self.accs, c.acc)]

    def flush(self, c: Carry, lanes_idx, ics) -> Carry:
        """Write the figures of the lanes `lanes_idx` to the results of the conditions `ics` (an index Nq
        is dropped): one scatter per dtype."""
        L = c.lanes
        n = lanes_idx.shape[0]
        st = jnp.where(~L.done[lanes_idx], MAX_STEPS, L.status[lanes_idx])  # still running: step limit
        vals = self.gathered(c, lanes_idx)
        lay, rows = self.layout(vals)
        blocks: dict[str, list] = {g: [] for g in rows}
        for i, k, g, _off, r, _shp in lay:
            blocks[g].append(vals[i][k].reshape(r, n))
        blocks["int32"].append(st.astype(jnp.int32)[None])
        res = {g: c.results[g].at[:, ics].set(jnp.concatenate(b), mode="drop") for g, b in blocks.items()}
        return c._replace(results=res)

    def take_next(self, c: Carry, z0, valid, fresh_lanes, fresh_acc) -> Carry:
        """Lanes whose condition is finished (at most n_take of them) write it out and start the next one.
        Their fresh state is set by selects against a mask (no scatter per field)."""
        L = c.lanes
        Nq = z0.shape[0]
        N = L.t.shape[0]
        n_take = max(1, min(N, self.cfg.refill))
        fin = L.done & (L.ic < Nq)
        ridx = jnp.nonzero(fin, size=n_take, fill_value=N)[0]
        rv = ridx < N
        gi = jnp.minimum(ridx, N - 1)
        c = self.flush(c, gi, jnp.where(rv, L.ic[gi], Nq))
        new_ic = c.next + jnp.arange(n_take)
        has_new = rv & (new_ic < Nq)
        nic = jnp.where(has_new, new_ic, Nq)
        src = jnp.minimum(nic, Nq - 1)
        mask = jnp.zeros((N,), bool).at[ridx].set(True, mode="drop")
        upd = {
            f: jnp.where(mask, getattr(fresh_lanes, f), getattr(L, f))
            for f in (
                "t",
                "k",
                "dwell",
                "status",
                "steps",
                "scale",
                "lost_run",
                "k_tx",
                "pend",
                "jw",
                "jv",
                "t_dw",
                "t_up",
            )
            if getattr(L, f) is not None
        }
        lanes = L._replace(
            ic=L.ic.at[ridx].set(nic, mode="drop"),
            z=L.z.at[:, ridx].set(z0[src, : self.nz].astype(self.dt).T, mode="drop"),
            eta=L.eta.at[:, ridx].set(z0[src, self.nz : self.nz + self.n_mem].astype(self.dt).T, mode="drop")
            if self.cfg.memory
            else None,
            key=L.key.at[ridx].set(parts.lane_keys(z0[src, self.nz + self.n_mem :].T), mode="drop")
            if self.cfg.keyed
            else None,
            done=L.done.at[ridx].set(~(has_new & valid[src]), mode="drop"),
            **upd,
        )
        acc = tuple(a.refill(s, mask, f) for a, s, f in zip(self.accs, c.acc, fresh_acc))
        return c._replace(lanes=lanes, acc=acc, next=c.next + jnp.sum(rv), finished=c.finished + jnp.sum(rv))
