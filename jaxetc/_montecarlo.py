"""Monte Carlo statistics of inter-transmission times, computed as the simulation runs.

Definitions (per initial condition `i`, transmissions `t_1 < t_2 < ... < t_n` in `(0, horizon]`):
- inter-transmission times are `t_k - t_(k-1)`, `k >= 2`; the time to the first transmission `t_1`
  is reported apart (`t_first`), since it depends on `e(0)` rather than on the trigger;
- `tau_min`: the smallest inter-transmission time over all conditions;
- `tau_avg` (pooled): all intervals pooled, `sum_i (t_n - t_1) / sum_i (n_i - 1)`, with a 95%
  confidence interval for this ratio estimator (delta method over i.i.d. initial conditions);
- `tau_avg_per_ic`: the mean over conditions of each condition's own average, with a 95% t interval.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from ._errors import InputError
from ._sim import (HIST_BINS, STATUS, HybridSystem, check_horizon, check_z0, default_max_steps, get_kernel, hist_edges,
                   kernel_params, make_cfg, _check_dtype)

__all__ = ["monte_carlo", "MonteCarloResult", "sample_ball"]

DEFAULT_CHUNK = 1024  # lanes per device (the kernel's working set is O(chunk): 1024 keeps it in cache)
MIN_LANES = 256  # fewer lanes than this per device do not amortise the cost of an iteration
QUEUE_ROUNDS = 32  # a launch runs up to this many conditions per lane (memory O(chunk * QUEUE_ROUNDS))
QUANTILES = (0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 1.0)
_BLOCK = 65536  # initial conditions are drawn in blocks of this size, block b from the seed (seed, b)


def sample_ball(samples: int, dim: int, radius: float, seed: int = 0, start: int = 0) -> np.ndarray:
    """`samples` points uniform in the ball of `radius` in R^dim, reproducible for a seed.

    Point `i` depends only on `(seed, i)`: chunked runs and any chunk size give the same points.
    """
    samples = _check_count(samples, "samples")
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise InputError(f"radius: expected a positive number, got {radius!r}")
    out = np.empty((samples, dim))
    i = start
    end = start + samples
    while i < end:
        b = i // _BLOCK
        rng = np.random.default_rng([int(seed), int(b)])
        g = rng.standard_normal((_BLOCK, dim))
        u = rng.random(_BLOCK)
        lo = i - b * _BLOCK
        hi = min(_BLOCK, end - b * _BLOCK)
        gg = g[lo:hi]
        r = radius * u[lo:hi] ** (1.0 / dim)
        out[i - start: i - start + (hi - lo)] = gg / np.linalg.norm(gg, axis=1, keepdims=True) * r[:, None]
        i += hi - lo
    return out


_EXECUTABLES: dict = {}


def _compiled(kern, key, args):
    """Ahead-of-time compiled kernel for these shapes, and the compile time (0 when cached)."""
    if key in _EXECUTABLES:
        return _EXECUTABLES[key], 0.0
    t0 = time.perf_counter()
    exe = kern.lower(*args).compile()
    _EXECUTABLES[key] = exe
    return exe, time.perf_counter() - t0


def _check_count(n, what):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise InputError(f"{what}: expected a positive integer, got {n!r}")
    return int(n)


@dataclasses.dataclass
class MonteCarloResult:
    """Per-condition figures and pooled statistics of a Monte Carlo evaluation."""

    z0: np.ndarray | None
    n_events: np.ndarray
    t_first: np.ndarray
    t_last: np.ndarray
    iet_min: np.ndarray
    iet_max: np.ndarray
    status: np.ndarray
    unresolved: np.ndarray
    hist: np.ndarray
    horizon: float
    mode: str
    T: float
    h: float
    wall_s: float
    compile_s: float
    devices: int
    first_events: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    # --- per condition
    @property
    def samples(self) -> int:
        return int(self.n_events.size)

    @property
    def iet_mean(self) -> np.ndarray:
        m = self.n_events - 1
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(m > 0, (self.t_last - self.t_first) / np.maximum(m, 1), np.nan)

    # --- pooled
    @property
    def tau_min(self) -> float:
        ok = self.n_events >= 2
        return float(np.min(self.iet_min[ok])) if np.any(ok) else float("nan")

    @property
    def tau_max(self) -> float:
        ok = self.n_events >= 2
        return float(np.max(self.iet_max[ok])) if np.any(ok) else float("nan")

    def _pooled(self):
        m = np.maximum(self.n_events - 1, 0).astype(float)
        s = np.where(m > 0, self.t_last - self.t_first, 0.0)
        return s, m

    @property
    def tau_avg(self) -> float:
        s, m = self._pooled()
        return float(s.sum() / m.sum()) if m.sum() > 0 else float("nan")

    @property
    def tau_avg_ci(self) -> tuple[float, float]:
        """95% interval of the pooled ratio estimator `sum S_i / sum M_i` (delta method)."""
        s, m = self._pooled()
        n = s.size
        if n < 2 or m.sum() == 0:
            return (float("nan"), float("nan"))
        r = s.sum() / m.sum()
        d = s - r * m
        se = math.sqrt(np.sum(d * d) / (n * (n - 1))) / m.mean()
        return (float(r - 1.959963984540054 * se), float(r + 1.959963984540054 * se))

    @property
    def tau_avg_per_ic(self) -> float:
        v = self.iet_mean
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    @property
    def tau_avg_per_ic_ci(self) -> tuple[float, float]:
        from scipy import stats

        v = self.iet_mean
        v = v[np.isfinite(v)]
        if v.size < 2:
            return (float("nan"), float("nan"))
        q = stats.t.ppf(0.975, v.size - 1)
        se = v.std(ddof=1) / math.sqrt(v.size)
        return (float(v.mean() - q * se), float(v.mean() + q * se))

    @property
    def events_per_ic(self) -> float:
        return float(self.n_events.mean())

    @property
    def status_counts(self) -> dict:
        return {STATUS[int(k)]: int(c) for k, c in zip(*np.unique(self.status, return_counts=True))}

    def quantiles(self) -> dict:
        def q(v):
            v = v[np.isfinite(v)]
            return {f"{p:g}": (float(np.quantile(v, p)) if v.size else None) for p in QUANTILES}

        return {"iet_mean": q(self.iet_mean), "iet_min": q(np.where(self.n_events >= 2, self.iet_min, np.nan)),
                "events": q(self.n_events.astype(float)), "t_first": q(self.t_first)}

    @property
    def ic_seconds_per_s(self) -> float:
        return self.samples * self.horizon / self.wall_s if self.wall_s > 0 else float("nan")

    def to_dict(self) -> dict:
        lo, hi = self.tau_avg_ci
        lo2, hi2 = self.tau_avg_per_ic_ci
        d = {
            "samples": self.samples, "horizon": self.horizon, "mode": self.mode, "T": self.T, "h": self.h,
            "tau_min": self.tau_min, "tau_max": self.tau_max, "tau_avg": self.tau_avg, "tau_avg_ci": [lo, hi],
            "tau_avg_per_ic": self.tau_avg_per_ic, "tau_avg_per_ic_ci": [lo2, hi2],
            "events_per_ic": self.events_per_ic, "transmissions": int(self.n_events.sum()),
            "quantiles": self.quantiles(), "status_counts": self.status_counts,
            "unresolved_scans": int(self.unresolved.sum()),
            "wall_s": self.wall_s, "compile_s": self.compile_s, "devices": self.devices,
            "ic_seconds_per_s": self.ic_seconds_per_s,
        }
        if self.meta.get("pooled_histogram"):
            d["histogram"] = {"edges": "10**linspace(-8, 3, 221)", "counts_nonzero": {
                str(i): int(c) for i, c in enumerate(self.hist) if c}}
        d.update(self.meta)
        return d

    def to_csv(self, path) -> None:
        from ._document import atomic_write_text

        lines = ["ic,n_events,t_first,iet_min,iet_mean,iet_max,status,unresolved_scans" +
                 ("".join(f",z0_{j}" for j in range(self.z0.shape[1])) if self.z0 is not None else "")]
        mean = self.iet_mean
        for i in range(self.samples):
            row = [str(i), str(int(self.n_events[i])), f"{self.t_first[i]:.17g}",
                   f"{self.iet_min[i]:.17g}" if self.n_events[i] >= 2 else "", f"{mean[i]:.17g}" if np.isfinite(mean[i]) else "",
                   f"{self.iet_max[i]:.17g}" if self.n_events[i] >= 2 else "", STATUS[int(self.status[i])].split(";")[0],
                   str(int(self.unresolved[i]))]
            if self.z0 is not None:
                row += [f"{v:.17g}" for v in self.z0[i]]
            lines.append(",".join(row))
        atomic_write_text(path, "\n".join(lines) + "\n")

    def plot_histogram(self, path=None, title=None):
        """Histogram (log-spaced bins) of all inter-transmission times pooled, and of the per-condition
        average inter-transmission times."""
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        edges = hist_edges()
        nz = np.nonzero(self.hist)[0]
        ax = axes[0]
        if nz.size:
            lo, hi = max(nz[0] - 2, 0), min(nz[-1] + 3, self.hist.size)
            ax.stairs(self.hist[lo:hi], edges[lo:hi + 1], fill=True, alpha=0.7)
            ax.set_xscale("log")
        else:
            ax.text(0.5, 0.5, "pooled histogram not computed\n(monte_carlo(..., histogram=True))",
                    ha="center", va="center", transform=ax.transAxes)
        if self.T > 0:
            ax.axvline(self.T, color="C3", ls="--", lw=1, label=f"T = {self.T:.4g}")
        ax.axvline(self.tau_avg, color="k", lw=1, label=f"tau_avg = {self.tau_avg:.4g}")
        ax.set_xlabel("inter-transmission time (s)")
        ax.set_ylabel("count (all intervals pooled)")
        ax.legend(fontsize=8)
        ax = axes[1]
        v = self.iet_mean[np.isfinite(self.iet_mean)]
        if v.size:
            b = np.geomspace(max(v.min(), 1e-12) * 0.95, v.max() * 1.05 + 1e-300, 40) if v.max() > v.min() else 10
            ax.hist(v, bins=b, alpha=0.7, color="C1")
            if v.max() > v.min():
                ax.set_xscale("log")
        ax.set_xlabel("average inter-transmission time per initial condition (s)")
        ax.set_ylabel("initial conditions")
        fig.suptitle(title or f"{self.mode}: {self.samples} initial conditions, {self.horizon:g} s", fontsize=10)
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120)
            plt.close(fig)
        return fig


def _progress(done, total, t0, stream=sys.stderr):
    frac = done / total
    bar = "#" * int(30 * frac)
    el = time.perf_counter() - t0
    eta = el / frac - el if frac > 0 else float("nan")
    stream.write(f"\r  [{bar:<30}] {done}/{total} initial conditions, {el:.1f} s, eta {eta:.0f} s ")
    if done >= total:
        stream.write("\n")
    stream.flush()


def monte_carlo(design, samples: int = 10_000, radius: float = 25.0, horizon: float = 20.0, seed: int = 0,
                mode: str | None = None, h: float | None = None, sigma=None, eps=None, z0=None,
                chunk: int | None = None, devices: int | None = None, dtype: str = "float64",
                first_events: int = 0, progress: bool = False, max_steps: int | None = None,
                capacity_fraction: float = 1 / 32, histogram: bool = False) -> MonteCarloResult:
    """Monte Carlo evaluation: `samples` initial conditions uniform in the ball of `radius` in `(x, e)`
    space with `tau(0) = 0` (Table I's protocol), or the given `z0` (array (N, nz)).

    Each device runs `chunk` lanes (default 1024, fewer for small batches) over a queue of up to `QUEUE_ROUNDS * chunk`
    conditions per launch: a lane whose trajectory is finished takes the next condition, so lanes do
    not wait for the slowest of their batch (memory is O(chunk * QUEUE_ROUNDS)); launches are
    sharded over the XLA devices (`devices`, default all: one per CPU core, or the GPU). `first_events = K` keeps the first K transmission times of every condition.
    `histogram=True` also pools every inter-transmission time into a log-binned histogram (`hist`,
    bins `hist_edges()`), at the price of a scatter per step (about 15% of the run time);
    `capacity_fraction` sizes the buffer of the simulator's slow path (a lane beyond it waits).
    """
    import jax
    import jax.numpy as jnp

    system = design if isinstance(design, HybridSystem) else HybridSystem.from_design(design, mode, h, sigma, eps)
    horizon = check_horizon(horizon)
    _check_dtype(dtype)
    if z0 is None:
        samples = _check_count(samples, "samples")
        if not (isinstance(radius, (int, float)) and not isinstance(radius, bool) and math.isfinite(radius) and radius > 0):
            raise InputError(f"radius: expected a positive number, got {radius!r}")
        Z = None
        n = samples
    else:
        Z = check_z0(z0, system.nz)
        n = Z.shape[0]
    all_dev = jax.devices()
    ndev = len(all_dev) if devices is None else int(devices)
    if not (1 <= ndev <= len(all_dev)):
        raise InputError(f"devices: expected 1..{len(all_dev)}, got {devices!r}")
    per = int(chunk) if chunk else DEFAULT_CHUNK
    if per <= 0:
        raise InputError(f"chunk: expected a positive integer, got {chunk!r}")
    # `per` lanes per device run a queue of up to QUEUE_ROUNDS * per conditions each launch (a lane that
    # finishes takes the next condition); equal launches, as many as needed, each as full as possible
    lanes = per
    launches = -(-n // (lanes * QUEUE_ROUNDS * ndev))
    per = max(1, -(-n // (launches * ndev)))  # conditions per device per launch
    if not chunk:  # by default at least about 6 conditions per lane: a short tail at the end of the queue
        lanes = min(lanes, max(MIN_LANES, -(-per // 6)))
    lanes = min(lanes, per)
    if not (0 < capacity_fraction <= 1):
        raise InputError(f"capacity_fraction: expected a number in (0, 1], got {capacity_fraction}")
    cap = max(min(lanes, 16), min(lanes, int(math.ceil(lanes * capacity_fraction))))
    ms = max_steps or default_max_steps(system, horizon)
    cfg = make_cfg(system, capacity=cap, max_events=int(first_events), dtype=dtype, histogram=histogram,
                   lanes=lanes if lanes < per else 0)
    kern = get_kernel(cfg, ndev)
    params = kernel_params(system, dtype)
    hz = jnp.asarray(horizon, dtype)
    msj = jnp.asarray(ms, jnp.int64)
    launch = per * ndev
    fields = ("n_ev", "t_first", "t_last", "iet_min", "iet_max", "unresolved", "status")
    acc = {f: [] for f in fields}
    bufs = []
    hist = np.zeros(HIST_BINS, np.int64)
    t0 = time.perf_counter()
    compile_s = 0.0
    zs_all = [] if Z is None else None
    for start in range(0, n, launch):
        cnt = min(launch, n - start)
        zc = sample_ball(cnt, system.nz, radius, seed, start=start) if Z is None else Z[start:start + cnt]
        if zs_all is not None:
            zs_all.append(zc)
        valid = np.arange(launch) < cnt
        if cnt < launch:  # padding lanes start finished: they contribute nothing
            zc = np.concatenate([zc, np.zeros((launch - cnt, system.nz))])
        zc = zc.astype(dtype)
        if ndev > 1:
            zc = zc.reshape(ndev, per, system.nz)
            valid = valid.reshape(ndev, per)
        args = (params, jnp.asarray(zc), jnp.asarray(valid), hz, msj)
        if start == 0:
            exe, compile_s = _compiled(kern, (cfg, ndev, per), args)
            t0 = time.perf_counter()  # wall time excludes compilation, reported apart
        out = jax.device_get(exe(*args))
        for f in fields:
            acc[f].append(np.asarray(out[f]).reshape(-1)[:cnt])
        hist += np.asarray(out["hist"]).reshape(-1, HIST_BINS).sum(axis=0)
        if first_events:
            bufs.append(np.asarray(out["buf"]).reshape(-1, first_events)[:cnt])
        if progress and n > launch:
            _progress(start + cnt, n, t0)
    wall = time.perf_counter() - t0
    res = {f: np.concatenate(acc[f]) for f in fields}
    z_used = Z if Z is not None else np.concatenate(zs_all)
    return MonteCarloResult(
        z0=z_used, n_events=res["n_ev"], t_first=res["t_first"], t_last=res["t_last"], iet_min=res["iet_min"],
        iet_max=res["iet_max"], status=res["status"], unresolved=res["unresolved"], hist=hist.astype(np.int64),
        horizon=horizon, mode=system.kind, T=system.T if system.kind == "continuous" else 0.0, h=system.h,
        wall_s=wall, compile_s=compile_s, devices=ndev,
        first_events=np.concatenate(bufs) if first_events else None,
        meta={"seed": seed if Z is None else None, "radius": radius if Z is None else None, "chunk": lanes, "queue": per,
              "capacity": cap, "dtype": dtype, "pooled_histogram": bool(histogram)},
    )

