"""`jaxetc tune`, `sweep`, `compare`, `reproduce`, `bench` (`optimize` is `jaxetc.cli.optimize`)."""

from __future__ import annotations

import json
import math
import sys

from .. import checks
from ..design.guarantee import guarantee
from ..errors import InputError
from ..outputs import OutputDir, check_output_file, dumps, write_text
from . import args as A


def _cluster(a):
    from ..studies.cluster import cluster_client

    return cluster_client(getattr(a, "cluster", None))


def cmd_tune(a):
    from ..document import load_design
    from ..studies.tune import tune

    out = check_output_file(a.out, a.force) if a.out is not None else None
    plot = a.plot
    if plot is None and out is not None:
        plot = str(out.with_name(out.stem + "_tune.png"))
    plot = check_output_file(plot, a.force, "--plot") if plot is not None else None
    design = load_design(a.design)
    g = guarantee(design, "rule14")
    if not g["holds"] and not a.allow_uncertified:
        raise InputError(
            f"DESIGN {a.design}: its guarantee does not hold ({'; '.join(g['reasons'])}); tune re-certifies "
            "every trigger of (8) for its controller, pass --allow-uncertified to start from it anyway"
        )
    with _cluster(a) as executor:
        res = tune(
            design,
            eps1_grid=a.eps1_grid,
            samples=a.samples,
            radius=a.radius,
            horizon=a.horizon,
            seed=a.seed,
            criterion=a.criterion,
            progress=not a.quiet,
            max_cost_ratio=a.max_cost_ratio,
            max_decay_rate=a.max_decay_rate,
            cost_q=a.cost_q,
            cost_r=a.cost_r,
            executor=executor,
            rule=a.rule,
            lam_grid=a.lam_grid,
            theta_grid=a.theta_grid,
        )
    if out is not None:
        res.best.save(out)
    if plot is not None:
        res.plot(plot)
    if a.json:
        d = res.to_dict()
        d["guarantee"] = guarantee(res.best)
        print(dumps(d))
    else:
        print(
            f"jaxetc tune: {len(res.rows)} values of eps1, {sum(r['certified'] for r in res.rows)} certified, "
            f"criterion {res.criterion} ({res.samples} initial conditions, {res.horizon:g} s)"
        )
        dyn = a.rule == "dynamic"
        bt = res.best.trigger_dict()
        print(
            f"  {'eps1':>10} {'mu':>10} {'T':>9}"
            + (f" {'lam':>8} {'theta':>8}" if dyn else "")
            + f" {'tau_avg':>9} {'tau_min':>9} {'cost/cont':>9} {'decay':>8}"
        )
        for r in res.rows:
            if r["certified"]:
                chosen = r["eps1"] == res.best.eps1 and (not dyn or (r["lam"], r["theta"]) == (bt["lam"], bt["theta"]))
                mark = " <" if chosen else ("" if r["feasible"] else "  (constraint not met)")
                print(
                    f"  {r['eps1']:10.4g} {r['mu']:10.4g} {r['T']:9.4g}"
                    + (f" {r['lam']:8.3g} {r['theta']:8.3g}" if dyn else "")
                    + f" {r['tau_avg']:9.4g} {r['tau_min']:9.4g} {r['cost_ratio']:9.4g} {r['decay_rate']:8.3g}{mark}"
                )
            else:
                print(f"  {r['eps1']:10.4g}  not certified: {r['reason']}")
        b = res.best
        print(
            f"  chosen: eps1 = {b.eps1:.6g}, mu = {b.mu:.6g}, T = {b.T:.6g}"
            + (f", dynamic rule lam = {bt['lam']:.6g}, theta = {bt['theta']:.6g}" if dyn else "")
            + f", tau_avg = {b.info['tune']['tau_avg']:.6g}"
        )
        for what, p in (("design", out), ("plot", plot)):
            if p is not None:
                print(f"  {what} written to {p}")
    return 0


def cmd_sweep(a):
    from ..studies.sweep import parse_weights, sweep

    w = parse_weights(a.weights, a.grid)
    ts = checks.numbers_list(a.time_scales, "--time-scales")
    out = a.out if a.out is not None else "sweep_out"
    with _cluster(a) as executor:
        rows = sweep(
            a.plant,
            w,
            ts,
            samples=a.samples,
            radius=a.radius,
            horizon=a.horizon,
            seed=a.seed,
            out=out,
            workers=a.workers,
            polish=a.polish,
            progress=not a.quiet,
            force=a.force,
            cost_q=a.cost_q,
            cost_r=a.cost_r,
            executor=executor,
        )
    if a.json:
        print(dumps(rows))
    else:
        print(
            f"jaxetc sweep: {len(rows)} points, {sum(r['certified'] == 'True' for r in rows)} certified -> {out}/sweep.csv, {out}/sweep.png"
        )
        print(f"  {'weights':>28} {'s':>6} {'T':>9} {'eps*mu':>10} {'L':>7} {'tau_avg':>9} {'cost':>9} {'decay':>8}")
        f = lambda r, k: float(r[k]) if r[k] not in ("", None) else float("nan")  # noqa: E731
        for r in rows:
            wt = ",".join(f"{float(r[k]):g}" for k in ("l1", "l2", "l3", "l4"))
            if r["certified"] == "True":
                print(
                    f"  {wt:>28} {float(r['time_scale']):6g} {f(r, 'T'):9.4g} {f(r, 'eps_mu'):10.4g} {f(r, 'L'):7.4g} "
                    f"{f(r, 'tau_avg'):9.4g} {f(r, 'cost'):9.4g} {f(r, 'decay_rate'):8.3g}"
                )
            else:
                print(f"  {wt:>28} {float(r['time_scale']):6g}  failed: {r['reason']}")
    return 0


def cmd_reproduce(a):
    from ..studies.reproduce import reproduce

    with _cluster(a) as executor:
        values, report = reproduce(
            out=a.out,
            samples=a.samples,
            quick=a.quick,
            quiet=a.quiet,
            force=a.force,
            cost_q=a.cost_q,
            cost_r=a.cost_r,
            executor=executor,
        )
    if a.json:
        print(dumps(values))
    else:
        print(report)
        print(f"written: {a.out}/report.md, table1.csv, tradeoff.png, fig2_*.png, hist_*.png")
    return 0


COMPARE_FILES = ["compare.csv", "compare.json", "compare.png"]


def cmd_compare(a):
    import csv
    import io

    from ..studies.compare import compare, parse_rule

    specs = [s for s in a.rules.split(",") if s.strip()]
    for s in specs:  # unknown kinds and bad parameters, before any work
        parse_rule(s)
    od = OutputDir(a.out, COMPARE_FILES, a.force) if a.out is not None else None
    try:
        with _cluster(a) as executor:
            res = compare(
                a.design,
                specs,
                samples=a.samples,
                radius=a.radius,
                horizon=a.horizon,
                seed=a.seed,
                cost_q=a.cost_q,
                cost_r=a.cost_r,
                executor=executor,
                progress=not a.quiet,
                loss=a.loss,
                delay=a.delay,
                disturbance=a.disturbance,
                noise=a.noise,
                burst_below=a.burst_below,
            )
    except InputError:
        if od is not None:  # refused (a rule's delay, a design's E or environment): no staging folder left behind
            od.discard()
        raise
    if od is not None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        cols = res.columns
        w.writerow(cols)
        for r in res.rows:
            w.writerow(["" if r[c] is None else (repr(float(r[c])) if isinstance(r[c], float) else r[c]) for c in cols])
        write_text(od.path("compare.csv"), buf.getvalue())
        write_text(od.path("compare.json"), dumps(res.to_dict(), indent=2) + "\n")
        res.plot(od.path("compare.png"))
        od.commit()
    if a.json:
        print(dumps(res.to_dict()))
        return 0
    print(
        f"jaxetc compare: {len(res.rows)} rules on the same {res.samples} initial conditions (seed {res.seed}, radius "
        f"{res.radius:g}), {res.horizon:g} s"
    )
    if res.loss is not None:
        print(
            f"  lost packets: {res.loss['p']:g} of the transmissions (the same draws for every rule); the guarantees "
            "are the nominal loop's: they assume every packet arrives"
        )
    if res.delay is not None:
        print(
            f"  delay: the held values are updated {res.delay!r} s after each transmission, for every rule; the "
            "guarantees are the nominal loop's: they assume no delay"
        )
    env = res.environment
    if env is not None:
        print(
            "  environment: "
            + ", ".join(f"{k} {v}" for k, v in env.items())
            + " (the same draws for every rule); the guarantees are the nominal loop's: they assume neither"
        )
    print(
        f"  {'rule':<34} {'guarantee':>12} {'T':>9} {'tau_min':>9} {'tau_avg [95% CI]':>28} {'cost':>9} {'cost/cont':>9} "
        f"{'decay':>7}"
        + (f" {'lost':>9}" if res.loss is not None else "")
        + (f" {'l2_gain':>9} {'ult_bound':>9} {'bursts':>9}" if env is not None else "")
    )
    g = lambda v, f=".4g": "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, f)  # noqa: E731
    for r in res.rows:
        ci = f"{g(r['tau_avg'])} [{g(r['tau_avg_lo'])}, {g(r['tau_avg_hi'])}]"
        print(
            f"  {r['rule']:<34} {r['guarantee']:>12} {g(r['T']):>9} {g(r['tau_min']):>9} {ci:>28} {g(r['cost']):>9} "
            f"{g(r['cost_ratio']):>9} {g(r['decay_rate'], '.3g'):>7}"
            + (f" {g(r['lost']):>9}" if res.loss is not None else "")
            + (f" {g(r['l2_gain']):>9} {g(r['ultimate_bound']):>9} {g(r['bursts']):>9}" if env is not None else "")
        )
    if env is not None and any(not A.is_finite(r.get("l2_gain")) for r in res.rows):
        print("  l2_gain —: no disturbance energy over the horizon (l2_w = 0: noise alone, a zero or a late signal)")
    if od is not None:
        print(f"  written: {od.target}/compare.csv, compare.json, compare.png")
    return 0


def cmd_bench(a):
    from ..plots import bench as plot_bench
    from ..studies.bench import FLOOR_FILE, bench, table

    peers = tuple(p.strip() for p in a.peers.split(",") if p.strip())
    bad = [p for p in peers if p not in ("scipy", "diffrax", "numpy")]
    if bad:
        raise InputError(f"--peers: expected a subset of scipy,diffrax,numpy, got {','.join(bad)}")
    if a.check and "numpy" not in peers:
        raise InputError("--check: needs the numpy peer (--peers ...,numpy)")
    od = OutputDir(a.out, ["bench.json", "bench.png"], a.force) if a.out is not None else None
    res = bench(quick=a.quick, peers=peers, progress=not a.quiet, startup=not a.no_startup, cluster=a.cluster)
    if od is not None:
        write_text(od.path("bench.json"), dumps(res, indent=2) + "\n")
        plot_bench(res, od.path("bench.png"))
        od.commit()
    if a.json:
        print(dumps(res))
    else:
        print(table(res))
    if a.check:
        floor = json.loads(FLOOR_FILE.read_text())["ratio_vs_numpy_quick"]
        ratio = res.get("ratio_vs_numpy")
        if ratio < floor:
            print(
                f"jaxetc: error: performance regression: jaxetc / NumPy = {ratio:.2f}x, below the floor {floor}x "
                f"({FLOOR_FILE.name})",
                file=sys.stderr,
            )
            return 1
        print(f"performance check passed: jaxetc / NumPy = {ratio:.1f}x >= floor {floor}x")
    return 0


def _add_common_sample(p):
    """The initial conditions of a study's evaluations: the same for every point (common random numbers)."""
    p.add_argument(
        "--samples", type=A.samples, default=100, help="initial conditions per point, the same for all (default 100)"
    )
    p.add_argument(
        "--radius", type=A.positive_number, default=25.0, help="radius of the ball of initial conditions (default 25)"
    )
    p.add_argument("--horizon", type=A.positive_number, default=20.0, help="simulated time in seconds (default 20)")
    p.add_argument("--seed", type=A.seed, default=0, help="seed of the initial conditions (default 0)")


def _add_run_flags(p, force: str, json: str, quiet: str) -> None:
    """--force, --json, --quiet (their help per command) and --cluster."""
    p.add_argument("--force", action="store_true", help=force)
    p.add_argument("--json", action="store_true", help=json)
    p.add_argument("--quiet", action="store_true", help=quiet)
    A.add_cluster_option(p)


def add_parsers(sub):
    p = sub.add_parser("tune", help="choose the certified trigger of (8) with the largest measured tau_avg")
    p.add_argument(
        "design", metavar="DESIGN", help="design document (JSON) or a shipped design: its controller is kept"
    )
    p.add_argument(
        "--eps1-grid",
        default=None,
        help="a,b,c | log:LO:HI:N | rel:LO:HI:N, relative to the design's eps1 (default rel:1e-3:1e2:26)",
    )
    p.add_argument(
        "--rule",
        choices=("rule14", "dynamic"),
        default="rule14",
        help="the rule of the triggers: rule14 (the paper's, default) or dynamic (each certified trigger under the "
        "dynamic rule for every lam, theta of --lam-grid, --theta-grid; docs/dynamic-rule.md)",
    )
    p.add_argument("--lam-grid", default=None, help="with --rule dynamic: a,b,c | log:LO:HI:N (default 0.01,0.1,1,10)")
    p.add_argument("--theta-grid", default=None, help="with --rule dynamic: a,b,c | log:LO:HI:N (default 0.1,1,10)")
    _add_common_sample(p)
    p.add_argument(
        "--criterion",
        choices=("tau_avg", "T"),
        default="tau_avg",
        help="what the chosen trigger maximises (default tau_avg)",
    )
    p.add_argument(
        "--max-cost-ratio",
        type=A.positive_number,
        default=None,
        help="only triggers whose mean cost / continuous-feedback cost is at most R",
    )
    p.add_argument(
        "--max-decay-rate",
        type=A.finite_number,
        default=None,
        help="only triggers whose mean decay rate (1/s) is at most D (negative: converging at least that fast)",
    )
    A.add_cost_options(p)
    A.add_output_file(p, "the chosen design document")
    A.add_output_file(p, "the plot of T and tau_avg against eps1 (default: beside --out, NAME_tune.png)", "--plot")
    p.add_argument(
        "--allow-uncertified", action="store_true", help="start from a design whose own guarantee does not hold"
    )
    _add_run_flags(p, "overwrite --out and --plot if they exist", "print the result as JSON", "no progress bar")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("sweep", help="co-design and evaluate over a list or grid of weights (and time scales)")
    p.add_argument("plant", metavar="PLANT", help="plant JSON {A, B, C}, a design document, or donkers2012")
    which = p.add_mutually_exclusive_group(required=True)  # refused by argparse, before any heavy import
    which.add_argument("--weights", default=None, help='LMI weights "l1,l2,l3,l4;l1,l2,l3,l4;..."')
    which.add_argument("--grid", default=None, help='a template with one log range, e.g. "1,0,0,{1e-2..1e4:7}"')
    p.add_argument(
        "--time-scales",
        default="1",
        help="comma-separated time scales (relative to the plant's) crossed with the weights (default 1)",
    )
    _add_common_sample(p)
    p.add_argument("--polish", action="store_true", help="polish each co-designed trigger through (8)")
    A.add_cost_options(p)
    p.add_argument("--out", default=None, metavar="DIR", help="output folder, resumable (default sweep_out)")
    p.add_argument(
        "--workers", type=A.workers, default=1, help="local worker processes (default 1, as optimize: this process)"
    )
    _add_run_flags(p, "discard a previous sweep in --out", "print the rows as JSON", "no progress bar")
    p.set_defaults(func=cmd_sweep)

    from . import optimize

    optimize.add_parser(sub)

    p = sub.add_parser("reproduce", help="the paper's example end to end: Table I, Figure 2, and beyond (the main job)")
    p.add_argument(
        "--out",
        default="reproduce_out",
        metavar="DIR",
        help="output folder (default reproduce_out), written whole at the end",
    )
    p.add_argument("--samples", type=A.samples, default=10_000, help="size of the large sample (default 10000)")
    p.add_argument(
        "--quick", action="store_true", help="a reduced run for CI (100 conditions only, coarse tuning grid)"
    )
    A.add_cost_options(p)
    _add_run_flags(p, "overwrite a previous report in --out", "print the table as JSON", "no progress messages")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("compare", help="one design under several triggering rules, on common random numbers")
    p.add_argument("design", metavar="DESIGN", help="design document (JSON) or a shipped design")
    p.add_argument(
        "--rules",
        default="rule14,periodic,decentralized",
        help="comma-separated rules kind[:key=value...], e.g. rule14,petc:h=0.01,periodic,decentralized:sigma=1e-3 "
        "(default rule14,periodic,decentralized)",
    )
    _add_common_sample(p)
    A.add_cost_options(p)
    A.add_channel_options(
        p,
        "lost packets, the same draws for every rule (common random numbers; jaxetc/channel.py)",
        "a constant delay in seconds of the held values' updates, for every rule (below each one's dwell time or "
        "sampling period)",
        environment=True,
        bursts=True,
    )
    p.add_argument(
        "--out", default=None, metavar="DIR", help="folder for compare.csv, compare.json, compare.png, written whole"
    )
    _add_run_flags(p, "overwrite a previous comparison in --out", "print the table as JSON", "no progress bar")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("bench", help="throughput against SciPy, diffrax and a NumPy reference, side by side")
    p.add_argument("--quick", action="store_true", help="a short run for CI (a minute)")
    p.add_argument(
        "--peers",
        default="scipy,diffrax,numpy",
        help="peers to run (default scipy,diffrax,numpy; diffrax needs jaxetc[bench])",
    )
    p.add_argument(
        "--check", action="store_true", help="fail when the ratio to NumPy falls below the floor in bench_floor.json"
    )
    p.add_argument("--no-startup", action="store_true", help="skip the measurement of a repeated run's fixed overhead")
    p.add_argument("--out", default=None, metavar="DIR", help="folder for bench.json and bench.png")
    p.add_argument("--force", action="store_true", help="overwrite a previous bench in --out")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    A.add_cluster_option(p)
    p.set_defaults(func=cmd_bench)
