"""The Monte Carlo driver: sampling, chunks, devices, the lane queue, and the merge of partial results.

A run is a list of chunks of initial conditions (point `i` is determined by `(seed, i)` alone). Each chunk
is one launch of the kernel (`sim.run.run_batch`) on the devices of the process that runs it, and returns
its per-condition rows and a partial result per accumulator (`sim.accumulators`); partial results merge
exactly (counts, sums, minima, maxima, fixed histograms, Chan's moments), in chunk order, so the result is
the same whatever the chunking, the number of workers or the order in which chunks finish (integer figures
identical, floating ones to rounding). The same `run_chunk` runs here, in a process pool or on a Dask
cluster (`executor=`, `jaxetc.studies.cluster`), and a `store` keeps finished chunks on disk so that a
killed run resumes with only the missing ones.

`monte_carlo` is three steps: `plan_run` checks its arguments and describes the run as a frozen `RunSpec`
(`stats.spec`: model, sampling, recording, execution; plain data that travels to workers) with its chunks
(`Plan`); `run_chunks` yields the chunks' results in chunk order (kept in the store, or computed here or on an
executor); `merge_chunks` merges them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import socket
import time
from pathlib import Path

import numpy as np

from .. import checks
from ..errors import InputError
from ..executors import as_executor
from ..outputs import write_bytes
from ..status import Status
from . import figures
from .sampling import normalise, sample_ball
from .spec import Execution, Model, Recording, RunSpec, Sampling

__all__ = [
    "monte_carlo",
    "plan",
    "plan_run",
    "run_chunk",
    "run_chunks",
    "merge_chunks",
    "run_system",
    "ChunkStore",
    "DEFAULT_LANES",
    "QUEUE_ROUNDS",
]

DEFAULT_LANES = 1024  # lanes per device (the kernel's working set is O(lanes): 1024 keeps it in cache)
MIN_LANES = 256  # fewer lanes than this per device do not amortise the cost of an iteration
MIN_WIDTH = 16  # the narrowest launch a device (`launch_width`)
QUEUE_ROUNDS = 32  # a launch runs up to this many conditions per lane (memory O(lanes * QUEUE_ROUNDS))
# default conditions per chunk where chunks run on other processes or machines: two chunks a worker (a
# balanced load, and a long queue per lane: with 8 conditions a lane the idle tail of every chunk's queue
# made a local cluster 30-60% slower than one process at 1e5 conditions), within these bounds
CLUSTER_CHUNK = 8192
CLUSTER_CHUNK_MAX = 1 << 16
CHUNKS_PER_WORKER = 2


def cluster_chunk(n: int, workers: int) -> int:
    """The default chunk size of a run of `n` conditions on `workers` workers: two chunks a worker, at least
    CLUSTER_CHUNK conditions a chunk (a long queue for each lane) but never so many that a worker is left
    without one (10,000 conditions on two workers had been one chunk of 8192 and one of 1808), at most
    CLUSTER_CHUNK_MAX."""
    w = max(workers, 1)
    floor = min(CLUSTER_CHUNK, -(-n // w))  # every worker gets a chunk
    return int(min(CLUSTER_CHUNK_MAX, max(floor, -(-n // (CHUNKS_PER_WORKER * w)), 1)))


@dataclasses.dataclass(frozen=True)
class Plan:
    n: int  # conditions
    chunk: int  # conditions per chunk (the last one padded)
    per: int  # conditions per device of a chunk
    lanes: int  # lanes per device
    ndev: int

    @property
    def chunks(self) -> int:
        return -(-self.n // self.chunk)


def launch_width(n: int) -> int:
    """Lanes a device for `n` conditions without a queue: the next power of two, at least `MIN_WIDTH`. Runs of
    nearby sizes then share one compiled kernel (a kernel is compiled for its shapes: 6-10 s under a signal);
    the padding lanes start finished and cost an iteration nothing but their share of the vector work."""
    return max(MIN_WIDTH, 1 << (int(n) - 1).bit_length())


def plan(n: int, ndev: int, lanes: int | None = None, chunk_size: int | None = None) -> Plan:
    """Chunks of equal size (one compilation), as full as possible: by default at most
    `DEFAULT_LANES * QUEUE_ROUNDS` conditions per device, with at least about 6 conditions per lane (a short
    tail at the end of the queue)."""
    base = int(lanes) if lanes else DEFAULT_LANES
    if chunk_size:
        per = max(1, -(-int(chunk_size) // ndev))
    else:
        launches = -(-n // (base * QUEUE_ROUNDS * ndev))
        per = max(1, -(-n // (launches * ndev)))
    ln = base
    if not lanes:
        ln = min(ln, max(MIN_LANES, -(-per // 6)))
    ln = min(ln, per)
    return Plan(n=n, chunk=per * ndev, per=per, lanes=ln, ndev=ndev)


# --------------------------------------------------------------------------------------------------
# one chunk (runs in this process, a worker process or on a cluster)

_SYSTEMS: dict = {}


def _shipped(cls) -> bytes | None:
    """A user's rule class as bytes that travel in a run's spec to processes that never registered it (a cluster's
    workers, a process pool): cloudpickle (dask's own) pickles a class defined in a function or in `__main__` by value;
    a class from a module goes by reference, so that module must be importable where the chunks run. None where it
    cannot be pickled (the workers then need the rule registered by their own imports)."""
    import importlib

    try:
        pickler = importlib.import_module("cloudpickle")
    except ImportError:
        pickler = importlib.import_module("pickle")
    try:
        return pickler.dumps(cls)
    except Exception:
        return None


def _system_of(spec: RunSpec):
    """The run's system, built once per process from the spec's model (this process has it from `monte_carlo`)."""
    from ..sim.system import HybridSystem

    key, m = spec.key, spec.model
    if key not in _SYSTEMS:
        if len(_SYSTEMS) > 8:
            _SYSTEMS.clear()
        if m.rule_class is not None:  # a user's rule, registered in the process that made the run
            from .. import rules

            if m.mode not in rules.kinds():
                import pickle

                rules.register(pickle.loads(m.rule_class))
        from ..environment import parse_environment

        system = HybridSystem.from_design(
            m.design,
            m.mode,
            m.h,
            cost_q=m.cost_q,
            cost_r=m.cost_r,
            loss=m.loss,
            delay=m.delay,
            env=parse_environment(doc=m.environment) if m.environment else None,
        )
        if m.burst_below is not None:
            system = dataclasses.replace(system, burst_below=m.burst_below)
        _SYSTEMS[key] = system
    return _SYSTEMS[key]


def _devices(spec: RunSpec) -> int:
    from ..sim import jaxconf

    n = len(jaxconf.devices())
    d = spec.execution.devices
    return n if d is None else min(int(d), n)


def run_chunk(spec: RunSpec, index: int, on_progress=None) -> dict:
    """Run chunk `index` of the run `spec` (frozen plain data, picklable: the same here, in a process pool or
    on a cluster's worker). Returns its rows (per-condition figures), its pooled kernel outputs, and timings."""
    from ..sim.run import kernel_params, make_cfg, run_batch

    system = _system_of(spec)
    s, r, x = spec.sampling, spec.recording, spec.execution
    ndev = _devices(spec)
    per_dev = -(-x.chunk // ndev)
    lanes = int(x.lanes) if x.lanes else min(DEFAULT_LANES, max(MIN_LANES, -(-per_dev // 6)))
    lanes = min(lanes, per_dev)
    if lanes == per_dev:  # no queue: a lane a condition, in a launch of a width that nearby sizes share
        per_dev = lanes = min(launch_width(per_dev), int(x.lanes) if x.lanes else DEFAULT_LANES)
    pl = Plan(n=s.n, chunk=x.chunk, per=per_dev, lanes=lanes, ndev=ndev)
    start = index * pl.chunk
    cnt = min(pl.chunk, s.n - start)
    if s.z0 is not None:
        zc = np.asarray(s.z0[start : start + cnt], float)
    else:
        assert s.radius is not None and s.seed is not None  # a sampled run has both (plan_run)
        zc = sample_ball(cnt, system.nz, s.radius, s.seed, start=start)
    zn0, norm2 = normalise(zc) if system.homogeneous else (zc, np.ones(cnt))
    # a dynamic rule's eta(0), the conditions' keys for lost packets, as extra columns
    zn = system.queue_rows(zn0, norm2, start + np.arange(cnt), spec.model.loss_seed or 0)
    queue = zn  # the conditions' rows (the continuous baseline under a signal reads their first draws and keys)
    nq = zn.shape[1]
    launch = pl.per * ndev
    # the conditions spread evenly over the devices, each device's padding lanes after its own (they start
    # finished and contribute nothing): condition i at launch position pos[i]
    q = -(-cnt // ndev)
    pos = np.arange(cnt) // q * pl.per + np.arange(cnt) % q
    valid: np.ndarray = np.zeros(launch, bool)
    valid[pos] = True
    if cnt < launch:
        full = np.zeros((launch, nq))
        full[pos] = zn
        zn = full
    if ndev > 1:
        zn = zn.reshape(ndev, pl.per, nq)
        valid = valid.reshape(ndev, pl.per)
    cap = max(min(lanes, 16), min(lanes, int(math.ceil(lanes * x.capacity_fraction))))
    cfg = make_cfg(
        system,
        capacity=cap,
        max_events=r.first_events,
        dtype=x.dtype,
        histogram=r.histogram,
        lanes=lanes if lanes < pl.per else 0,
        control=r.control,
    )
    pad = launch - cnt

    def prog(k):
        if on_progress is not None:
            on_progress(start + max(0, min(cnt, k - (pad if cfg.lanes == 0 else 0))))

    t0 = time.perf_counter()
    out, compile_s = run_batch(
        system, cfg, zn, valid, s.horizon, x.max_steps, ndev, prog, p=kernel_params(system, cfg, s.horizon)
    )
    wall = time.perf_counter() - t0 - compile_s
    per = {k: v[pos] for k, v in out["per"].items()}
    info = {"horizon": s.horizon, "z0_norm2": norm2}
    if r.control:
        timing: dict = {}
        info["cost_continuous_normalised"] = system.cost_continuous(
            zn0, s.horizon, queue=queue, devices=ndev, timing=timing
        )
        compile_s += timing.get("compile_s", 0.0)  # the baseline's own (a run under a signal)
    rows = {}
    for a in cfg.accumulators():
        rows.update(a.rows(per, info))
    if "cost" in rows:
        over = (rows["status"] == Status.OK) & ~np.isfinite(rows["cost"])
        rows["status"] = np.where(over, int(Status.COST_OVERFLOW), rows["status"])
    if not system.homogeneous:  # squares of the state beyond the dtype: whatever the kernel found is not a result
        big = np.max(np.abs(zc), axis=1) > checks.state_bound(x.dtype)
        rows["status"] = np.where(big, int(Status.NON_FINITE), rows["status"])
    if r.keep_z0:
        rows["z0"] = zc
    return {
        "host": f"{socket.gethostname()}:{os.getpid()}",  # the process that ran it (workers used, in meta)
        "index": index,
        "start": start,
        "count": cnt,
        "rows": rows,
        "pooled": out["pooled"],
        "wall_s": wall,
        "compile_s": compile_s,
        "iterations": out["iterations"],
        "devices": ndev,
        "lanes": lanes,
        "queue": pl.per,
        "capacity": cap,
    }


def _accumulators(spec: RunSpec):
    from ..sim.accumulators import accumulators_for

    r = spec.recording
    return accumulators_for(r.first_events, r.histogram, r.control, 1)


def complete_chunk(spec: RunSpec, res: dict) -> dict:
    """A chunk's rows as the merge takes them (`stats.figures.complete_rows`: the derived figures, NaN where a
    condition was not simulated to the horizon); on the host that merges, so a figure registered there applies to
    chunks from workers and from the chunk store alike."""
    info = {"horizon": spec.sampling.horizon, "mode": spec.model.mode, "control": spec.recording.control}
    figures.complete_rows(res["rows"], info)
    return res


def summarize_chunk(spec: RunSpec, res: dict) -> dict:
    """The partial result of one chunk: one summary per accumulator (`sim.accumulators`), and the summaries of
    the per-condition figures (`stats.figures`) under "figures"."""
    out = {a.name: a.summarize(res["rows"], res["pooled"]) for a in _accumulators(spec)}
    out["figures"] = figures.summarize(res["rows"])
    return out


def merge_partials(spec: RunSpec, a: dict | None, b: dict) -> dict:
    if a is None:
        return b
    out = {x.name: x.merge(a[x.name], b[x.name]) for x in _accumulators(spec)}
    out["figures"] = figures.merge(a["figures"], b["figures"])
    return out


def finalize(spec: RunSpec, partial: dict) -> dict:
    figs = {}
    for a in _accumulators(spec):
        figs.update(a.finalize(partial[a.name]))
    figs.update(figures.finalize(partial["figures"]))
    return figs


# --------------------------------------------------------------------------------------------------
# the chunk store


class ChunkStore:
    """Finished chunks on disk (`chunk_000012.npz`, written atomically), for a run identified by `key`."""

    def __init__(self, folder, key: str, chunk_size: int | None = None, force: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.key = key
        kf = self.folder / "key.json"
        if kf.exists() and self.recorded(self.folder).get("key") != key:
            if not force:
                raise InputError(
                    f"--out: the chunk store {self.folder} belongs to a run with other arguments (or of a jaxetc "
                    "whose figures differ); rerun with those, or pass --force to start anew"
                )
            for p in self.folder.glob("chunk_*.npz"):  # another run's chunks: discarded
                p.unlink()
            kf.unlink()
        if not kf.exists():
            write_bytes(kf, json.dumps({"key": key, "chunk_size": chunk_size}).encode())

    @staticmethod
    def recorded(folder) -> dict:
        """What the store in `folder` records of its run (its key and chunk size), {} where there is none."""
        try:
            rec = json.loads((Path(folder) / "key.json").read_text())
        except (OSError, ValueError):
            return {}
        return rec if isinstance(rec, dict) else {}

    def path(self, i: int) -> Path:
        return self.folder / f"chunk_{i:06d}.npz"

    def has(self, i: int) -> bool:
        return self.path(i).exists()

    @staticmethod
    def _digest(arrays: dict) -> str:
        """A checksum of the chunk's arrays (names, dtypes, shapes and bytes) and of the store's key."""
        h = hashlib.sha256()
        for k in sorted(arrays):
            a = np.ascontiguousarray(arrays[k])
            h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def save(self, res: dict) -> None:
        buf = io.BytesIO()
        arrays = {f"rows.{k}": v for k, v in res["rows"].items()}
        arrays.update({f"pooled.{k}": v for k, v in res["pooled"].items()})
        meta = {
            k: res[k]
            for k in (
                "index",
                "start",
                "count",
                "wall_s",
                "compile_s",
                "iterations",
                "devices",
                "lanes",
                "queue",
                "capacity",
            )
        }
        meta["key"] = self.key
        meta["sha256"] = self._digest(arrays)
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez(buf, **arrays)
        write_bytes(self.path(res["index"]), buf.getvalue())

    def load(self, i: int, start: int | None = None, count: int | None = None) -> dict | None:
        """Chunk `i` as it was saved, or None where the file is not that chunk of this run: unreadable, another
        chunk's or another run's (index, start, count, key), or its arrays not those saved (checksum)."""
        try:
            with np.load(self.path(i), allow_pickle=False) as f:
                meta = json.loads(bytes(f["meta"]).decode())
                arrays = {k: f[k] for k in f.files if k != "meta"}
        except Exception:  # truncated, not an npz, not JSON: recomputed
            return None
        want = {"index": i, "key": self.key}
        if start is not None:
            want["start"] = start
        if count is not None:
            want["count"] = count
        if (
            not isinstance(meta, dict)
            or any(meta.get(k) != v for k, v in want.items())
            or meta.get("sha256") != self._digest(arrays)
        ):
            return None
        rows = {k[5:]: v for k, v in arrays.items() if k.startswith("rows.")}
        pooled = {k[7:]: v for k, v in arrays.items() if k.startswith("pooled.")}
        return {**meta, "rows": rows, "pooled": pooled, "wall_s": 0.0, "compile_s": 0.0}


# --------------------------------------------------------------------------------------------------
# the run: plan (the system and the spec), run (the chunks, kept or computed), merge (the result)


def run_system(design, mode, h, sigma, eps, cost_q, cost_r, loss, delay, disturbance, noise, burst_below):
    """The system a run simulates: `design` (a design, its document, or a `HybridSystem`) with the run's rule,
    cost weights, channel and signals (given signals, zero ones included, over the design document's environment)."""
    from ..channel import parse_delay, parse_loss
    from ..environment import parse_environment
    from ..sim.system import HybridSystem

    loss = parse_loss(loss, "loss")
    delay = parse_delay(delay, "delay")
    env = parse_environment(disturbance, noise, explicit=True) if disturbance is not None or noise is not None else None
    if isinstance(design, HybridSystem):
        system = design
        if cost_q is not None or cost_r is not None or loss is not None or delay is not None or env is not None:
            system = HybridSystem.from_design(
                system.design.with_trigger(kind=system.kind, **system.rule.fields()),
                system.kind,
                system.h,
                cost_q=system.cost_Q if cost_q is None else cost_q,
                cost_r=system.cost_R if cost_r is None else cost_r,
                loss=system.loss if loss is None else loss,
                delay=system.delay if delay is None else delay,
                env=system.env if env is None else env,
            )
            system = dataclasses.replace(system, burst_below=design.burst_below)  # a setting of the given system
    else:
        system = HybridSystem.from_design(
            design, mode, h, sigma, eps, cost_q=cost_q, cost_r=cost_r, loss=loss, delay=delay, env=env
        )
    if burst_below is not None:
        burst_below = checks.positive_number(burst_below, "burst_below", unit=" (seconds)")
        if system.env is None:
            raise InputError(
                "burst_below: the count of short intervals is a figure of a disturbance or noise; give one"
            )
        system = dataclasses.replace(system, burst_below=burst_below)
    return system


def _model(system) -> Model:
    from .. import rules

    return Model(
        # the rule's parameters as its document's trigger (options given in Python or on the command line
        # included), so that a worker rebuilds the same rule from the document alone; without its environment:
        # the system's (`environment`) is the run's, a zero one included
        design=_without_environment(system.design.with_trigger(kind=system.kind, **system.rule.fields()).to_dict()),
        mode=system.kind,
        h=system.h,
        cost_q=system.cost_Q.tolist(),
        cost_r=system.cost_R.tolist(),
        loss=system.loss.to_dict() if system.loss is not None else None,
        delay=system.delay,
        environment=system.env.to_dict() if system.env is not None else None,
        burst_below=float(system.burst_below) if system.env is not None else None,
        rule_class=None if rules.is_builtin(system.kind) else _shipped(type(system.rule)),
    )


def _without_environment(d: dict) -> dict:
    d.pop("environment", None)
    return d


def plan_run(
    system,
    ex,
    *,
    samples,
    radius,
    horizon,
    seed,
    z0,
    chunk,
    devices,
    dtype,
    first_events,
    max_steps,
    capacity_fraction,
    histogram,
    cost,
    keep_rows,
    chunk_size,
    store,
) -> tuple[RunSpec, Plan]:
    """The run's spec and its chunks, every argument checked: a resumed run (`store`, a folder) keeps the chunks
    of its store, and a run whose rows or kept times would not fit in memory is refused."""
    from ..sim import jaxconf
    from ..sim.run import default_max_steps

    horizon = checks.positive_number(horizon, "horizon", unit=" (seconds)")
    if dtype not in ("float64", "float32"):
        raise InputError(f"dtype: expected 'float64' or 'float32', got {dtype!r}")
    first_events = checks.nonneg_int(first_events, "first_events", maximum=checks.MAX_FIRST_EVENTS)
    capacity_fraction = checks.finite_number(capacity_fraction, "capacity_fraction")
    if not 0 < capacity_fraction <= 1:
        raise InputError(f"capacity_fraction: expected a number in (0, 1], got {capacity_fraction}")
    if z0 is None:
        n = checks.positive_int(samples, "samples")
        radius = checks.positive_number(radius, "radius")
        sampling = Sampling(n=n, horizon=horizon, seed=checks.seed(seed), radius=radius)
        # a scheme with absolute thresholds is not renormalised: a radius whose squares overflow is refused
        # (every condition would); given conditions beyond it are flagged one by one (run_chunk)
        checks.initial_size(radius, system.homogeneous, system.kind, "radius", dtype)
    else:
        Z = checks.initial_conditions(z0, system.nz)
        sampling = Sampling(n=Z.shape[0], horizon=horizon, z0=Z)
    n = sampling.n
    # None is the default; 0 is refused (as the CLI refuses it), not taken as the default
    ms = checks.positive_int(max_steps, "max_steps") if max_steps is not None else default_max_steps(system, horizon)
    if chunk is not None:
        chunk = checks.positive_int(chunk, "chunk (lanes per device)", maximum=1 << 20)
    if chunk_size is not None:
        chunk_size = checks.positive_int(chunk_size, "chunk_size", maximum=1 << 26)
    jaxconf.configure()
    all_dev = len(jaxconf.devices()) if ex is None else 1
    ndev = all_dev if devices is None else checks.positive_int(devices, "devices")
    if ex is None and not 1 <= ndev <= all_dev:
        raise InputError(f"devices: expected 1..{all_dev}, got {devices!r}")
    chunk_given = chunk_size
    if ex is not None and chunk_size is None:
        chunk_size = cluster_chunk(n, ex.workers)
    if ex is not None and devices is None:
        devices = ex.devices_per_worker
    model = _model(system)
    if system.loss is not None or system.env is not None:  # the draws' keys: only then, so other keys stay
        model = dataclasses.replace(model, loss_seed=int(checks.seed(seed)))
    recording = Recording(
        first_events=first_events, histogram=bool(histogram), control=bool(cost), keep_z0=bool(keep_rows)
    )

    def spec_of(pl: Plan, size) -> RunSpec:
        execution = Execution(
            chunk=pl.chunk,
            chunk_size=size,
            lanes=chunk,
            devices=devices,
            dtype=dtype,
            capacity_fraction=capacity_fraction,
            max_steps=ms,
        )
        return RunSpec(model, sampling, recording, execution)

    pl = plan(n, ndev, chunk, chunk_size)
    spec = spec_of(pl, chunk_size)
    if chunk_given is None and isinstance(store, (str, Path)):
        # a resumed run keeps the chunks of its store: the default chunk size depends on the devices and the
        # workers, which may not be those of the interrupted run
        rec = ChunkStore.recorded(store)
        if rec.get("key") not in (None, spec.key) and isinstance(rec.get("chunk_size"), int) and rec["chunk_size"] > 0:
            alt = plan(n, ndev, chunk, rec["chunk_size"])
            alt = dataclasses.replace(alt, chunk=rec["chunk_size"])  # not rounded up to the devices: padded lanes
            alt_spec = spec_of(alt, rec["chunk_size"])
            if alt_spec.key == rec["key"]:
                pl, spec = alt, alt_spec
    # memory that grows with the run: the rows kept, the transmission times kept
    row_bytes = figures.row_bytes() + 8 * first_events + (8 * system.nz if z0 is None and keep_rows else 0)
    if keep_rows and n * row_bytes > checks.MAX_BUFFER_BYTES:
        raise InputError(
            f"samples: {n:,} conditions need about {n * row_bytes / 2**30:.1f} GiB for their per-condition rows "
            f"(at most {checks.MAX_BUFFER_BYTES // row_bytes:,} fit); stream them to disk (evaluate --out DIR) or pass "
            "keep_rows=False"
        )
    if first_events and (pl.chunk + pl.lanes * ndev) * first_events * 8 > checks.MAX_BUFFER_BYTES:
        raise InputError(
            f"first_events: {first_events:,} times for each of {pl.chunk:,} conditions of a chunk exceed "
            f"{checks.MAX_BUFFER_BYTES / 2**30:.0f} GiB; keep fewer, or use a smaller chunk_size"
        )
    return spec, pl


@dataclasses.dataclass
class _Clock:
    """A run's wall time, from the start of its first computed chunk after that chunk's compilation (the kernel's
    and the baseline's: nothing else is left out), and which chunks it computed."""

    start: float
    computed: list
    end: float | None = None  # set by `stop`, when the last chunk is merged

    def stop(self) -> None:
        self.end = time.perf_counter()

    @property
    def wall(self) -> float:
        """Seconds from `start` to `stop` (to now, before it)."""
        return (time.perf_counter() if self.end is None else self.end) - self.start


def run_chunks(spec: RunSpec, pl: Plan, store, ex, bar, clock: _Clock):
    """The run's chunk results in chunk order, whatever the order in which they finish: those its store keeps
    (checked: a chunk that is not this run's is recomputed, said in one line), then those computed here or on
    the executor's workers (each saved to the store as it finishes)."""
    from ..progress import note

    waiting: dict = {}
    nxt = 0

    def arrive(res):
        nonlocal nxt
        waiting[res["index"]] = res
        while nxt in waiting:
            yield waiting.pop(nxt)
            nxt += 1

    n = spec.sampling.n
    todo, bad = [], []
    for i in range(pl.chunks):
        kept = (
            store.load(i, i * pl.chunk, min(pl.chunk, n - i * pl.chunk)) if store is not None and store.has(i) else None
        )
        if kept is not None:
            yield from arrive(kept)
            bar.update_to(min(n, (i + 1) * pl.chunk))
        else:
            if store is not None and store.has(i):
                bad.append(i)
            todo.append(i)
    clock.computed = todo
    if bad:
        shown = ", ".join(map(str, bad[:5])) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        note(
            f"the chunk store {store.folder} held {len(bad)} chunk file(s) that are not this run's "
            f"(corrupted, or another chunk's): chunk {shown} recomputed"
        )
    if len(todo) < pl.chunks:
        bar.status(f"resuming: {pl.chunks - len(todo)} of {pl.chunks} chunks kept")
    if ex is None:
        for i in todo:
            bar.status("compiling the kernel" if i == todo[0] else "")
            t_call = time.perf_counter()
            res = run_chunk(spec, i, on_progress=bar.update_to)
            if i == todo[0]:
                clock.start = t_call + res["compile_s"]
            if store is not None:
                store.save(res)
            bar.update_to(min(n, res["start"] + res["count"]))
            yield from arrive(res)
    else:
        bar.status("running on the workers")
        for res in ex.map_unordered(run_chunk, spec, todo):
            if store is not None:
                store.save(res)
            bar.update_to(bar.n + res["count"])
            yield from arrive(res)


@dataclasses.dataclass
class _Merged:
    """The run's merged partial result, its rows (where kept) and what each chunk says of its execution."""

    partial: dict | None = None
    rows: list = dataclasses.field(default_factory=list)
    chunks: list = dataclasses.field(default_factory=list)
    compile_s: float = 0.0


def merge_chunks(spec: RunSpec, results, keep_rows: bool, rows_sink=None) -> _Merged:
    """The chunks' results merged in the order they come (chunk order): partial results summed exactly, rows
    kept (`keep_rows`) or passed on to `rows_sink` as each chunk arrives."""
    m = _Merged()
    for res in results:
        m.compile_s = max(m.compile_s, res["compile_s"])
        res = complete_chunk(spec, res)
        m.partial = merge_partials(spec, m.partial, summarize_chunk(spec, res))
        m.chunks.append(
            {k: res.get(k) for k in ("lanes", "queue", "capacity", "devices", "iterations", "wall_s", "host")}
        )
        if rows_sink is not None:
            rows_sink(res)
        if keep_rows:
            m.rows.append(res["rows"])
    return m


def _result(spec: RunSpec, system, pl: Plan, merged: _Merged, clock: _Clock, ex, store, keep_rows):
    from .result import MonteCarloResult

    assert merged.partial is not None  # a run has at least one chunk
    r, x = spec.recording, spec.execution
    rows = {k: np.concatenate([c[k] for c in merged.rows]) for k in merged.rows[0]} if keep_rows else None
    m0 = merged.chunks[0] if merged.chunks else {}
    n = spec.sampling.n
    return MonteCarloResult(
        rows=rows,
        partial=merged.partial,
        figures=finalize(spec, merged.partial),
        horizon=spec.sampling.horizon,
        mode=system.kind,
        T=system.T if system.rule.uses_dwell else 0.0,
        h=system.h,
        wall_s=clock.wall,
        compile_s=merged.compile_s,
        devices=m0.get("devices", pl.ndev),
        hist=merged.partial.get("pooled_histogram", {}).get("hist") if r.histogram else None,
        meta={
            "seed": spec.sampling.seed,
            "radius": spec.sampling.radius,
            "chunk": m0.get("lanes"),
            "queue": m0.get("queue"),
            "capacity": m0.get("capacity"),
            "dtype": x.dtype,
            "pooled_histogram": r.histogram,
            "chunks": pl.chunks,
            "chunk_size": pl.chunk,
            "control_figures": r.control,
            "cost_Q": system.cost_Q.tolist(),
            "cost_R": system.cost_R.tolist(),
            "resumed_chunks": pl.chunks - len(clock.computed) if store is not None else 0,
            "run_key": spec.key,
            "computed_samples": int(sum(min(pl.chunk, n - i * pl.chunk) for i in clock.computed)),
            "chunks_wall_s": float(sum(c["wall_s"] for c in merged.chunks)),  # the chunks' own simulation times
            "workers": ex.workers if ex is not None else 1,
            "workers_used": len({c["host"] for c in merged.chunks if c.get("host")}) if ex is not None else 1,
        },
        system=system,
    )


def monte_carlo(
    design,
    samples: int = 10_000,
    radius: float = 25.0,
    horizon: float = 20.0,
    seed: int = 0,
    mode: str | None = None,
    h: float | None = None,
    sigma=None,
    eps=None,
    z0=None,
    chunk: int | None = None,
    devices: int | None = None,
    dtype: str = "float64",
    first_events: int = 0,
    progress: bool = False,
    max_steps: int | None = None,
    capacity_fraction: float = 1 / 32,
    histogram: bool = False,
    cost: bool = True,
    cost_q=None,
    cost_r=None,
    keep_rows: bool = True,
    chunk_size: int | None = None,
    store=None,
    executor=None,
    client=None,
    rows_sink=None,
    force_store: bool = False,
    loss=None,
    delay=None,
    disturbance=None,
    noise=None,
    burst_below=None,
):
    """Monte Carlo evaluation, the composition of `plan_run` (the checked `RunSpec` and its chunks), `run_chunks`
    (the chunks kept in the store or computed, in chunk order) and `merge_chunks` (their exact merge): `samples`
    initial conditions uniform in the ball of `radius` in `(x, e)`
    space with `tau(0) = 0` (Table I's protocol), or the given `z0` (array (N, nz)).

    - Each device runs `chunk` lanes (default 1024, fewer for small batches) over a queue of conditions:
      a lane whose trajectory is finished takes the next condition (memory O(lanes * QUEUE_ROUNDS)). Chunks
      of `chunk_size` conditions (default: as large as a launch of all devices allows) are sharded over
      the XLA devices (`devices`, default all: one per CPU core, or the GPUs).
    - `first_events = K` keeps the first K transmission times of every condition; `histogram=True` pools
      every inter-transmission time into a log-binned histogram (a scatter per step, about 15% of the time).
    - `cost` (default on): the control cost `int xp' Q xp + uhat' R uhat dt` (`cost_q`, `cost_r`: scalars
      times identity or matrices; default the design's `cost`, else Q = I, R = 0), its continuous-feedback
      baseline and their ratio, and the decay rate, per condition.
    - `keep_rows=False` keeps no per-condition rows in memory (the figures come from the merged partial
      results); `rows_sink(chunk_result)` receives each chunk's rows as it finishes (in chunk order).
    - `loss`: lost packets (`jaxetc.channel.Loss`, or `"P[:M]"`): transmission k of condition i is lost by a
      counter-based draw of (`seed`, i, k), the same whatever the chunks, devices or cluster.
    - `delay`: a constant delay (s) between a transmission and the update of the held values (`jaxetc.channel`),
      below the rule's dwell time.
    - `disturbance`, `noise`: a disturbance on the plant and noise on its output (`jaxetc.environment`: a spec such
      as `"gauss:std=0.1:hold=0.01"`, or a `jaxetc.Disturbance`, `jaxetc.Noise`); default the design document's
      `environment`, if any. Draws are keyed by (`seed`, condition, stream), as the losses. Adds the figures
      `l2_x`, `l2_w`, `l2_gain`, `l2_gain_cost` and `ultimate_bound` (`sim.accumulators.Energy`), and `bursts`, the
      inter-transmission times below `burst_below` seconds (default 1 ms, `sim.accumulators.Bursts`).
    - `store`: a folder (or `ChunkStore`) where finished chunks are kept; a rerun with the same arguments
      computes only the missing ones (without `chunk_size`, in the store's chunks); a store of another run is
      refused, or discarded with `force_store=True`. `executor` runs the chunks elsewhere: a
      `jaxetc.executors.Executor`, a `concurrent.futures.Executor` or a `dask.distributed.Client` (`client` is
      the same argument under its former name).
    """
    ex = as_executor(executor, "executor") if executor is not None else as_executor(client, "client")
    system = run_system(design, mode, h, sigma, eps, cost_q, cost_r, loss, delay, disturbance, noise, burst_below)
    spec, pl = plan_run(
        system,
        ex,
        samples=samples,
        radius=radius,
        horizon=horizon,
        seed=seed,
        z0=z0,
        chunk=chunk,
        devices=devices,
        dtype=dtype,
        first_events=first_events,
        max_steps=max_steps,
        capacity_fraction=capacity_fraction,
        histogram=histogram,
        cost=cost,
        keep_rows=keep_rows,
        chunk_size=chunk_size,
        store=store,
    )
    _SYSTEMS[spec.key] = system  # this process builds nothing again
    if isinstance(store, (str, Path)):
        store = ChunkStore(store, spec.key, spec.execution.chunk, force=force_store)
    elif store is not None and not isinstance(store, ChunkStore):
        raise InputError(f"store: expected a folder's path or a ChunkStore, got {type(store).__name__} {store!r}"[:200])
    from ..progress import Progress

    bar = Progress(spec.sampling.n, f"{system.kind}: {spec.sampling.n:,} conditions", enabled=progress)
    clock = _Clock(start=time.perf_counter(), computed=[])
    try:
        merged = merge_chunks(spec, run_chunks(spec, pl, store, ex, bar, clock), keep_rows, rows_sink)
    finally:
        bar.close()
    clock.stop()
    return _result(spec, system, pl, merged, clock, ex, store, keep_rows)
