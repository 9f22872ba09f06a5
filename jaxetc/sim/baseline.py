"""The continuous-feedback baseline under a disturbance or noise (`HybridSystem.cost_continuous`).

The same controller fed back continuously (`y_hat = y + v`, `u_hat = Cc xc` at all times: the kernel's
`e = y_hat - (y + v)` is 0 throughout), driven by the same signals as the event-triggered run, drawn from the
same counter-based keys (`jaxetc.environment`, common random numbers): the flowing part `f = (x, a)` of the
augmented loop obeys `f' = Mc f` with `Mc` the columns `(x, a)` of `Augmented.AB`, and at each boundary of a
held value (the same instants for every condition: `environment.boundary`) the held states take the next
interval's values (`parts.held_values`, the kernel's draws). Over a piece of length `s` from `f`, the cost's
integral is `f' K(s) f` and the state at its end `expm(Mc s) f` (Van Loan, `tables.van_loan`, exact for the linear
flow: no step-size error), `K` for the cost form the kernel uses (`params["Qc"]`, `xp' Q xp + uhat' R uhat` of
the true state) restricted to `e = 0`. One `lax.scan` over the pieces, vectorised over a block of `BLOCK`
conditions; the blocks run one after the other on each device (`lax.map`), the devices side by side (`pmap`)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import channel, environment
from . import jaxconf, parts, tables

__all__ = ["continuous_cost", "pieces"]


def pieces(env: environment.Environment, horizon: float, longest: float) -> tuple[np.ndarray, dict]:
    """The pieces of `[0, horizon]` between the instants where a held value of `env` changes, a gap longer than
    `longest` split into equal parts: their lengths (m,), and per signal (`"w"`, `"v"`) the interval index (m,) each
    held value takes at the end of a piece, -1 where it does not change there."""
    marks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, sig in (("w", env.disturbance), ("v", env.noise)):
        term = None if sig is None else sig.held
        if term is None:
            continue
        j0 = environment.first_interval(term)
        if term.random:  # boundary(j) = (j + 1) hold, as the kernel forms it
            hold = term.get("hold")
            j = np.arange(j0, int(np.ceil(horizon / hold)) + 1)
            b = (j + 1).astype(float) * hold
        else:
            j = np.arange(j0, 2)
            b = np.array([environment.boundary(term, int(k)) for k in j], float)
        keep = b < horizon
        marks[name] = (b[keep], j[keep] + 1)
    times = np.unique(np.concatenate([[0.0, float(horizon)], *(b for b, _ in marks.values())]))
    gaps = np.diff(times)
    parts_ = np.maximum(1, np.ceil(gaps / longest)).astype(np.int64)  # sub-pieces per gap
    lens = np.repeat(gaps / parts_, parts_)
    last = np.cumsum(parts_) - 1  # the sub-piece that ends at times[1:]
    new = {}
    for name, (b, jn) in marks.items():
        col = np.full(lens.size, -1, np.int64)
        col[last[np.searchsorted(times, b) - 1]] = jn
        new[name] = col
    return lens, new


def continuous_cost(
    system, queue: np.ndarray, horizon: float, devices: int = 1, timing: dict | None = None
) -> np.ndarray:
    """The continuous-feedback cost over `[0, horizon]` per condition, from the kernel's queue rows `queue`
    (`HybridSystem.queue_rows`: the initial states `(x, e, a)` with the environment's first draws, and the
    conditions' keys as the last `channel.KEY_PARTS` columns), on `devices` devices. `timing`: a dict to which
    the seconds spent compiling are added (`"compile_s"`: the run's throughput leaves them out, as the kernel's)."""
    jaxconf.configure()  # once, before the first array (a no-op after that)
    aug, env = system.aug, system.env
    nx, nz, na = system.nx, system.nz, aug.na
    cols = np.r_[0:nx, nz : nz + na]
    Mc = aug.AB[:, cols]
    Qf = np.asarray(system.params["Qc"], float)[np.ix_(cols, cols)]
    # pieces at most 1 / |Mc| long: Van Loan's block exponential stays well conditioned (over a long piece of a
    # stable loop, expm(-Mc' s) would overflow)
    longest = 1.0 / max(float(np.linalg.norm(Mc, 2)), 1e-300)
    lens, new = pieces(env, horizon, longest)
    lens, which = np.unique(lens, return_inverse=True)
    tabs = [tables.van_loan(Mc, Qf, float(s)) for s in lens]
    Phi = np.stack([t[0] for t in tabs])
    K = np.stack([t[1] for t in tabs])
    queue = np.asarray(queue, float)
    f0 = queue[:, cols].T
    kparts = queue[:, -channel.KEY_PARTS :].T
    held = []  # (name, stream, f-indices of the held states, model inputs)
    for name, sig, idx, stream, nd in (
        ("w", env.disturbance, aug.w_idx, environment.STREAM_W, aug.nw),
        ("v", env.noise, aug.v_idx, environment.STREAM_V, aug.nv),
    ):
        if name not in new:
            continue
        term = sig.held
        model = (
            term.get("std") if term.random else term.get("amp"),
            term.get("at"),
            term.get("width"),
        )
        held.append((name, stream, tuple(int(i) - nz + nx for i in idx), nd, term.kind, model))
    xs = (which.astype(np.int64),) + tuple(new[name] for name, *_ in held)
    # blocks of BLOCK conditions (the scan's state stays in cache; every condition is computed in a block of the
    # same shape, so its cost does not depend on the chunk or the devices), spread over the devices
    ndev = max(1, int(devices))
    N = f0.shape[1]
    nblk = -(-N // BLOCK)
    per = -(-nblk // ndev)  # blocks per device
    tot = per * ndev * BLOCK

    def blocks(a):  # (r, N) -> (ndev, per, r, BLOCK), padded with zeros (finished with the padding)
        a = np.concatenate([a, np.zeros((a.shape[0], tot - N), a.dtype)], axis=1)
        return a.reshape(a.shape[0], ndev, per, BLOCK).transpose(1, 2, 0, 3)

    args = (jnp.asarray(Phi), jnp.asarray(K), blocks(f0), blocks(kparts), xs)
    key = (tuple(held), ndev, tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(args)))
    fn = _COMPILED.get(key)
    if fn is None:  # compiled ahead of time, so that its time is known
        t0 = time.perf_counter()
        fn = _COMPILED[key] = _scan(tuple(held), ndev).lower(*args).compile()
        if timing is not None:
            timing["compile_s"] = timing.get("compile_s", 0.0) + time.perf_counter() - t0
    return np.asarray(fn(*args)).reshape(-1)[:N]


_COMPILED: dict = {}  # (signals, devices, shapes) -> the compiled scan


BLOCK = 512  # conditions per block of the baseline's scan


def _scan(held: tuple, ndev: int):
    """The scan for one set of held signals (their kinds, indices and models are constants), over the blocks of
    conditions of each device (`lax.map`), on `ndev` devices (`jax.pmap`, as the kernel); compiled once per set of
    signals, devices and shapes by `continuous_cost` (`_COMPILED`)."""

    def run(Phi, K, f0, kparts, xs):
        dt = f0.dtype
        key = parts.lane_keys(kparts)
        N = f0.shape[1]

        def body(carry, x):
            f, cost = carry
            i = x[0]
            # written out as elementwise chains (`parts.small_matmul`): a dot this small is a kernel of its own
            cost = cost + parts.rows_sum(f * parts.small_matmul(K[i], f), 0)
            f = parts.small_matmul(Phi[i], f)
            for (_name, stream, fidx, nd, kind, (std, at, width)), jn in zip(held, x[1:]):
                vals = parts.held_values(
                    kind, parts.stream_key(key, stream), jnp.full((N,), jnp.maximum(jn, 0)), nd, std, at, width, dt
                )
                for q, r in enumerate(fidx):
                    f = f.at[r].set(jnp.where(jn >= 0, vals[q], f[r]))
            return (f, cost), None

        (_, cost), _ = jax.lax.scan(body, (f0, jnp.zeros((N,), dt)), xs)
        return cost

    def per_device(Phi, K, f0b, kb, xs):
        return jax.lax.map(lambda fk: run(Phi, K, fk[0], fk[1], xs), (f0b, kb))

    return jax.pmap(per_device, in_axes=(None, None, 0, 0, None))
