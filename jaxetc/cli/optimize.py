"""`jaxetc optimize`: a design search with the simulator in the loop (Optuna), every candidate certified.

Files, all beside `--out FILE` (default `optimize.json`): the design document FILE (single objective), the
study's SQLite storage `STEM.optuna.db` (unless `--storage URL`), Optuna's history and parameter
importances `STEM_history.png`, `STEM_importances.png`; with `--pareto`, FILE holds the front (every
non-dominated design as a certified design document; `FILE#TRIAL` names one for `evaluate`, `simulate`, `tune`,
`compare`), with `STEM_pareto.csv` and `STEM_pareto.png`.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..design.guarantee import guarantee
from ..errors import InputError
from . import args as A


def _own_outputs(out: Path, storage: str, study: str) -> bool:
    """Whether `out` is the document this very study wrote (same storage, same study): a run killed after writing it
    but before its plots is then resumed by the same command, its outputs rewritten, without --force."""
    import json

    from ..studies import optimize as O

    try:
        doc = json.loads(out.read_text())
        docs = doc["designs"] if doc.get("jaxetc") == "pareto front" else [doc]
        o = docs[0]["info"]["optimize"]
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError):
        return False
    return o.get("storage") == O.storage._public_url(storage) and o.get("study") == study


def _paths(a, storage=None):
    from ..outputs import check_output_file

    out = Path(a.out if a.out is not None else "optimize.json")
    own = False
    stem = out.stem
    files = {}
    if a.pareto is None:
        files["design"] = out
    else:
        files["front"] = out  # every non-dominated design, each a certified design document (FILE#TRIAL reads one)
        files["csv"] = out.with_name(stem + "_pareto.csv")
        files["plot"] = out.with_name(stem + "_pareto.png")
    files["history"] = out.with_name(stem + "_history.png")
    files["importances"] = out.with_name(stem + "_importances.png")
    what = {
        "design": "--out",
        "front": "--out",
        "csv": "--out (its _pareto.csv)",
        "plot": "--out (its _pareto.png)",
        "history": "--out (its _history.png)",
        "importances": "--out (its _importances.png)",
    }
    # a run of this very study killed after its document but before the rest: the same command finishes it
    own = (
        storage is not None
        and out.is_file()
        and not all(p.exists() for k, p in files.items() if k != "importances")  # importances may be skipped
        and _own_outputs(out, storage, a.study)
    )
    return out, {k: check_output_file(p, a.force or own, what[k]) for k, p in files.items()}


def _g(v, fmt=".4g"):
    # None or NaN: not measured (an L2 gain without disturbance energy, a trial from before a figure was kept)
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _row(name, f, signal=False):
    return (
        f"  {name:<16} {_g(f['T']):>9} {_g(f['tau_avg']):>9} {_g(f['tau_min']):>9} {_g(f['cost']):>10} "
        f"{_g(f['cost_ratio']):>8} {_g(f['decay_rate'], '.3g'):>8}"
        # under a disturbance or noise: its figures (studies.optimize.SIGNAL_FIGURES), "—" where a row has none
        + ("".join(f" {_g(f.get(k)):>9}" for k in ("l2_gain", "ultimate_bound")) if signal else "")
    )


def cmd_optimize(a):
    from ..outputs import dumps
    from ..studies import optimize as O

    O.storage._optuna()  # the optional extra, before any work
    constraints = [O.parse_constraint(c) for c in (a.constraint or [])]
    pareto = O.parse_pareto(a.pareto) if a.pareto is not None else None
    if pareto is not None and a.maximize is not None:
        raise InputError("--pareto: give either --maximize (one objective) or --pareto (two), not both")
    maximize = a.maximize or "tau_avg"
    if a.workers > 1 and a.cluster:
        raise InputError("--workers: give either --workers (local processes) or --cluster, not both")
    out = Path(a.out if a.out is not None else "optimize.json")
    storage = a.storage if a.storage is not None else O.default_storage(out)
    out, files = _paths(a, storage)
    if a.cluster and O.storage._is_sqlite(storage) and not a.cluster.startswith("local:"):
        host = a.cluster.split("://", 1)[-1].split(":", 1)[0]
        if host not in ("localhost", "127.0.0.1", "::1"):
            raise InputError(
                "--storage: a SQLite file is not shared between machines; a remote --cluster needs a "
                "database server, e.g. --storage postgresql://user@host/db"
            )
    from ..studies.cluster import cluster_client

    with cluster_client(a.cluster) as executor:
        # with no feasible design, the error says what limits the search; nothing is written but the study
        res = O.optimize(
            a.plant,
            maximize=maximize,
            constraints=constraints,
            trials=a.trials if a.trials is not None else O.DEFAULT_TRIALS,
            samples=a.samples,
            horizon=a.horizon,
            radius=a.radius,
            seed=a.seed,
            storage=storage,
            study=a.study,
            pareto=pareto,
            workers=a.workers,
            client=executor.client if executor is not None else None,
            cost_q=a.cost_q,
            cost_r=a.cost_r,
            force=a.force,
            progress=not a.quiet,
            out=out,
            rule=a.rule,
            loss=a.loss,
            delay=a.delay,
            disturbance=a.disturbance,
            noise=a.noise,
        )
    written, notes = [], []
    if pareto is None:
        res.best.save(files["design"])
        written.append(files["design"])
    else:
        from ..outputs import dumps, write_text

        write_text(files["front"], dumps(O.front_document(res), indent=2) + "\n")
        O.pareto_csv(res.pareto, files["csv"])
        O.pareto_plot(res, files["plot"])
        written += [files["front"], files["csv"], files["plot"]]
    notes = O.study_plots(res, files["history"], files["importances"])
    written += [p for k, p in files.items() if k in ("history", "importances") and p.exists()]
    if a.json:
        d = res.to_dict()
        d["written"] = [str(p) for p in written]
        d["notes"] = notes
        if res.best is not None:
            d["guarantee"] = guarantee(res.best)
        print(dumps(d))
        return 0
    c = res.trials
    goal = f"pareto {','.join(res.objective)}" if pareto is not None else f"maximize {res.objective[0]}"
    print(
        f"jaxetc optimize: {goal}"
        + (f" subject to {', '.join(map(str, res.constraints))}" if res.constraints else "")
        + f" ({res.config['samples']} initial conditions, seed {res.config['seed']}, {res.config['horizon']:g} s)"
    )
    print(
        f"  trials: {c['finished']} finished of {c['budget']} ({c['run_here']} run now): {c['complete']} simulated, "
        f"{c['feasible']} feasible, {c['not_certified']} without a certified design, {c['not_simulated']} with T "
        f"below a bound, {c['failed']} failed; {c['retried']} retried; {res.wall_s:.0f} s"
    )
    conds = []  # what every evaluation ran under (the study's record): the guarantees are the nominal loop's
    if res.config.get("loss"):
        conds.append(
            f"lost packets {res.config['loss']['p']:g}"
            + (f" (at most {res.config['loss']['m']} in a row)" if res.config["loss"].get("m") else "")
        )
    if res.config.get("delay"):
        conds.append(f"delay {float(res.config['delay'])!r} s")
    for k, v in (res.config.get("environment") or {}).items():
        conds.append(f"{k} {v}")
    if conds:
        print(
            f"  every evaluation under: {', '.join(conds)} (the same draws for every candidate); the guarantees are "
            "the nominal loop's"
        )
    print(f"  study {res.study!r} in {O.storage._public_url(res.storage)}")
    signal = bool(res.config.get("environment"))  # the tables add the signal's figures
    hdr = f"  {'':<16} {'T':>9} {'tau_avg':>9} {'tau_min':>9} {'cost':>10} {'cost/cont':>8} {'decay':>8}" + (
        f" {'l2_gain':>9} {'ult_bound':>9}" if signal else ""
    )
    if pareto is None:
        b, o = res.best, res.best.info["optimize"]
        p = o["params"]
        print(
            f"  winner: trial #{o['trial']}, weights {', '.join(f'{w:.4g}' for w in p['weights'])}, time scale "
            f"{p['time_scale']:.4g}, eps1 = {b.eps1:.6g} ({p['eps1_rel']:.3g} mu0), mu = {b.mu:.6g}, T = {b.T:.6g} s "
            f"(MASP {b.masp:.6g}), L = {b.L:.4g}, {'CERTIFIED' if b.certified else 'NOT CERTIFIED'}"
        )
        fr = o["fresh"]
        print(
            f"  measured on fresh initial conditions ({fr['samples']}, seed {fr['seed']}), the paper's designs on the same:"
        )
        print(hdr)
        print(_row("winner (fresh)", res.fresh, signal))
        print(_row("winner (search)", res.search, signal))
        for k, v in res.paper.items():
            if "skipped" in v:
                print(f"  {k}: not evaluated ({v['skipped']})")
                continue
            print(_row(k, v["fresh"], signal) + ("" if v["fresh_feasible"] else "  (constraints not met)"))
        unmet = [k for k, ok in fr["constraints_met"].items() if not ok]
        if unmet:
            print(
                f"  warning: on the fresh conditions the winner does not meet {', '.join(unmet)} "
                "(it met them on the search's); more --samples make the search's figures closer"
            )
        print(
            f"  tau_avg on fresh conditions: {res.fresh['tau_avg']:.4g} s, 95% CI [{res.fresh['tau_avg_ci'][0]:.4g}, "
            f"{res.fresh['tau_avg_ci'][1]:.4g}]"
        )
    else:
        print(f"  {len(res.pareto)} non-dominated certified designs meeting the constraints (search conditions):")
        print(hdr)
        for r in res.pareto:
            print(_row(f"#{r['trial']}", r, signal))
        for k, v in res.paper.items():
            if "skipped" in v:
                print(f"  {k}: not evaluated ({v['skipped']})")
                continue
            print(_row(k, v["search"], signal) + ("" if v["feasible"] else "  (constraints not met)"))
    for n in notes:
        print(f"  note: {n}")
    print("  written: " + ", ".join(str(p) for p in written))
    return 0


def add_parser(sub):
    from ..studies.optimize import DEFAULT_TRIALS

    p = sub.add_parser("optimize", help="search weights, time scale and trigger for a measured objective (Optuna)")
    p.add_argument("plant", metavar="PLANT", help="plant JSON {A, B, C}, a design document, or donkers2012")
    p.add_argument(
        "--maximize", default=None, metavar="FIGURE", help="the figure to maximise: tau_avg (default), tau_min or T"
    )
    p.add_argument(
        "--constraint",
        action="append",
        default=None,
        metavar="NAME<=V",
        help="a bound on a Monte Carlo mean, repeatable: T>=0.07, cost<=3700, decay_rate<=-0.2, "
        "cost_ratio<=1.5, tau_min>=..., tau_avg>=...; under --disturbance also l2_gain<=... (the empirical L2 gain "
        "w -> xp) and ultimate_bound<=... (operators <=, >=, <, >)",
    )
    p.add_argument(
        "--pareto",
        default=None,
        metavar="A,B",
        help="two figures, e.g. tau_avg,cost (or tau_avg,l2_gain under --disturbance): the non-dominated designs "
        "(NSGA-II): --out FILE holds every one of them as a "
        "certified design document (jaxetc evaluate FILE#TRIAL reads one), with FILE_pareto.csv and .png",
    )
    p.add_argument(
        "--trials",
        type=A.trials,
        default=None,
        help=f"finished trials in the study (a resumed study runs the missing ones; default {DEFAULT_TRIALS})",
    )
    p.add_argument(
        "--samples",
        type=A.samples,
        default=100,
        help="initial conditions per trial, the same for all (default 100); the winner is re-evaluated "
        "on 10x as many fresh ones",
    )
    p.add_argument("--horizon", type=A.positive_number, default=20.0, help="simulated time in seconds (default 20)")
    p.add_argument(
        "--radius", type=A.positive_number, default=25.0, help="radius of the ball of initial conditions (default 25)"
    )
    p.add_argument(
        "--seed",
        type=A.seed,
        default=0,
        help="seed of the sampler and of the initial conditions (default 0; fresh ones: seed + 1)",
    )
    p.add_argument(
        "--storage",
        default=None,
        metavar="URL",
        help="Optuna RDB storage (default sqlite:///STEM.optuna.db beside --out); postgresql://... or "
        "mysql://... to share a study between machines",
    )
    p.add_argument(
        "--study", default="optimize", metavar="NAME", help="the study's name in the storage (default optimize)"
    )
    p.add_argument("--workers", type=A.workers, default=1, help="local worker processes sharing the study (default 1)")
    p.add_argument(
        "--rule",
        choices=("rule14", "dynamic"),
        default="rule14",
        help="the triggering rule of the designs: rule14 (the paper's, default) or dynamic (its lam and theta "
        "searched with the design; docs/dynamic-rule.md)",
    )
    A.add_cost_options(p)
    p.add_argument(
        "--out",
        default=None,
        metavar="FILE",
        help="the design document (default optimize.json); the storage and the figures go beside it",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite the output files, and discard a study of that name run with other arguments",
    )
    A.add_channel_options(
        p,
        "lost packets in every evaluation of the search (jaxetc/channel.py; default none)",
        "a constant delay in seconds of the held values' updates in every evaluation (a candidate whose T is "
        "not above it is not simulated; default none)",
        environment=True,
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    A.add_cluster_option(p)
    p.set_defaults(func=cmd_optimize)
