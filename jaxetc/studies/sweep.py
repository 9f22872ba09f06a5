"""`sweep`: the lambda heuristic over weight space (and time scales), measured.

Each point: co-design (certified), then Monte Carlo with the same initial conditions for every point
(common random numbers: differences between points are not sampling noise), with the control figures
(cost, cost ratio, decay rate) beside the transmissions. Points run through an executor (`jaxetc.executors`):
spawned local processes (`workers`, `Processes`) or the given one (`executor`: a Dask cluster), one code path.
Rows are appended to `DIR/sweep.csv` as they finish (one `write` of a whole line, flushed and fsynced); a
rerun with the same arguments skips the points already there, and a partial last line left by a kill is
dropped. When the sweep completes, the file is rewritten (atomically) sorted by point, so the result does
not depend on the number of workers or the order of completion; only the `wall_s` column differs
between runs. `DIR/sweep.png`: tau_avg against T and against the cost, non-dominated points marked.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from .. import checks
from ..document import load_plant
from ..errors import InputError
from ..executors import Processes, as_executor
from ..outputs import MARK, dumps, write_text

__all__ = ["sweep", "parse_weights", "COLUMNS", "read_rows"]

COLUMNS = [
    "point",
    "l1",
    "l2",
    "l3",
    "l4",
    "time_scale",
    "certified",
    "mu",
    "eps",
    "alpha",
    "beta",
    "L",
    "T",
    "eps_mu",
    "tau_min",
    "tau_avg",
    "tau_avg_lo",
    "tau_avg_hi",
    "events_per_ic",
    "cost",
    "cost_ratio",
    "decay_rate",
    "reason",
    "wall_s",
    "key",
]


def parse_weights(weights=None, grid=None) -> list[tuple]:
    """Weight vectors from `--weights "1,0,0,1e-2;1,1,1,1"` or `--grid "1,0,0,{1e-2..1e4:7}"`: a
    template with one `{LO..HI:N}` entry, N log-spaced values from LO to HI."""
    out = []
    if weights:
        for part in str(weights).split(";"):
            if part.strip():
                out.append(checks.weights(part, what="--weights"))
                if len(out) > checks.MAX_GRID:
                    raise InputError(f"--weights: more than {checks.MAX_GRID:,} points")
    if grid:
        g = str(grid).replace(" ", "")
        if g.count("{") != 1 or "}" not in g:
            raise InputError(f"--grid: expected one '{{LO..HI:N}}' entry, e.g. '1,0,0,{{1e-2..1e4:7}}', got {grid!r}")
        pre, rest = g.split("{", 1)
        spec, post = rest.split("}", 1)
        try:
            rng, n_text = spec.split(":")
            lo_text, hi_text = rng.split("..")
        except ValueError:
            raise InputError(
                f"--grid: expected '{{LO..HI:N}}' with positive LO, HI and an integer N, got {{{spec}}}"
            ) from None
        lo = checks.positive_number(lo_text, "--grid LO")
        hi = checks.positive_number(hi_text, "--grid HI")
        n = checks.positive_int(n_text, "--grid N", maximum=checks.MAX_GRID)
        for v in np.geomspace(lo, hi, n):
            try:
                out.append(checks.weights(pre + repr(float(v)) + post, what="--grid"))
            except InputError as exc:
                raise InputError(f"--grid: bad template {grid!r} ({exc})") from None
    if not out:
        raise InputError("sweep: give --weights or --grid")
    if len(out) > checks.MAX_GRID:
        raise InputError(f"sweep: {len(out):,} points; at most {checks.MAX_GRID:,}")
    return out


def _key(plant, w, s, opts) -> str:
    blob = json.dumps({"plant": plant.to_dict(), "w": list(w), "s": s, **opts}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _point(args):
    """Solve and evaluate one point (runs in a worker process)."""
    plant_d, w, s, opts, point, key = args
    from ..design.codesign import codesign
    from ..document import plant_from_dict
    from ..errors import JaxetcError
    from ..stats.driver import monte_carlo

    t0 = time.perf_counter()
    row = {c: "" for c in COLUMNS}
    row.update(point=point, l1=w[0], l2=w[1], l3=w[2], l4=w[3], time_scale=s, certified=False, key=key)
    try:
        plant = plant_from_dict(plant_d)
        d = codesign(plant, w, time_scale=s, polish=opts["polish"])
        l = d.lmi
        row.update(
            certified=True,
            mu=d.mu,
            eps=1.0 / d.eps1,
            alpha=l["alpha"],
            beta=l["beta"],
            L=d.L,
            T=d.T,
            eps_mu=d.mu / d.eps1,
        )
        r = monte_carlo(
            d,
            samples=opts["samples"],
            radius=opts["radius"],
            horizon=opts["horizon"],
            seed=opts["seed"],
            devices=opts.get("devices"),
            cost_q=opts.get("cost_q"),
            cost_r=opts.get("cost_r"),
            keep_rows=False,
        )
        lo, hi = r.tau_avg_ci
        row.update(
            tau_min=r.tau_min,
            tau_avg=r.tau_avg,
            tau_avg_lo=lo,
            tau_avg_hi=hi,
            events_per_ic=r.events_per_ic,
            cost=r.summary("cost")["mean"],
            cost_ratio=r.summary("cost_ratio")["mean"],
            decay_rate=r.summary("decay_rate")["mean"],
        )
        if r.status_counts.get("ok", 0) != r.samples:
            row["reason"] = f"simulation status {r.status_counts}"
        elif not math.isfinite(r.tau_avg):
            row["reason"] = "no inter-transmission time within the horizon (fewer than two transmissions per condition)"
    except JaxetcError as exc:
        row.update(certified=False, reason=str(exc).replace("\n", " "))
    except Exception as exc:  # a row with its reason, the sweep goes on; never certified=True beside it
        row.update(certified=False, reason=f"{type(exc).__name__}: {exc}".replace("\n", " "))
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def _fmt(v):
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    return str(v)


def _line(row) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_fmt(row[c]) for c in COLUMNS])
    return buf.getvalue()


def read_rows(path) -> list[dict]:
    """Complete rows of a sweep CSV (a partial last line is ignored)."""
    p = Path(path)
    if not p.exists():
        return []
    text = p.read_text()
    lines = text.split("\n")
    if not text.endswith("\n"):
        lines = lines[:-1]  # an interrupted write
    rows = []
    for rec in csv.reader([ln for ln in lines if ln]):
        if rec == COLUMNS or len(rec) != len(COLUMNS):
            continue
        rows.append(dict(zip(COLUMNS, rec)))
    return rows


def _run_point(_shared, args):
    """`_point` as an executor's task (`Executor.map_unordered` passes a shared argument first; a point needs none)."""
    return _point(args)


def _worker_init(index: int, workers: int) -> None:
    """A sweep's worker process: one XLA device (the parent's device count is not inherited)."""
    os.environ.setdefault("JAXETC_NO_HOST_DEVICES", "1")


def sweep(
    plant,
    weights_list,
    time_scales=(1.0,),
    samples=100,
    radius=25.0,
    horizon=20.0,
    seed=0,
    out=None,
    workers=1,
    polish=False,
    progress=False,
    force=False,
    executor=None,
    cost_q=None,
    cost_r=None,
):
    """Run (or resume) a sweep; returns the rows sorted by point. With `out`, writes DIR/sweep.csv,
    DIR/sweep.json and DIR/sweep.png. Points run in this process (`workers=1`), in a pool of `workers`
    processes, or on `executor` (a `jaxetc.executors.Executor`, a `concurrent.futures.Executor`, a Dask client)."""
    ex = as_executor(executor, "executor")
    plant = load_plant(plant)
    workers = checks.positive_int(workers, "--workers", maximum=1024)
    samples = checks.positive_int(samples, "--samples")
    radius = checks.positive_number(radius, "--radius")
    horizon = checks.positive_number(horizon, "--horizon", unit=" (seconds)")
    seed = checks.seed(seed, "--seed")
    time_scales = [checks.time_scale(v, "--time-scales", allow_auto=False) for v in time_scales]
    if isinstance(weights_list, (str, bytes)) or not hasattr(weights_list, "__len__"):
        raise InputError(
            f"weights_list: expected a list of weight vectors (see parse_weights), got {weights_list!r}"[:200]
        )
    if len(weights_list) * len(time_scales) > checks.MAX_GRID:
        raise InputError(
            f"sweep: {len(weights_list):,} weight vectors x {len(time_scales):,} time scales; at most "
            f"{checks.MAX_GRID:,} points"
        )
    weights_list = [checks.weights(w, what=f"weights_list[{i}]") for i, w in enumerate(weights_list)]
    if not weights_list or not time_scales:
        raise InputError("sweep: expected at least one weight vector and one time scale")
    opts = {
        "samples": samples,
        "radius": radius,
        "horizon": horizon,
        "seed": seed,
        "polish": bool(polish),
        "cost_q": cost_q,
        "cost_r": cost_r,
    }
    pts = [(w, s) for s in time_scales for w in weights_list]
    keys = [_key(plant, w, s, opts) for w, s in pts]
    meta = {"plant": plant.to_dict(), "points": [{"weights": list(w), "time_scale": s} for w, s in pts], **opts}
    done = {}
    csv_path = None
    if out is not None:
        if str(out) == "":
            raise InputError("--out: expected a directory path, got an empty string")
        d = Path(str(out).rstrip("/") or "/")
        if os.path.lexists(d) and not d.is_dir():
            raise InputError(f"--out: {out} exists and is not a directory")
        if d.is_dir() and os.listdir(d) and not (d / MARK).exists() and not (d / "sweep.json").exists():
            raise InputError(f"--out: {out} holds files jaxetc did not write; choose a new or empty folder")
        others = (
            sorted(e for e in os.listdir(d) if e not in (MARK, "sweep.json", "sweep.csv", "sweep.png"))
            if d.is_dir()
            else []
        )
        if others and not (d / "sweep.json").exists() and not force:  # another command's results (evaluate's)
            shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
            raise InputError(
                f"--out: {out} holds another command's results ({shown}); pass --force to write a sweep there"
            )
        if not d.parent.is_dir():
            raise InputError(f"--out: the directory {d.parent} does not exist")
        d.mkdir(exist_ok=True)
        csv_path = d / "sweep.csv"
        meta_path = d / "sweep.json"
        keyset = ("plant", "samples", "radius", "horizon", "seed", "polish", "cost_q", "cost_r")
        if meta_path.exists() and not force:
            try:
                old = json.loads(meta_path.read_text())
                if not isinstance(old, dict):
                    raise ValueError
            except (ValueError, OSError):
                raise InputError(
                    f"--out: {meta_path} is not a sweep's description (malformed JSON); pass --force to start anew"
                ) from None
            if {k: old.get(k) for k in keyset} != json.loads(dumps({k: meta[k] for k in keyset})):
                raise InputError(f"--out: {out} holds a sweep with other arguments; pass --force to start anew")
        if force and csv_path.exists():
            csv_path.unlink()
        write_text(d / MARK, dumps({"jaxetc": "output folder", "command": "sweep"}) + "\n")
        write_text(meta_path, dumps(meta, indent=2) + "\n")
        existing = read_rows(csv_path)
        # drop a partial last line, keep complete rows
        write_text(csv_path, ",".join(COLUMNS) + "\n" + "".join(_line(r) for r in existing))
        done = {r["key"]: r for r in existing}
    todo = [(plant.to_dict(), w, s, opts, i, k) for i, ((w, s), k) in enumerate(zip(pts, keys)) if k not in done]
    results = []
    from ..progress import Progress

    bar = Progress(len(todo), f"sweep ({len(done)} points already done)", enabled=progress, unit="pt")

    def emit(row):
        results.append(row)
        if csv_path is not None:
            fd = os.open(csv_path, os.O_WRONLY | os.O_APPEND)
            try:
                os.write(fd, _line(row).encode())
                os.fsync(fd)
            finally:
                os.close(fd)
        bar.update_to(len(results))

    try:
        if ex is None and (workers == 1 or len(todo) <= 1):
            for a in todo:
                emit(_point(a))
        else:
            runner = ex if ex is not None else Processes(workers, _worker_init)
            items = [(a[0], a[1], a[2], {**a[3], "devices": 1}, a[4], a[5]) for a in todo]
            for row in runner.map_unordered(_run_point, None, items):
                emit(row)
            if ex is None:  # its own pool, done with (a map cut short ends it already); a caller's stays open
                runner.close()
    finally:
        bar.close()
    rows = list(done.values()) + [{c: _fmt(r[c]) for c in COLUMNS} for r in results]
    rows = [r for r in rows if r["key"] in set(keys)]
    rows.sort(key=lambda r: int(r["point"]))
    if csv_path is not None:
        write_text(csv_path, ",".join(COLUMNS) + "\n" + "".join(_line(r) for r in rows))
        from ..plots import sweep_front

        sweep_front(rows, Path(out) / "sweep.png")
    return rows
