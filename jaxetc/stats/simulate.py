"""One trajectory: its transmissions, its control figures, and its states sampled on a grid.

`simulate(design, z0)` runs the kernel on one lane (the same engine as the Monte Carlo runs) and returns
the transmission times, the status, the cost, its continuous-feedback baseline and the decay rate. With
`dt`, the states are also reconstructed on a uniform grid and at every transmission, exactly, on the host:
`z(t) = expm(F (t - t_k)) z_k+` from the state after the last transmission `t_k` (`scipy.linalg.expm`),
with the reset of each transmission (for the decentralised rule, of the node that transmitted).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import checks
from ..errors import InputError
from ..sim.system import HybridSystem
from ..status import STATUS
from .driver import monte_carlo

__all__ = ["simulate", "SimulationResult", "TRAJECTORY_COLUMNS"]

MAX_GRID_POINTS = 10_000_000
# the figures of a disturbance or noise (sim.accumulators.Energy's and Bursts')
ROBUSTNESS = ("l2_x", "l2_w", "l2_gain", "l2_gain_cost", "ultimate_bound", "bursts")


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """One trajectory: transmission times within the horizon, a status, the control figures and, when
    asked for, the sampled states (`trajectory`: dict of arrays, columns `TRAJECTORY_COLUMNS`)."""

    event_times: np.ndarray
    status: str
    horizon: float
    mode: str
    T: float
    n_events: int
    unresolved_scans: int
    cost: float = math.nan
    cost_continuous: float = math.nan
    decay_rate: float = math.nan
    cost_ratio: float = math.nan  # cost / cost_continuous, formed scale free (see sim.accumulators.Cost)
    trajectory: dict | None = None
    guarantee: dict | None = None
    # the figures of a disturbance or noise (jaxetc.environment): ROBUSTNESS
    robustness: dict | None = None
    # with lost packets (jaxetc.channel): the transmissions within the horizon whose packet was lost (None: no loss)
    n_lost: int | None = None

    @property
    def inter_event_times(self) -> np.ndarray:
        return np.diff(self.event_times)

    def to_dict(self) -> dict:
        d = {
            "event_times": self.event_times.tolist(),
            "inter_event_times": self.inter_event_times.tolist(),
            "status": self.status,
            "horizon": self.horizon,
            "mode": self.mode,
            "T": self.T,
            "n_events": self.n_events,
            "unresolved_scans": self.unresolved_scans,
            "cost": self.cost,
            "cost_continuous": self.cost_continuous,
            "cost_ratio": self.cost_ratio,
            "decay_rate": self.decay_rate,
        }
        if self.n_lost is not None:
            d["lost"] = self.n_lost
        if self.robustness is not None:
            d.update(self.robustness)
        if self.guarantee is not None:
            d["guarantee"] = self.guarantee
        if self.trajectory is not None:
            d["trajectory"] = {k: np.asarray(v).tolist() for k, v in self.trajectory.items()}
        return d

    def to_csv(self, path) -> None:
        """The sampled trajectory as CSV (one row a time point; `transmission` = 1 at a transmission; with lost
        packets `lost` = 1 at a transmission whose packet was lost)."""
        import csv
        import io

        from ..outputs import write_text

        if self.trajectory is None:
            raise InputError("csv: this trajectory was not sampled (pass dt)")
        tr = self.trajectory
        cols = [k for k in tr if k != "columns"]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        head = []
        for k in cols:
            v = np.asarray(tr[k])
            head += [k] if v.ndim == 1 else [f"{k}_{j}" for j in range(v.shape[1])]
        w.writerow(head)
        n = len(tr["t"])
        for i in range(n):
            row = []
            for k in cols:
                v = np.asarray(tr[k])[i]
                row += [repr(float(v))] if np.ndim(v) == 0 else [repr(float(x)) for x in v]
            w.writerow(row)
        write_text(path, buf.getvalue())

    def plot(self, path=None, title=None):
        """The plant state, the held input and the transmission instants, beside the inter-transmission
        times (the paper's Figure 2)."""
        from ..plots import trajectory

        return trajectory(self, path, title)


# and "lost" with lost packets, "w" and "v" under a disturbance and a noise, "eta" for a dynamic rule
TRAJECTORY_COLUMNS = ("t", "transmission", "xp", "xc", "y", "uhat", "e", "norm_z")


def _boundaries(system: HybridSystem, seed: int, horizon: float) -> list:
    """The boundaries of the held values within the horizon (`jaxetc.environment`): `(t, idx, values, shift)` each,
    the kernel state's entries `idx` taking `values` and the error the trigger reads moving by `shift` (noise)."""
    from .. import channel, environment

    env, aug = system.env, system.aug
    out: list = []
    if env is None or aug is None:
        return out
    key = channel.condition_key(seed, 0)
    for sig, idx, stream, nd, name in (
        (env.disturbance, aug.w_idx, environment.STREAM_W, aug.nw, "w"),
        (env.noise, aug.v_idx, environment.STREAM_V, aug.nv, "v"),
    ):
        t = None if sig is None else sig.held
        if t is None:
            continue
        sk = environment.stream_key(key, stream)
        j = environment.first_interval(t)
        old = np.array([environment.held_value(t, sk, j, i, nd) for i in range(nd)])
        while True:
            tb = environment.boundary(t, j)
            if not tb <= horizon:
                break
            j += 1
            new = np.array([environment.held_value(t, sk, j, i, nd) for i in range(nd)])
            shift = np.zeros(nd)
            if name == "v":
                a0 = system.nz
                shift = -np.array([aug.Cv[i, idx[i] - a0] for i in range(nd)]) * (new - old)
            out.append((tb, idx, new, shift))
            old = new
    out.sort(key=lambda b: b[0])
    return out


def _sample(system: HybridSystem, z0, events, nodes, horizon, dt, lost=None, seed: int = 0):
    """The states on the grid 0, dt, 2 dt, ... <= horizon and at each transmission (after its reset); with a
    disturbance or noise the kernel's augmented state, its held values changed at their boundaries (the columns `w`
    and `v` added, `e` and `y` the true ones, `y_hat - y` and `C xp`)."""
    import scipy.linalg

    from ..model import closed_loop

    design = system.design
    cl = closed_loop(design.plant, design.controller)
    F = cl.flow_matrix if system.aug is None else system.aug.F
    nx = system.nx
    n = design.plant.n  # x = (xp, xc); xc is empty for a static gain
    mask = system.reset_mask()  # (nodes, nz)
    grid = np.arange(0.0, horizon + 0.5 * dt, dt)
    grid = grid[grid <= horizon * (1 + 1e-12)]
    times = np.concatenate([grid, events])
    is_ev = np.concatenate([np.zeros(grid.size, bool), np.ones(events.size, bool)])
    order = np.lexsort((~is_ev, times))  # at a tie the transmission first (both rows: the state after it)
    times, is_ev = times[order], is_ev[order]
    # the states after each transmission (with a delay: at it, not reset, and a breakpoint d later at the update)
    z0 = np.asarray(z0, float)
    if system.aug is not None:  # (x, e - v(0), a(0)), as the kernel starts
        z0 = system.queue_rows(z0[None], np.ones(1), np.array([0]), seed)[0, : system.nk]
    bnd = _boundaries(system, seed, horizon)
    tk = [0.0]
    bz, bt = [z0], [0.0]  # the breakpoints of the flow: transmissions, boundaries, delayed updates
    d = system.delay
    # the delayed update: nominally a matrix from the state at the transmission (flow over d included,
    # sim.tables); under a signal, whose held values may change within d, `e -= e(t_k)` on the sent components
    # at t_k + d (as the kernel's env_body)
    J = None if d is None or system.aug is not None else np.asarray(system.params["delay_J"], float)
    pending: list = []  # under a signal: the update (t_k + d, its change of the state) still to come
    z = z0
    ib = 0

    def held_changes(upto, inclusive):
        """Apply the boundaries and a delayed update before `upto` (at it too when `inclusive`), in time order: a
        transmission at a boundary comes after it, as the kernel's (a noise's change can make the trigger fire at
        once there); an update at a boundary before the boundary's change (both add to the state)."""
        nonlocal z, ib

        def due(tn):
            return tn < upto or (inclusive and tn <= upto)

        while True:
            tb = bnd[ib][0] if ib < len(bnd) else math.inf
            if pending and pending[0][0] <= tb and due(pending[0][0]):
                tu, dz = pending.pop()
                z = scipy.linalg.expm(F * (tu - bt[-1])) @ z + dz
                bz.append(z.copy())
                bt.append(tu)
                continue
            if not due(tb):
                return
            tb, idx, new, shift = bnd[ib]
            z = scipy.linalg.expm(F * (tb - bt[-1])) @ z
            z[idx] = new
            z[nx : nx + system.ny] += shift
            bz.append(z.copy())
            bt.append(tb)
            ib += 1

    for i, te in enumerate(events):
        held_changes(te, True)
        z = scipy.linalg.expm(F * (te - bt[-1])) @ z
        bits = 0 if lost is not None and lost[i] else (int(nodes[i]) if nodes is not None else 1)
        zr = z
        for q in range(mask.shape[0]):  # the reset of the transmitting nodes' error
            if bits >> q & 1:
                zr = zr * (1 - mask[q])
        if d is None:
            z = zr
        elif J is None and bits:  # under a signal: nothing changes at the transmission, the update d later
            pending.append((te + d, zr - z))
        bz.append(z)
        bt.append(te)
        tk.append(te)
        if J is not None and bits:  # d later the held values take the values sampled at te
            z = J @ z
            bz.append(z)
            bt.append(te + d)
    held_changes(horizon, True)
    b_index = np.searchsorted(np.asarray(bt), times, side="right") - 1  # the last breakpoint at or before each point
    Z = np.empty((times.size, system.nk))
    for j, (t, k) in enumerate(zip(times, b_index)):
        s = t - bt[k]
        Z[j] = bz[k] if s == 0 else scipy.linalg.expm(F * s) @ bz[k]
    wv = {}
    if system.aug is not None:  # the signals, and the true e = y_hat - y (the trigger reads y_hat - (y + v))
        a = Z[:, system.nz :]
        wv = {"w": a @ system.aug.Cw.T, "v": a @ system.aug.Cv.T}
        Z = Z[:, : system.nz].copy()
        Z[:, nx : nx + system.ny] += wv["v"]
    xp, xc = Z[:, :n], Z[:, n:nx]
    e = Z[:, nx:]
    y = xp @ design.plant.C.T
    # K (y + e_y) for a static gain; Cc xc + e_u
    uhat = Z @ cl.Cu.T if cl.static else xc @ cl.Cu[:, n:nx].T + e[:, system.ny :]
    out = {
        "t": times,
        "transmission": is_ev.astype(int),
        **({"lost": _lost_rows(is_ev, order, events.size, grid.size, lost)} if system.loss is not None else {}),
        "xp": xp,
        "xc": xc,
        "y": y,
        "uhat": uhat,
        "e": e,
        "norm_z": np.linalg.norm(Z, axis=1),
        **({"w": wv["w"]} if system.env is not None and system.env.disturbance is not None else {}),
        **({"v": wv["v"]} if system.env is not None and system.env.noise is not None else {}),
    }
    if system.memory is not None:
        out["eta"] = _eta(system, F, bz, bt, tk, times)
    return out


def _lost_rows(is_ev, order, n_events: int, n_grid: int, lost) -> np.ndarray:
    """The trajectory's `lost` column: 1 on the row of a transmission whose packet was lost (`order` sorts the grid
    points, then the transmissions, into the rows)."""
    flag = np.concatenate(
        [np.zeros(n_grid, bool), np.zeros(n_events, bool) if lost is None else np.asarray(lost, bool)]
    )
    return (flag[order] & is_ev).astype(int)


def _eta(system: HybridSystem, F, bz, bt, tk, times) -> np.ndarray:
    """A dynamic rule's `eta` (one column a node) at `times`, exactly on the host, over the breakpoints of the flow
    (`bt`, the states `bz` just after them: transmissions `tk`, delayed updates, a signal's boundaries): within
    `T` of a transmission (and of t = 0) `eta` decays, `eta' = -lam eta`; past it `eta(b + s) = e^{-lam s} eta(b)
    + z' (filtered Gramian of S over s) z`, `z` the state at `b` (`sim.tables.filtered_gramian`, Van Loan); a
    transmission leaves it."""
    import scipy.linalg

    from ..sim.tables import filtered_gramian

    mem = system.memory
    assert mem is not None
    T = system.T
    tk = np.asarray(tk, float)

    def flow(b, zb, eta_b, s):
        """eta at `b + s` from `eta_b` at the breakpoint `b` (state `zb`), no breakpoint in between."""
        end = tk[np.searchsorted(tk, b, side="right") - 1] + T  # the dwell time's end after the last transmission
        if b + s <= end:
            return eta_b * math.exp(-mem.lam * s)
        a = max(end - b, 0.0)  # the decay up to the dwell's end, then the slack filtered in
        za = zb if a == 0 else scipy.linalg.expm(F * a) @ zb
        r = s - a
        quad = np.array([za @ filtered_gramian(F, S, mem.lam, r) @ za for S in mem.S])
        return eta_b * math.exp(-mem.lam * s) + quad

    eta = [np.full(len(mem.S), mem.eta0, float)]
    for k in range(1, len(bt)):
        eta.append(flow(bt[k - 1], bz[k - 1], eta[k - 1], bt[k] - bt[k - 1]))
    b_index = np.searchsorted(np.asarray(bt), times, side="right") - 1
    return np.array([flow(bt[k], bz[k], eta[k], t - bt[k]) for t, k in zip(times, b_index)])


def simulate(
    design,
    z0,
    horizon: float = 20.0,
    mode: str | None = None,
    h: float | None = None,
    sigma=None,
    eps=None,
    max_events: int = 200_000,
    dtype: str = "float64",
    max_steps: int | None = None,
    dt: float | None = None,
    cost_q=None,
    cost_r=None,
    loss=None,
    seed: int = 0,
    delay=None,
    disturbance=None,
    noise=None,
) -> SimulationResult:
    """Simulate one trajectory from `z0 = (x(0), e(0))`, `tau(0) = 0`: its transmissions, its cost (`cost_q`,
    `cost_r` as in `monte_carlo`), decay rate and, with `dt`, its states on a grid of step `dt` seconds. `loss`
    (`jaxetc.channel`): lost packets, drawn for condition 0 of `seed`; `delay`: a constant delay (s) of the held
    values' updates; `disturbance`, `noise`: the signals of `jaxetc.environment`, drawn for condition 0 of `seed`."""
    from ..environment import parse_environment

    # given signals, zero ones included, are the run's (over the design document's environment)
    env = parse_environment(disturbance, noise, explicit=True) if disturbance is not None or noise is not None else None
    system = (
        design
        if isinstance(design, HybridSystem)
        else HybridSystem.from_design(
            design, mode, h, sigma, eps, cost_q=cost_q, cost_r=cost_r, loss=loss, delay=delay, env=env
        )
    )
    if (loss is not None or delay is not None or env is not None) and isinstance(design, HybridSystem):
        raise InputError(
            "loss, delay, disturbance, noise: give them to HybridSystem.from_design (this system is built already)"
        )
    horizon = checks.positive_number(horizon, "horizon", unit=" (seconds)")
    z = checks.initial_conditions(z0, system.nz)
    if z.shape[0] != 1:
        raise InputError(f"z0: expected one initial condition, got {z.shape[0]}")
    checks.initial_size(float(np.max(np.abs(z))), system.homogeneous, system.kind, "z0", dtype)
    max_events = checks.positive_int(max_events, "max_events", maximum=checks.MAX_FIRST_EVENTS)
    if dt is not None:
        dt = checks.positive_number(dt, "dt", unit=" (seconds)")
        if horizon / dt > MAX_GRID_POINTS:
            raise InputError(
                f"dt: {horizon / dt:.3g} grid points over {horizon:g} s; at most {MAX_GRID_POINTS:,} (a larger dt)"
            )
    r = monte_carlo(
        system,
        z0=z,
        horizon=horizon,
        dtype=dtype,
        first_events=max_events,
        max_steps=max_steps,
        devices=1,
        cost=True,
        seed=seed,
    )
    rows = r.rows
    n = int(rows["n_events"][0])
    ev = np.asarray(rows["first_events"][0, : min(n, max_events)], dtype=np.float64)
    nodes = rows.get("first_nodes")
    traj = None
    if dt is not None:
        if n > max_events:
            raise InputError(f"dt: the trajectory has {n} transmissions, more than max_events = {max_events}; raise it")
        from ..channel import lost_mask

        lost = lost_mask(system.loss, seed, 0, ev.size)
        traj = _sample(system, z[0], ev, None if nodes is None else nodes[0, : ev.size], horizon, dt, lost, seed)
    T = system.T if system.rule.uses_dwell else (system.h if system.rule.always else 0.0)
    rob = None
    if system.env is not None:
        rob = {k: (int if k == "bursts" else float)(rows[k][0]) for k in ROBUSTNESS if k in rows}
    return SimulationResult(
        event_times=ev,
        status=STATUS[int(rows["status"][0])],
        horizon=horizon,
        mode=system.kind,
        T=T,
        n_events=n,
        unresolved_scans=int(rows["unresolved_scans"][0]),
        cost=float(rows["cost"][0]),
        cost_continuous=float(rows["cost_continuous"][0]),
        cost_ratio=float(rows["cost_ratio"][0]),
        decay_rate=float(rows["decay_rate"][0]),
        trajectory=traj,
        robustness=rob,
        n_lost=int(rows["lost"][0]) if "lost" in rows else None,
    )
