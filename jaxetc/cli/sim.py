"""`jaxetc simulate` (one trajectory) and `jaxetc evaluate` (Monte Carlo)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from .. import checks, rules
from ..design.guarantee import describe, guarantee
from ..environment import BURST_BELOW
from ..errors import InputError
from ..outputs import OutputDir, check_output_file, dumps, write_text
from . import args as A

EVALUATE_FILES = ["summary.json", "per_ic.csv", "histogram.png"]
SMALL_FOR_A_CLUSTER = 50_000  # below this, a cluster's compilation on every worker outweighs its cores
MAX_SAMPLED_POINTS = 100_000  # points of simulate's sampled trajectory (--dt, --csv, --plot)
MAX_TEXT_BYTES = 1 << 30  # a CSV of initial conditions larger than this is parsed slowly and into much more memory


def load_z0_file(path) -> np.ndarray:
    if str(path) == "":
        raise InputError("--z0-file: expected a file path, got an empty string")
    p = Path(path)
    if not p.is_file():
        raise InputError(f"--z0-file: no such file {path}")
    size = p.stat().st_size
    if size == 0:
        raise InputError(f"--z0-file: {path} is empty")
    if p.suffix != ".npy" and size > MAX_TEXT_BYTES:
        raise InputError(
            f"--z0-file: {path} is {size / 2**20:.0f} MiB of text, more than {MAX_TEXT_BYTES >> 20} MiB; "
            "give the initial conditions as .npy"
        )
    try:
        if p.suffix == ".npy":
            a = np.load(p, allow_pickle=False, mmap_mode="r")
            if a.size * 8 > checks.MAX_BUFFER_BYTES:
                raise InputError(
                    f"--z0-file: {path} holds {a.size:,} numbers, more than "
                    f"{checks.MAX_BUFFER_BYTES // 8:,} (8 bytes each) fit"
                )
            a = np.array(a)
        else:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                a = np.loadtxt(p, delimiter="," if p.suffix == ".csv" else None, ndmin=2)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"--z0-file: cannot read {path} as .npy or CSV ({type(exc).__name__})") from None
    a = np.asarray(a)
    if a.size == 0:
        raise InputError(f"--z0-file: {path} holds no initial condition")
    if a.dtype.kind not in "iuf":
        raise InputError(f"--z0-file: {path} must hold numbers")
    if a.ndim > 2:
        raise InputError(f"--z0-file: {path} holds an array of shape {a.shape}; expected one initial condition a row")
    a = np.atleast_2d(a.astype(float))
    if not np.all(np.isfinite(a)):
        raise InputError(f"--z0-file: {path} holds NaN or infinite values")
    return a


def _sizes(src) -> tuple[int, int]:
    """`(nx, nz)` of a design from its document alone (NumPy): `x = (xp, xc)` (`xp` for a static gain), `z = (x, e)`."""
    from ..document import load_design

    cl = load_design(src).closed_loop
    return cl.nx, cl.nx + cl.ne


def _channel_record(system) -> dict:
    """The rule and its parameters, the lost packets and the delay of a run, as its JSON records them."""
    out: dict = {"rule": {"kind": system.kind, **system.rule.fields()}}
    if system.loss is not None:
        out["loss"] = system.loss.to_dict()
    if system.delay is not None:
        out["delay"] = system.delay
    if system.env is not None:
        out["environment"] = system.env.to_dict()
        out["burst_below"] = system.burst_below
    return out


def _order(src) -> tuple[str, str]:
    """The parts of `z = (x, e)` in words, for messages: `x = (xp, xc)`, `e = (e_y, e_u)`; `x = xp`, `e = e_y` for a
    static gain."""
    from ..document import load_design

    if load_design(src).controller.static:
        return "x = xp", "e = e_y"
    return "x = (xp, xc)", "e = (e_y, e_u)"


def design_and_system(a):
    """The design, its guarantee for the chosen scheme (refused unless --allow-uncertified when it does not
    hold), and the simulator's system."""
    from ..document import load_design
    from . import SIM_LIBS, shielded_import

    design = load_design(a.design)
    if a.mode is not None:  # KIND[:KEY=VALUE...]: the rule's parameters go into the design's trigger
        kind, params = rules.parse_spec(a.mode, "--mode")
        if params or rules.rule_class(kind).own_dwell:
            design = design.for_rule(kind, params)
        a.mode = kind
    g = guarantee(design, a.mode, a.h)
    if g["status"] in ("fails", "uncertified") and not a.allow_uncertified:
        raise InputError(
            f"DESIGN {a.design}: the guarantee does not hold ({'; '.join(g['reasons'])}); "
            "pass --allow-uncertified to simulate it anyway"
        )
    shielded_import(*SIM_LIBS)
    from ..sim.system import HybridSystem

    cq = getattr(a, "cost_q", None)
    cr = getattr(a, "cost_r", None)
    try:
        system = HybridSystem.from_design(
            design,
            mode=a.mode,
            h=a.h,
            sigma=a.dh_sigma,
            eps=a.dh_eps,
            cost_q=cq,
            cost_r=cr,
            loss=a.loss,
            delay=getattr(a, "delay", None),
            env=_environment(a),
        )
    except (OverflowError, ZeroDivisionError) as exc:  # a table of the simulator beyond float64
        kind = a.mode or design.trigger_extra.get("kind", "rule14")
        h = a.h if a.h is not None else design.trigger_extra.get("h")
        raise InputError(
            f"DESIGN {a.design}: the simulator's tables are beyond float64 ({type(exc).__name__}) for "
            f"mode {kind}, gamma = {design.gamma:.3g}, T = {design.T:.3g}"
            + (f", --h {h:.3g}" if h is not None else "")
            + "; a smaller --h or T"
        ) from None
    burst = getattr(a, "burst_below", None)
    if burst is not None:
        if system.env is None:
            raise InputError("--burst-below: the count of short intervals is a figure of --disturbance or --noise")
        system = dataclasses.replace(system, burst_below=burst)
    notes = []
    if system.loss is not None:
        notes.append(
            f"nominal: the guarantee assumes every packet arrives; {system.loss.p:g} of the transmissions are lost "
            "here (--loss), which it does not cover"
        )
    if system.delay is not None:
        notes.append(
            f"nominal: the guarantee assumes no delay; the held values are updated {system.delay!r} s after each "
            "transmission here (--delay), which it does not cover"
        )
    if system.env is not None:
        notes.append(
            "nominal: the guarantee assumes no disturbance and no measurement noise; "
            + ", ".join(f"{k} {v}" for k, v in system.env.to_dict().items())
            + " here, which it does not cover (only practical convergence is left)"
        )
    if notes:
        g["channel"] = "; ".join(notes)
    return design, g, system


def _environment(a):
    """The run's disturbance and noise from `--disturbance`, `--noise` (None: the design's, if any)."""
    w, v = getattr(a, "disturbance", None), getattr(a, "noise", None)
    if w is None and v is None:
        return None
    from ..environment import Environment

    return Environment(w, v)  # inactive (zero signals): none, whatever the design's environment


def _gain(v) -> str:
    """An empirical L2 gain as printed: n/a where the disturbance brought no energy (`l2_w = 0`: noise alone, a zero
    or a late signal), where sqrt(l2_x / l2_w) has no value."""
    return f"{v:.4g}" if A.is_finite(v) else "n/a (no disturbance energy over the horizon: l2_w = 0)"


def cmd_simulate(a):
    plot = check_output_file(a.plot, a.force, "--plot") if a.plot is not None else None
    csvp = check_output_file(a.csv, a.force, "--csv") if a.csv is not None else None
    if plot is not None and csvp is not None and plot.resolve() == csvp.resolve():
        raise InputError("--csv: the same file as --plot")
    # the inputs that need no simulator, checked before the heavy imports (a bad --z0 took 5 s to be refused)
    z0 = checks.numbers_list(a.z0, "--z0")
    nx, nz = _sizes(a.design)
    if len(z0) != nz:
        xs, es = _order(a.design)
        raise InputError(f"--z0: expected {nz} values ({xs}: {nx}, then {es}: {nz - nx}), got {len(z0)}")
    if a.dt is not None and a.horizon / a.dt > MAX_SAMPLED_POINTS:
        raise InputError(
            f"--dt: {a.horizon / a.dt:.3g} points on the grid over {a.horizon:g} s; at most "
            f"{MAX_SAMPLED_POINTS:,} (a larger --dt or a shorter --horizon)"
        )
    design, g, system = design_and_system(a)
    from ..stats.simulate import simulate

    checks.initial_size(max(abs(v) for v in z0), system.homogeneous, system.kind, "--z0", a.dtype)
    dt = a.dt
    if dt is None and (plot is not None or csvp is not None):
        dt = a.horizon / 2000.0
    if dt is not None and a.horizon / dt > MAX_SAMPLED_POINTS:
        # the states are reconstructed on the host point by point (a matrix exponential each, about a millisecond)
        raise InputError(
            f"--dt: {a.horizon / dt:.3g} points on the grid over {a.horizon:g} s; at most "
            f"{MAX_SAMPLED_POINTS:,} (a larger --dt or a shorter --horizon)"
        )
    res = simulate(
        system, z0, horizon=a.horizon, dtype=a.dtype, max_events=a.max_events, max_steps=a.max_steps, dt=dt, seed=a.seed
    )
    res = res.__class__(**{**res.__dict__, "guarantee": g})
    if csvp is not None:
        res.to_csv(csvp)
    if plot is not None:
        res.plot(plot)
    if a.json:
        d = res.to_dict()
        if a.dt is None:
            d.pop("trajectory", None)
        d.update(_channel_record(system))
        d["seed"] = a.seed  # the draws of the lost packets and the signals (condition 0 of this seed)
        print(dumps(d))
    else:
        iet = res.inter_event_times
        print(f"jaxetc simulate ({res.mode}): {res.n_events} transmissions in {a.horizon:g} s, status {res.status}")
        print(f"  guarantee: {describe(g)}")
        if res.n_events:
            print(f"  first transmission at {res.event_times[0]:.6g} s")
        if iet.size:
            print(f"  inter-transmission times: min {iet.min():.6g}, mean {iet.mean():.6g}, max {iet.max():.6g} s")
        if res.n_lost is not None:
            print(
                f"  lost packets: {res.n_lost} of the {res.n_events} transmissions (--loss {system.loss}, "
                f"the draws of seed {a.seed})"
            )
        base = (
            f"continuous feedback {res.cost_continuous:.6g}, ratio {res.cost_ratio:.4g}"
            if np.isfinite(res.cost_continuous)
            else "no continuous-feedback baseline"
        )
        print(f"  cost {res.cost:.6g} ({base}), decay rate {res.decay_rate:.4g} /s")
        if res.robustness is not None:
            rb = res.robustness
            print(
                f"  under the signals: empirical L2 gain w -> xp {_gain(rb.get('l2_gain'))}, ultimate bound max |xp| "
                f"over [H/2, H] {rb['ultimate_bound']:.4g}, {rb['bursts']} inter-transmission times below "
                f"{system.burst_below:g} s"
            )
        for what, p in (("plot", plot), ("trajectory", csvp)):
            if p is not None:
                print(f"  {what} written to {p}")
    return 0 if res.status == "ok" else 1


def cmd_evaluate(a):
    od = None
    if a.out is not None:
        OutputDir.check(a.out, EVALUATE_FILES, a.force)  # before any work
    z0 = load_z0_file(a.z0_file) if a.z0_file is not None else None  # before the heavy imports
    nz = _sizes(a.design)[1] if z0 is not None else None
    if z0 is not None and z0.shape[1] != nz:
        xs, es = _order(a.design)
        raise InputError(f"--z0-file: expected {nz} columns ({xs}, then {es}), got {z0.shape[1]}")
    design, g, system = design_and_system(a)
    from ..stats.driver import monte_carlo
    from ..stats.export import CsvWriter

    if z0 is not None:
        checks.initial_size(float(np.max(np.abs(z0))), system.homogeneous, system.kind, "--z0-file", a.dtype)
    else:
        checks.initial_size(a.radius, system.homogeneous, system.kind, "--radius", a.dtype)
    spec_key = {
        "design": design.to_dict(),
        "mode": system.kind,
        "h": system.h,
        "samples": a.samples,
        "radius": a.radius,
        "horizon": a.horizon,
        "seed": a.seed,
        "z0_file": str(a.z0_file),
        "dtype": a.dtype,
        "cost": not a.no_cost,
        "cost_q": a.cost_q,
        "cost_r": a.cost_r,
        "first_events": a.first_events,
    }
    if system.env is not None:
        spec_key["environment"] = system.env.to_dict()
        if system.burst_below != BURST_BELOW:  # the default keeps the keys of the folders it wrote
            spec_key["burst_below"] = system.burst_below
    # not the chunk size: a resumed run without --chunk-size keeps its chunk store's, and the store refuses another
    if a.out is not None:
        od = OutputDir(a.out, EVALUATE_FILES, a.force, key=spec_key)
        from . import INTERRUPT_HINT

        INTERRUPT_HINT[0] = (
            f"the finished chunks are kept in {od.staging}: rerun the same command to resume (--force starts anew)"
        )
    from ..studies.cluster import cluster_client

    csvw = None
    try:
        with cluster_client(a.cluster) as executor:
            if executor is not None and a.samples < SMALL_FOR_A_CLUSTER and a.z0_file is None:
                from ..progress import note

                note(
                    f"{a.samples:,} conditions on a cluster: each worker compiles the kernel first (at 10,000 "
                    "conditions on local:2 that was 51 s of 87 s), so one process is likely faster at this size"
                )
            csvw = CsvWriter(od.path("per_ic.csv"), atomic=False) if od is not None else None
            res = monte_carlo(
                system,
                samples=a.samples,
                radius=a.radius,
                horizon=a.horizon,
                seed=a.seed,
                z0=z0,
                chunk=a.chunk,
                chunk_size=a.chunk_size,
                devices=a.devices,
                dtype=a.dtype,
                progress=not a.quiet,
                first_events=a.first_events,
                histogram=od is not None,
                max_steps=a.max_steps,
                cost=not a.no_cost,
                keep_rows=od is None,
                store=od.path("chunks") if od is not None else None,
                force_store=a.force,
                executor=executor,
                rows_sink=(lambda r: csvw.write(r["rows"], r["start"])) if csvw is not None else None,
            )
        if csvw is not None:
            csvw.close()
            csvw = None
    except InputError:
        if csvw is not None:
            csvw.abort()
            csvw = None
        if od is not None:  # refused (a size, a cluster's address): no staging folder left behind
            od.discard()
        raise
    finally:
        if csvw is not None:
            csvw.abort()
    summary = res.to_dict()
    summary["design_T"] = design.T
    summary.update(_channel_record(system))
    summary["guarantee"] = g
    if od is not None:
        write_text(od.path("summary.json"), dumps(summary, indent=2) + "\n")
        res.plot_histogram(
            od.path("histogram.png"), title=f"{a.design}: {res.mode}, {res.samples} initial conditions, {a.horizon:g} s"
        )
        od.commit()
    if a.json:
        print(dumps(summary))
    else:
        lo, hi = res.tau_avg_ci
        print(f"jaxetc evaluate ({res.mode}): {res.samples} initial conditions, radius {a.radius:g}, {a.horizon:g} s")
        print(f"  guarantee: {describe(g)}")
        print(f"  tau_min = {res.tau_min:.6g} s   tau_avg = {res.tau_avg:.6g} s  (95% CI {lo:.6g} .. {hi:.6g})")
        print(
            f"  mean of per-condition averages = {res.tau_avg_per_ic:.6g} s; {res.events_per_ic:.1f} transmissions per condition"
        )
        if system.loss is not None and "lost" in res.figures:  # (the figures are committed already)
            nl = res.summary("lost")
            frac = nl["mean"] / res.events_per_ic if res.events_per_ic > 0 else math.nan
            print(
                f"  lost packets: {nl['mean']:.4g} of them per condition (95% CI {nl['ci'][0]:.4g} .. {nl['ci'][1]:.4g}), "
                f"{frac:.4g} of all transmissions (--loss {system.loss})"
            )
        if not a.no_cost:
            c, r, d = res.summary("cost"), res.summary("cost_ratio"), res.summary("decay_rate")
            print(
                f"  cost = {c['mean']:.6g} (95% CI {c['ci'][0]:.6g} .. {c['ci'][1]:.6g}), cost / continuous feedback = "
                f"{r['mean']:.4g}, decay rate = {d['mean']:.4g} /s"
            )
            if system.env is not None:
                lg, ub = res.summary("l2_gain"), res.summary("ultimate_bound")
                gain = (
                    f"{lg['mean']:.4g} (95% CI {lg['ci'][0]:.4g} .. {lg['ci'][1]:.4g})"
                    if A.is_finite(lg["mean"])
                    else _gain(None)
                )
                print(f"  empirical L2 gain w -> xp = {gain}, ultimate bound max |xp| over [H/2, H] = {ub['mean']:.4g}")
        if system.env is not None:
            b = res.summary("bursts")
            print(
                f"  bursts: {b['mean']:.4g} inter-transmission times below {system.burst_below:g} s per condition (mean)"
            )
        print(
            f"  status: {res.status_counts}; wall {res.wall_s:.2f} s + compilation {res.compile_s:.2f} s, "
            f"{res.ic_seconds_per_s:.0f} IC-s/s on "
            + (
                f"{res.devices} device(s)"
                if executor is None
                else f"{res.meta['workers_used']} of {res.meta['workers']} worker(s), {res.devices} device(s) each"
            )
        )
        if executor is not None and 0 < res.meta["workers_used"] < res.meta["workers"]:
            print(
                f"  note: {res.meta['chunks']} chunk(s) for {res.meta['workers']} workers: a smaller --chunk-size "
                "spreads the run"
            )
        if res.meta.get("resumed_chunks"):
            print(
                f"  resumed: {res.meta['resumed_chunks']} of {res.meta['chunks']} chunks kept from the interrupted run; "
                "the throughput counts the others"
            )
        if od is not None:
            print(f"  written: {od.target}/summary.json, per_ic.csv, histogram.png")
    return 0


def add_parsers(sub):
    p = sub.add_parser("simulate", help="simulate one trajectory of the hybrid model (5)-(6) under a trigger")
    A.add_sim_options(p)
    A.add_cost_options(p)
    p.add_argument("--z0", required=True, help="x(0) then e(0), comma-separated (tau(0) = 0)")
    p.add_argument("--max-events", type=A.max_events, default=200_000, help="transmissions kept (default 200000)")
    p.add_argument(
        "--dt",
        type=A.positive_number,
        default=None,
        help="seconds: sample x_p, x_c, y, uhat, e, |z| on this grid (and at each transmission), in the JSON",
    )
    p.add_argument(
        "--seed",
        type=A.seed,
        default=0,
        help="seed of the draws of --loss, --disturbance and --noise: those of condition 0 of this seed in evaluate "
        "(default 0)",
    )
    A.add_output_file(p, "the sampled trajectory as CSV (default grid: horizon / 2000)", "--csv")
    A.add_output_file(p, "a plot: plant state, held input, transmissions, inter-transmission times (PNG)", "--plot")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("evaluate", help="Monte Carlo statistics of inter-transmission times and control performance")
    A.add_sim_options(p)
    A.add_cost_options(p)
    p.add_argument("--samples", type=A.samples, default=10_000, help="initial conditions (default 10000)")
    p.add_argument(
        "--radius",
        type=A.positive_number,
        default=25.0,
        help="radius of the ball of initial conditions in (x, e) (default 25)",
    )
    p.add_argument("--seed", type=A.seed, default=0, help="seed of the initial conditions (default 0)")
    p.add_argument(
        "--z0-file", default=None, help="initial conditions from a .npy or CSV file (one per row), instead of the ball"
    )
    p.add_argument(
        "--lanes",
        dest="chunk",
        type=A.lanes,
        default=None,
        help="lanes per device: conditions simulated side by side (default 1024, fewer for small batches)",
    )
    p.add_argument("--chunk", dest="chunk", type=A.lanes, action=A.deprecated, new="--lanes", help=argparse.SUPPRESS)
    p.add_argument(
        "--chunk-size",
        type=A.chunk_size,
        default=None,
        help="conditions per chunk (the unit of resuming and of work on a cluster; default: one launch of all devices)",
    )
    p.add_argument("--devices", type=A.positive_int, default=None, help="XLA devices to shard over (default all)")
    p.add_argument(
        "--first-events", type=A.first_events, default=0, help="keep the first K transmission times per condition"
    )
    p.add_argument(
        "--no-cost",
        action="store_true",
        help="skip the control figures (cost, continuous baseline, decay rate; under a signal also the L2 norms and "
        "gains and the ultimate bound; bursts are kept)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="folder for summary.json, per_ic.csv and histogram.png, written whole; a killed run resumes from its finished chunks",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    A.add_cluster_option(p)
    p.set_defaults(func=cmd_evaluate)
