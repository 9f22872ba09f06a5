"""`jaxetc simulate` and `jaxetc evaluate` (and the commands that build on them)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ._errors import InputError
from ._model import positive_number

MODES = ("continuous", "periodic", "petc", "decentralized")


def _pos_float(text, what):
    return positive_number(text, what)


def _pos_int(text, what):
    try:
        v = int(str(text).replace("_", ""))
    except (TypeError, ValueError):
        try:
            f = float(text)
        except (TypeError, ValueError):
            raise InputError(f"{what}: expected a positive integer, got {text!r}") from None
        if not (math.isfinite(f) and f == int(f)):
            raise InputError(f"{what}: expected a positive integer, got {text!r}")
        v = int(f)
    if v <= 0:
        raise InputError(f"{what}: expected a positive integer, got {text!r}")
    return v


def _pair_arg(text, what):
    if text is None:
        return None
    vals = [v for v in str(text).split(",") if v != ""]
    try:
        out = [float(v) for v in vals]
    except ValueError:
        raise InputError(f"{what}: expected one or two numbers (y node, u node), got {text!r}") from None
    if len(out) not in (1, 2) or not all(math.isfinite(v) and v >= 0 for v in out):
        raise InputError(f"{what}: expected one or two numbers >= 0, got {text!r}")
    return out


def load_z0_file(path) -> np.ndarray:
    p = Path(path)
    if not p.exists():
        raise InputError(f"--z0-file: no such file {path}")
    try:
        if p.suffix == ".npy":
            a = np.load(p, allow_pickle=False)
        else:
            a = np.loadtxt(p, delimiter="," if p.suffix == ".csv" else None, ndmin=2)
    except Exception as exc:
        raise InputError(f"--z0-file: cannot read {path} as .npy or CSV ({exc})") from None
    return np.atleast_2d(np.asarray(a, dtype=float))


def _prepare_out_dir(out, names, force):
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    if d.exists() and not force:
        clash = [n for n in names if (d / n).exists()]
        if clash:
            raise InputError(f"--out: {out} already holds {', '.join(clash)}; pass --force to overwrite")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _system(args):
    from ._document import load_design
    from ._sim import HybridSystem

    design = load_design(args.design)
    h = _pos_float(args.h, "--h") if args.h is not None else None
    return design, HybridSystem.from_design(design, mode=args.mode, h=h, sigma=_pair_arg(args.sigma, "--sigma"),
                                            eps=_pair_arg(args.eps, "--eps"))


def cmd_simulate(args):
    from ._sim import simulate

    horizon = _pos_float(args.horizon, "--horizon")
    if args.plot and os.path.exists(args.plot) and not args.force:
        raise InputError(f"--plot: {args.plot} exists already; pass --force to overwrite it")
    _, system = _system(args)
    try:
        z0 = [float(v) for v in str(args.z0).split(",") if v.strip() != ""]
    except ValueError:
        raise InputError(f"--z0: expected comma-separated numbers, got {args.z0!r}") from None
    if len(z0) != system.nz:
        raise InputError(f"--z0: expected {system.nz} values (x: {system.nx}, then e: {system.nz - system.nx}), got {len(z0)}")
    if not all(math.isfinite(v) for v in z0):
        raise InputError("--z0: expected finite values, got NaN or inf")
    res = simulate(system, z0, horizon=horizon, dtype=args.dtype, max_events=args.max_events)
    if args.plot:
        res.plot(args.plot)
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        iet = res.inter_event_times
        print(f"jaxetc simulate ({res.mode}): {res.n_events} transmissions in {horizon:g} s, status {res.status}")
        if res.n_events:
            print(f"  first transmission at {res.event_times[0]:.6g} s")
        if iet.size:
            print(f"  inter-transmission times: min {iet.min():.6g}, mean {iet.mean():.6g}, max {iet.max():.6g} s")
        if args.plot:
            print(f"  plot written to {args.plot}")
    return 0 if res.status == "ok" else 1


def cmd_evaluate(args):
    from ._document import atomic_write_text
    from ._montecarlo import monte_carlo

    horizon = _pos_float(args.horizon, "--horizon")
    samples = _pos_int(args.samples, "--samples")
    radius = _pos_float(args.radius, "--radius")
    if args.out:
        out = _prepare_out_dir(args.out, ["summary.json", "per_ic.csv", "histogram.png"], args.force)
    design, system = _system(args)
    z0 = load_z0_file(args.z0_file) if args.z0_file else None
    res = monte_carlo(system, samples=samples, radius=radius, horizon=horizon, seed=args.seed, z0=z0,
                      chunk=args.chunk, devices=args.devices, dtype=args.dtype, progress=not args.quiet,
                      first_events=args.first_events, histogram=bool(args.out))
    summary = res.to_dict()
    summary["design_T"] = design.T
    if args.out:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
        res.to_csv(out / "per_ic.csv")
        res.plot_histogram(out / "histogram.png", title=f"{args.design}: {res.mode}, {res.samples} initial conditions, {horizon:g} s")
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi = res.tau_avg_ci
        print(f"jaxetc evaluate ({res.mode}): {res.samples} initial conditions, radius {radius:g}, {horizon:g} s")
        print(f"  tau_min = {res.tau_min:.6g} s   tau_avg = {res.tau_avg:.6g} s  (95% CI {lo:.6g} .. {hi:.6g})")
        print(f"  mean of per-condition averages = {res.tau_avg_per_ic:.6g} s; {res.events_per_ic:.1f} transmissions per condition")
        print(f"  status: {res.status_counts}; wall {res.wall_s:.2f} s + compilation {res.compile_s:.2f} s, "
              f"{res.ic_seconds_per_s:.0f} IC-s/s on {res.devices} device(s)")
        if args.out:
            print(f"  written: {out}/summary.json, per_ic.csv, histogram.png")
    return 0


def _common(p):
    p.add_argument("design", metavar="DESIGN", help="design document (JSON) or a shipped design (paper-19, paper-21a, paper-21b)")
    p.add_argument("--horizon", default="20", help="simulated time in seconds (default 20)")
    p.add_argument("--mode", choices=MODES, default=None, help="triggering scheme (default: the design's trigger.kind, else continuous)")
    p.add_argument("--h", default=None, help="step (continuous, decentralized) or period (periodic, petc)")
    p.add_argument("--sigma", default=None, help="decentralized: sigma_y[,sigma_u] (default 1e-3)")
    p.add_argument("--eps", default=None, help="decentralized: eps_y[,eps_u] (default 1e-3)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--json", action="store_true")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")


def add_parsers(sub):
    p = sub.add_parser("simulate", help="simulate one trajectory of the hybrid model (5)-(6) under a trigger")
    _common(p)
    p.add_argument("--z0", required=True, help="x(0) then e(0), comma-separated (tau(0) = 0)")
    p.add_argument("--plot", default=None, help="write the inter-transmission times against time (Figure 2) to FILE")
    p.add_argument("--max-events", type=int, default=200_000)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("evaluate", help="Monte Carlo statistics of inter-transmission times")
    _common(p)
    p.add_argument("--samples", default="10000", help="number of initial conditions (default 10000)")
    p.add_argument("--radius", default="25", help="radius of the ball of initial conditions in (x, e) (default 25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--z0-file", default=None, help="initial conditions from a .npy or CSV file (one per row)")
    p.add_argument("--chunk", type=int, default=None, help="lanes per device (default 1024, fewer for small batches); each runs a queue of conditions")
    p.add_argument("--devices", type=int, default=None, help="XLA devices to shard over (default all)")
    p.add_argument("--first-events", type=int, default=0, help="keep the first K transmission times per condition")
    p.add_argument("--out", default=None, help="directory for summary.json, per_ic.csv and histogram.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)

    from . import _cli_study

    _cli_study.add_parsers(sub)
