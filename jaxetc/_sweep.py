"""`jaxetc sweep`: the lambda heuristic over weight space (and time scales), measured.

Each point: co-design (certified), then Monte Carlo with the same initial conditions for every
point (common random numbers: differences between points are not sampling noise). Rows are
appended to `DIR/sweep.csv` as they finish (one `write` of a whole line, flushed and fsynced); a
rerun with the same arguments skips the points already there, and a partial last line left by a
kill is dropped. When the sweep completes, the file is rewritten (atomically) sorted by point,
so the result does not depend on the number of workers or the order of completion; only the
`wall_s` column differs between runs.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ._document import atomic_write_text, load_plant
from ._errors import InputError

__all__ = ["sweep", "parse_weights", "COLUMNS"]

COLUMNS = ["point", "l1", "l2", "l3", "l4", "time_scale", "certified", "mu", "eps", "alpha", "beta", "L", "T",
           "eps_mu", "tau_min", "tau_avg", "tau_avg_lo", "tau_avg_hi", "events_per_ic", "reason", "wall_s", "key"]


def parse_weights(weights=None, grid=None) -> list[tuple]:
    """Weight vectors from `--weights "1,0,0,1e-2;1,1,1,1"` or `--grid "1,0,0,{1e-2..1e4:7}"`: a
    template with one `{LO..HI:N}` entry, N log-spaced values from LO to HI."""
    from ._design import check_weights

    out = []
    if weights:
        for part in str(weights).split(";"):
            if part.strip():
                try:
                    out.append(check_weights([float(v) for v in part.split(",")]))
                except ValueError:
                    raise InputError(f"--weights: expected 'l1,l2,l3,l4;...', got {part!r}") from None
    if grid:
        g = str(grid).replace(" ", "")
        if g.count("{") != 1 or "}" not in g:
            raise InputError(f"--grid: expected one '{{LO..HI:N}}' entry, e.g. '1,0,0,{{1e-2..1e4:7}}', got {grid!r}")
        pre, rest = g.split("{", 1)
        spec, post = rest.split("}", 1)
        try:
            rng, n = spec.split(":")
            lo, hi = rng.split("..")
            vals = np.geomspace(float(lo), float(hi), int(n))
        except ValueError:
            raise InputError(f"--grid: expected '{{LO..HI:N}}' with positive LO, HI and an integer N, got {{{spec}}}") from None
        for v in vals:
            try:
                out.append(check_weights([float(x) for x in (pre + repr(float(v)) + post).split(",")]))
            except ValueError:
                raise InputError(f"--grid: bad template {grid!r}") from None
    if not out:
        raise InputError("sweep: give --weights or --grid")
    return out


def _key(plant, w, s, opts) -> str:
    blob = json.dumps({"plant": plant.to_dict(), "w": list(w), "s": s, **opts}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _point(args):
    """Solve and evaluate one point (runs in a worker process)."""
    plant_d, w, s, opts, point, key = args
    from ._design import codesign
    from ._document import plant_from_dict
    from ._errors import JaxetcError
    from ._montecarlo import monte_carlo

    t0 = time.perf_counter()
    row = {c: "" for c in COLUMNS}
    row.update(point=point, l1=w[0], l2=w[1], l3=w[2], l4=w[3], time_scale=s, certified=False, key=key)
    try:
        plant = plant_from_dict(plant_d)
        d = codesign(plant, w, time_scale=s, polish=opts["polish"])
        l = d.lmi
        row.update(certified=True, mu=d.mu, eps=1.0 / d.eps1, alpha=l["alpha"], beta=l["beta"], L=d.L, T=d.T,
                   eps_mu=d.mu / d.eps1)
        r = monte_carlo(d, samples=opts["samples"], radius=opts["radius"], horizon=opts["horizon"], seed=opts["seed"],
                        devices=opts.get("devices"))
        lo, hi = r.tau_avg_ci
        row.update(tau_min=r.tau_min, tau_avg=r.tau_avg, tau_avg_lo=lo, tau_avg_hi=hi, events_per_ic=r.events_per_ic)
        if r.status_counts.get("ok", 0) != r.samples:
            row["reason"] = f"simulation status {r.status_counts}"
    except JaxetcError as exc:
        row["reason"] = str(exc).replace("\n", " ")
    except Exception as exc:  # a row with its reason, the sweep goes on
        row["reason"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")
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


def _worker_init():
    os.environ.setdefault("JAXETC_NO_HOST_DEVICES", "1")


def sweep(plant, weights_list, time_scales=(1.0,), samples=100, radius=25.0, horizon=20.0, seed=0, out=None,
          workers=1, polish=False, progress=False, force=False):
    """Run (or resume) a sweep; returns the rows sorted by point. With `out`, writes DIR/sweep.csv,
    DIR/sweep.json and DIR/sweep.png."""
    plant = load_plant(plant)
    if not (isinstance(workers, int) and workers >= 1):
        raise InputError(f"--workers: expected a positive integer, got {workers!r}")
    opts = {"samples": int(samples), "radius": float(radius), "horizon": float(horizon), "seed": int(seed),
            "polish": bool(polish)}
    pts = [(w, s) for s in time_scales for w in weights_list]
    keys = [_key(plant, w, s, opts) for w, s in pts]
    meta = {"plant": plant.to_dict(), "points": [{"weights": list(w), "time_scale": s} for w, s in pts], **opts}
    done = {}
    csv_path = None
    if out:
        d = Path(out)
        if d.exists() and not d.is_dir():
            raise InputError(f"--out: {out} exists and is not a directory")
        d.mkdir(parents=True, exist_ok=True)
        csv_path = d / "sweep.csv"
        meta_path = d / "sweep.json"
        if meta_path.exists() and not force:
            old = json.loads(meta_path.read_text())
            if {k: old.get(k) for k in ("plant", "samples", "radius", "horizon", "seed", "polish")} != \
                    {k: meta[k] for k in ("plant", "samples", "radius", "horizon", "seed", "polish")}:
                raise InputError(f"--out: {out} holds a sweep with other arguments; pass --force to start anew")
        if force and csv_path.exists():
            csv_path.unlink()
        atomic_write_text(meta_path, json.dumps(meta, indent=2) + "\n")
        existing = read_rows(csv_path)
        # drop a partial last line, keep complete rows
        atomic_write_text(csv_path, ",".join(COLUMNS) + "\n" + "".join(_line(r) for r in existing))
        done = {r["key"]: r for r in existing}
    todo = [(plant.to_dict(), w, s, opts, i, k) for i, ((w, s), k) in enumerate(zip(pts, keys)) if k not in done]
    results = []
    t0 = time.perf_counter()

    def emit(row):
        results.append(row)
        if csv_path is not None:
            fd = os.open(csv_path, os.O_WRONLY | os.O_APPEND)
            try:
                os.write(fd, _line(row).encode())
                os.fsync(fd)
            finally:
                os.close(fd)
        if progress:
            sys.stderr.write(f"\r  sweep: {len(results)}/{len(todo)} new points ({len(done)} already done), "
                             f"{time.perf_counter() - t0:.0f} s   ")
            sys.stderr.flush()

    if workers == 1 or len(todo) <= 1:
        for a in todo:
            emit(_point(a))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(processes=workers, initializer=_worker_init) as pool:
            for row in pool.imap_unordered(_point, [(a[0], a[1], a[2], {**a[3], "devices": 1}, a[4], a[5]) for a in todo]):
                emit(row)
    if progress and todo:
        sys.stderr.write("\n")
    rows = list(done.values()) + [{c: _fmt(r[c]) for c in COLUMNS} for r in results]
    rows = [r for r in rows if r["key"] in set(keys)]
    rows.sort(key=lambda r: int(r["point"]))
    if csv_path is not None:
        atomic_write_text(csv_path, ",".join(COLUMNS) + "\n" + "".join(_line(r) for r in rows))
        plot_sweep(rows, Path(out) / "sweep.png")
    return rows


def _f(r, k):
    try:
        return float(r[k])
    except (TypeError, ValueError):
        return float("nan")


def pareto_front(T, tau):
    """Indices of the points not dominated in (T, tau_avg), both to maximise."""
    idx = []
    for i in range(len(T)):
        if not (np.isfinite(T[i]) and np.isfinite(tau[i])):
            continue
        dom = any((T[j] >= T[i] and tau[j] >= tau[i]) and (T[j] > T[i] or tau[j] > tau[i]) for j in range(len(T))
                  if np.isfinite(T[j]) and np.isfinite(tau[j]))
        if not dom:
            idx.append(i)
    return idx


def plot_sweep(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if str(r["certified"]) == "True" and np.isfinite(_f(r, "tau_avg"))]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    if ok:
        T = np.array([_f(r, "T") for r in ok])
        tau = np.array([_f(r, "tau_avg") for r in ok])
        s = np.array([_f(r, "time_scale") for r in ok])
        pf = pareto_front(T, tau)
        ax = axes[0]
        sc = ax.scatter(T, tau, c=np.log10(s), cmap="viridis", s=25)
        pfo = sorted(pf, key=lambda i: T[i])
        ax.plot(T[pfo], tau[pfo], "r-o", mfc="none", ms=9, label="Pareto front")
        ax.set_xlabel("guaranteed T (s)")
        ax.set_ylabel("measured tau_avg (s)")
        ax.legend(fontsize=8)
        fig.colorbar(sc, ax=ax, label="log10 time scale")
        for ax, k, lab in ((axes[1], "eps_mu", "eps * mu"), (axes[2], "L", "L = |B2|")):
            v = np.array([_f(r, k) for r in ok])
            ax.scatter(v, tau, c=np.log10(s), cmap="viridis", s=25)
            ax.set_xscale("log" if k == "eps_mu" else "linear")
            ax.set_xlabel(lab)
            ax.set_ylabel("measured tau_avg (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"weight sweep: {len(ok)} certified points of {len(rows)}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cmd_sweep(args):
    from ._cli_sim import _pos_float, _pos_int

    w = parse_weights(args.weights, args.grid)
    ts = [float(v) for v in str(args.time_scales).split(",") if v.strip()]
    if not ts or not all(math.isfinite(v) and v > 0 for v in ts):
        raise InputError(f"--time-scales: expected positive numbers, got {args.time_scales!r}")
    out = args.out or "sweep_out"
    rows = sweep(args.plant, w, ts, samples=_pos_int(args.samples, "--samples"), radius=_pos_float(args.radius, "--radius"),
                 horizon=_pos_float(args.horizon, "--horizon"), seed=args.seed, out=out, workers=args.workers,
                 polish=args.polish, progress=not args.quiet, force=args.force)
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"jaxetc sweep: {len(rows)} points, {sum(r['certified'] == 'True' for r in rows)} certified -> {out}/sweep.csv, {out}/sweep.png")
        print(f"  {'weights':>28} {'s':>6} {'T':>9} {'eps*mu':>10} {'L':>7} {'tau_avg':>9}")
        for r in rows:
            wt = ",".join(f"{float(r[k]):g}" for k in ("l1", "l2", "l3", "l4"))
            if r["certified"] == "True":
                print(f"  {wt:>28} {float(r['time_scale']):6g} {float(r['T']):9.4g} {float(r['eps_mu']):10.4g} "
                      f"{float(r['L']):7.4g} {_f(r, 'tau_avg'):9.4g}")
            else:
                print(f"  {wt:>28} {float(r['time_scale']):6g}  failed: {r['reason']}")
    return 0


def add_parser(sub):
    p = sub.add_parser("sweep", help="co-design and evaluate over a list or grid of weights (and time scales)")
    p.add_argument("plant", metavar="PLANT")
    p.add_argument("--weights", default=None, help='"l1,l2,l3,l4;l1,l2,l3,l4;..."')
    p.add_argument("--grid", default=None, help='a template with one log range, e.g. "1,0,0,{1e-2..1e4:7}"')
    p.add_argument("--time-scales", default="1", help="comma-separated time scales crossed with the weights")
    p.add_argument("--samples", default="100")
    p.add_argument("--radius", default="25")
    p.add_argument("--horizon", default="20")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--polish", action="store_true")
    p.add_argument("--out", default=None, help="output directory (default sweep_out)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--force", action="store_true", help="discard a previous sweep in --out")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_sweep)
