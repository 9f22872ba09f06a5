"""`reproduce`: the paper's example end to end, and what each of jaxetc's knobs buys.

Table I's protocol: initial conditions uniform in the ball of radius 25 in `(x, e)`, `tau(0) = 0`, 20 s;
100 conditions as in the paper, and a large sample (10,000 by default) with the same seed. Every row also
gets its control performance: the cost `J = int xp' Q xp + uhat' R uhat` (default Q = I, R = 0), `J / J_cont`
against the same controller with continuous feedback, and the decay rate over the second half.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

from .. import checks
from ..design.guarantee import guarantee
from ..document import Design
from ..outputs import OutputDir, write_text

__all__ = ["reproduce", "build_rows", "CSV_COLUMNS"]

WEIGHTS = {"19": (1.0, 1.0, 1.0, 0.0), "21a": (1.0, 1.0, 1.0, 1.0), "21b": (1.0, 0.0, 0.0, 1e4)}
LABEL = {"19": "(19), l = 1,1,1", "21a": "(21), l = 1,1,1,1", "21b": "(21), l = 1,0,0,1e4"}
DYNAMIC_ROW = (0.1, 1.0)  # lam, theta of Table I's dynamic row (the example of the rule)
CSV_COLUMNS = [
    "row",
    "description",
    "mode",
    "certified",
    "T",
    "mu",
    "eps",
    "L",
    "alpha",
    "beta",
    "eps_mu",
    "tau_min_100",
    "tau_avg_100",
    "tau_avg_100_lo",
    "tau_avg_100_hi",
    "samples_large",
    "tau_min_large",
    "tau_avg_large",
    "tau_avg_large_lo",
    "tau_avg_large_hi",
    "events_per_ic_large",
    "cost",
    "cost_lo",
    "cost_hi",
    "cost_ratio",
    "decay_rate",
    "guarantee",
    "periodic_in_effect",
    "slowest_mode_s",
    "slowest_period_s",
    "decay_window_s",
    "decay_rate_window",
    "paper_T",
    "paper_mu",
    "paper_eps",
    "paper_L",
    "paper_tau_min",
    "paper_tau_avg",
]


@dataclasses.dataclass
class Row:
    slug: str
    description: str
    design: Design
    mode: str = "rule14"
    h: float | None = None
    paper: dict | None = None
    large_cap: int | None = None  # evaluate the large sample with at most this many conditions
    results: dict = dataclasses.field(default_factory=dict)


def _say(msg, quiet):
    if not quiet:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()


def build_rows(quick: bool, quiet: bool, tune_samples: int, cost_q=None, cost_r=None):
    from ..design.baselines import observer_based_controller
    from ..design.codesign import codesign
    from ..design.emulation import emulate
    from ..design.trigger import polish
    from ..document import load_design
    from ..examples import PAPER_ROWS, donkers2012, paper_design
    from .tune import tune

    plant = donkers2012()
    rows = []
    grid = "rel:1e-3:1e1:5" if quick else "rel:1e-3:1e2:26"
    for k, w in WEIGHTS.items():
        pr = PAPER_ROWS[f"paper-{k}"]
        paper = {
            "T": pr["T"],
            "mu": pr["mu"],
            "eps": pr["eps"],
            "L": pr["L"],
            "tau_min": pr["tau_min"],
            "tau_avg": pr["tau_avg"],
        }
        _say(f"  designing {LABEL[k]} ...", quiet)
        rows.append(
            Row(
                f"paper_{k}",
                f"paper {LABEL[k]}: printed controller and trigger",
                load_design(paper_design(f"paper-{k}")),
                paper=paper,
            )
        )
        ours = codesign(plant, w)
        rows.append(Row(f"ours_{k}", f"ours {LABEL[k]}, time scale 1", ours, paper=paper))
        rows.append(Row(f"ours_{k}_polish", f"ours {LABEL[k]} + polished trigger (8)", polish(ours)))
        _say(f"  tuning the trigger of ours {LABEL[k]} ...", quiet)
        tuned = tune(ours, eps1_grid=grid, samples=tune_samples, cost_q=cost_q, cost_r=cost_r).best
        rows.append(Row(f"ours_{k}_tuned", f"ours {LABEL[k]} + trigger tuned by measured tau_avg", tuned))
        auto = codesign(plant, w, time_scale="auto", polish=True)
        rows.append(
            Row(
                f"ours_{k}_auto",
                f"ours {LABEL[k]} at time scale {(auto.lmi or {})['time_scale']:.3g} (auto) + polish",
                auto,
            )
        )
    _say("  alternatives ...", quiet)
    obs = observer_based_controller(plant)
    rows.append(
        Row(
            "emulation_lqg",
            "emulation: LQG observer-based controller (Q = I, R = 1) + trigger of (8), weights 1,1",
            emulate(plant, obs),
        )
    )
    ours19 = next(r.design for r in rows if r.slug == "ours_19")
    rows.append(
        Row(
            "time_triggered",
            f"time-triggered at the MASP: ours (19) controller, period T = {ours19.T:.4g}",
            ours19,
            mode="periodic",
            h=ours19.T,
        )
    )
    ours21b = next(r.design for r in rows if r.slug == "ours_21b")
    rows.append(
        Row(
            "petc_1e-4",
            "PETC, h = 1e-4 (as Meng et al.): ours (21), l = 1,0,0,1e4, its rule checked every h",
            ours21b,
            mode="petc",
            h=1e-4,
            paper={"T": 1e-4, "tau_min": 1e-4},
            large_cap=1000,
        )
    )
    lam, theta = DYNAMIC_ROW
    rows.append(
        Row(
            "dynamic",
            f"dynamic rule (lam = {lam:g}, theta = {theta:g}) on ours (21), l = 1,0,0,1e4",
            ours21b.with_trigger(kind="dynamic", lam=lam, theta=theta, eta0=0.0),
            mode="dynamic",
        )
    )
    p19 = next(r.design for r in rows if r.slug == "paper_19")
    rows.append(
        Row(
            "donkers_heemels",
            "Donkers & Heemels 2012, decentralised, sigma = eps = 1e-3, on the paper's (19) printed controller",
            p19,
            mode="decentralized",
            paper={"T": 6.5e-9, "tau_min": 4.8055e-6, "tau_avg": 2.2905e-4},
            large_cap=1000,
        )
    )
    return rows


DECAY_WINDOW = 10.0  # the decay rate's window in Table I's protocol: the second half of its 20 s
DECAY_MODES = 3.0  # the window of `decay_rate_window`: at least 3 time constants and one period of the slowest mode
DECAY_MAX_WINDOW = 300.0


def decay_window(design: Design) -> float:
    """The window (s) of `decay_rate_window`: `DECAY_MODES` time constants and one period (where it oscillates) of
    the closed loop's slowest mode under continuous feedback (`_slowest_mode`), at least Table I's 10 s, at most
    DECAY_MAX_WINDOW (and 10 s where A1 is not Hurwitz: the rate is positive whatever the window)."""
    m = _slowest_mode(design)
    tc, period = m["slowest_mode_s"], m["slowest_period_s"]
    if not math.isfinite(tc):
        return DECAY_WINDOW
    need = max(DECAY_MODES * tc, period if math.isfinite(period) else 0.0)
    return min(max(DECAY_WINDOW, need), DECAY_MAX_WINDOW)


def _evaluate(row: Row, samples_large: int, quiet: bool, cost_q=None, cost_r=None, executor=None):
    from ..sim.system import HybridSystem
    from ..stats.driver import monte_carlo

    system = HybridSystem.from_design(row.design, mode=row.mode, h=row.h, cost_q=cost_q, cost_r=cost_r)
    r100 = monte_carlo(system, samples=100, radius=25.0, horizon=20.0, seed=0, histogram=True, keep_rows=False)
    n = samples_large if row.large_cap is None else min(samples_large, row.large_cap)
    rl = (
        r100
        if n == 100
        else monte_carlo(
            system,
            samples=n,
            radius=25.0,
            horizon=20.0,
            seed=0,
            progress=not quiet,
            histogram=True,
            keep_rows=False,
            executor=executor,
        )
    )
    # the decay rate over a window long against the slowest closed-loop mode: 100 conditions (Table I's first
    # sample) run for twice the window, the rate over its second half, where Table I's window is too short
    w = decay_window(row.design)
    rate = rl.summary("decay_rate")["mean"]
    if w > DECAY_WINDOW:
        rd = monte_carlo(system, samples=100, radius=25.0, horizon=2 * w, seed=0, keep_rows=False)
        rate = rd.summary("decay_rate")["mean"]
    row.results = {
        "r100": r100,
        "rl": rl,
        "system": system,
        "guarantee": guarantee(row.design, row.mode, row.h),
        "decay_window": (w, rate),
    }
    return row


def _num(v, fmt="{:.4g}"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return fmt.format(v)


def _slowest_mode(design: Design) -> dict:
    """The closed loop's slowest mode under continuous feedback: its time constant `1 / -Re(lambda)` and, for an
    oscillating one, its period `2 pi / |Im(lambda)|` (s); the decay rate's window must be long against both."""
    lam = np.linalg.eigvals(design.closed_loop.A1)
    s = lam[np.argmax(lam.real)]
    tc = 1.0 / -float(s.real) if s.real < 0 else math.inf
    return {"slowest_mode_s": tc, "slowest_period_s": 2 * math.pi / abs(float(s.imag)) if s.imag else math.inf}


def _row_values(row: Row) -> dict:
    d = row.design
    r100, rl = row.results["r100"], row.results["rl"]
    lmi = d.lmi or {}
    cont = row.mode in ("rule14", "dynamic")  # the trigger's gamma, eps1 and T are the rule's
    T = d.T if cont else (row.h if row.mode in ("periodic", "petc") else None)
    vals = {
        "row": row.slug,
        "description": row.description,
        "mode": row.mode,
        "certified": bool(d.certified) if cont or row.mode == "periodic" else "",
        "T": T,
        "mu": d.mu if cont else None,
        "eps": (1.0 / d.eps1) if cont else None,
        "L": d.L,
        "alpha": lmi.get("alpha")
        if row.slug.startswith("ours") and "tuned" not in row.slug and "polish" not in row.slug
        else None,
        "beta": lmi.get("beta")
        if row.slug.startswith("ours") and "tuned" not in row.slug and "polish" not in row.slug
        else None,
        "eps_mu": d.mu / d.eps1 if cont else None,
        "tau_min_100": r100.tau_min,
        "tau_avg_100": r100.tau_avg,
        "tau_avg_100_lo": r100.tau_avg_ci[0],
        "tau_avg_100_hi": r100.tau_avg_ci[1],
        "samples_large": rl.samples,
        "tau_min_large": rl.tau_min,
        "tau_avg_large": rl.tau_avg,
        "tau_avg_large_lo": rl.tau_avg_ci[0],
        "tau_avg_large_hi": rl.tau_avg_ci[1],
        "events_per_ic_large": rl.events_per_ic,
        "cost": rl.summary("cost")["mean"],
        "cost_lo": rl.summary("cost")["ci"][0],
        "cost_hi": rl.summary("cost")["ci"][1],
        "cost_ratio": rl.summary("cost_ratio")["mean"],
        "decay_rate": rl.summary("decay_rate")["mean"],
        "guarantee": row.results["guarantee"]["status"],
        # every interval equal to the dwell time: the trigger never waits past T (a periodic scheme in effect)
        "periodic_in_effect": bool(
            T and math.isfinite(rl.tau_avg) and abs(rl.tau_min - T) <= 1e-9 * T and abs(rl.tau_avg - T) <= 1e-9 * T
        ),
        **_slowest_mode(d),
        "decay_window_s": row.results["decay_window"][0],
        "decay_rate_window": row.results["decay_window"][1],
    }
    p = row.paper or {}
    for k in ("T", "mu", "eps", "L", "tau_min", "tau_avg"):
        vals[f"paper_{k}"] = p.get(k)
    return vals


def _write_csv(path, values):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for v in values:
        w.writerow(["" if v[c] is None else (repr(v[c]) if isinstance(v[c], float) else v[c]) for c in CSV_COLUMNS])
    write_text(path, buf.getvalue())


def _report(values, rows, args_d, wall, out: Path) -> str:
    from .. import __version__

    L = []
    L.append("# jaxetc reproduce: Abdelrahim, Postoyan, Daafouz, Nešić (CDC 2014), example (20)\n")
    L.append(
        f"Generated by `jaxetc reproduce` (jaxetc {__version__}) on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"{platform.machine()}, Python {platform.python_version()}; wall time {wall:.0f} s. Arguments: `{json.dumps(args_d)}`.\n"
    )
    L.append(
        "Protocol of Table I: initial conditions uniform in the ball of radius 25 in (x, e), tau(0) = 0, 20 s of "
        "simulated time, seed 0. `tau_avg` pools all inter-transmission intervals (sum of (t_n - t_1) over sum of "
        "(n - 1)); the interval is a 95% CI of that ratio estimator. `T` is the guaranteed dwell time (for PETC and "
        "time-triggered rows: the period). Every co-designed, polished, tuned and emulation trigger below is "
        "certified in float64 (condition (8) with a Lyapunov matrix, A1 Hurwitz, T < MASP); the paper's printed "
        "rows are evaluated as printed (4 digits; the T of (19) is slightly above the MASP (15) of its printed "
        "gamma and L, so its guarantee fails; the other two are certified by a Lyapunov matrix found for them).\n"
    )
    L.append(
        "Control performance beside the transmissions (large sample): `J` the mean cost int_0^20 |x_p|^2 dt "
        f"(Q = {args_d.get('cost_q', 1)} I, R = {args_d.get('cost_r', 0)} I), `J / J_cont` the mean ratio to the same controller "
        "with continuous feedback from the same x(0), and the decay rate (ln|x(20)| - ln|x(10)|) / 10 (negative: "
        "converging); beside it the decay rate over a window W chosen from the closed loop's slowest mode under "
        f"continuous feedback (at least {DECAY_MODES:g} of its time constants and one of its periods, {DECAY_WINDOW:g} to "
        f"{DECAY_MAX_WINDOW:g} s): (ln|x(2W)| - ln|x(W)|) / W over 100 conditions run for 2W, the same rate where "
        "W is 10 s. Fewer transmissions from a controller that barely moves the state is no progress.\n"
    )
    L.append("## Table I, ours beside the paper's\n")
    L.append(
        "| row | guarantee | T | mu | eps | L | eps·mu | tau_min (100) | tau_avg (100) [95% CI] | tau_avg (large) [95% CI] | J | J / J_cont | decay rate | decay rate over W (W) | paper: T / mu / eps / L | paper: tau_min / tau_avg |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    window = DECAY_WINDOW
    for v in values:
        periodic = " (periodic in effect)" if v["periodic_in_effect"] else ""
        slow = " †" if v["decay_window_s"] > window else ""
        longw = f"{_num(v['decay_rate_window'], '{:.3g}')} ({v['decay_window_s']:.3g} s)"
        paper_a = (
            " / ".join(_num(v[f"paper_{k}"]) for k in ("T", "mu", "eps", "L"))
            if any(v[f"paper_{k}"] is not None for k in ("T", "mu", "eps", "L"))
            else ""
        )
        paper_b = (
            " / ".join(_num(v[f"paper_{k}"]) for k in ("tau_min", "tau_avg"))
            if any(v[f"paper_{k}"] is not None for k in ("tau_min", "tau_avg"))
            else ""
        )
        L.append(
            f"| {v['description']} | {v['guarantee']} | {_num(v['T'])} | {_num(v['mu'])} | {_num(v['eps'])} | {_num(v['L'])} | {_num(v['eps_mu'])} | "
            f"{_num(v['tau_min_100'])} | {_num(v['tau_avg_100'])} [{_num(v['tau_avg_100_lo'])}, {_num(v['tau_avg_100_hi'])}] | "
            f"{_num(v['tau_avg_large'])} [{_num(v['tau_avg_large_lo'])}, {_num(v['tau_avg_large_hi'])}] (n = {v['samples_large']}){periodic} | "
            f"{_num(v['cost'])} | {_num(v['cost_ratio'], '{:.3g}')} | {_num(v['decay_rate'], '{:.3g}')}{slow} | {longw} | {paper_a} | {paper_b} |"
        )
    L.append("")
    L.append(
        "`guarantee`: Theorem 1's, re-checked now in float64 for the row's scheme (A1 Hurwitz, T < MASP (15), "
        "condition (8) with a P: the design's own, or one found by the Lyapunov search for a printed row; for the "
        "dynamic rule also lam > 0, theta >= 0, eta0 >= 0, docs/dynamic-rule.md); PETC and "
        'the decentralised rule are not covered by it. "periodic in effect": every interval of the large sample '
        "equals T, so the trigger never waits past the dwell time. † the decay rate's window (the second half, 10 s) "
        "is shorter than 3 time constants or one period of the slowest closed-loop mode (`slowest_mode_s`, "
        "`slowest_period_s` in table1.csv): that rate is of a transient, not of the asymptotic decay; the next "
        "column's window is long enough (`decay_window_s`, `decay_rate_window`).\n"
    )
    cert = [v for v in values if v["mode"] == "rule14" and v["certified"]]
    best = max(cert, key=lambda v: v["tau_avg_large"])
    p21b = next(v for v in values if v["row"] == "paper_21b")
    L.append(
        f"Fewest transmissions with the same guarantee (global asymptotic stability and a certified dwell time): "
        f"**{best['description']}**, tau_avg = {best['tau_avg_large']:.4g} s, {best['tau_avg_large'] / p21b['tau_avg_large']:.1f} times the "
        f"paper's best row evaluated by the same engine ({p21b['tau_avg_large']:.4g} s), with T = {best['T']:.4g} s; its cost "
        f"J = {best['cost']:.4g} ({best['cost_ratio']:.3g} x continuous feedback, the paper's row: J = {p21b['cost']:.4g}, "
        f"{p21b['cost_ratio']:.3g} x), decay rate {best['decay_rate']:.3g} /s (paper's row {p21b['decay_rate']:.3g} /s).\n"
    )
    better = [
        v
        for v in cert
        if v["tau_avg_large"] > p21b["tau_avg_large"]
        and v["cost"] <= p21b["cost"]
        and v["decay_rate"] <= p21b["decay_rate"]
    ]
    if better:
        b2 = max(better, key=lambda v: v["tau_avg_large"])
        L.append(
            f"Better than the paper's best row on all three (more time between transmissions, lower cost, faster decay): "
            f"**{b2['description']}**, tau_avg = {b2['tau_avg_large']:.4g} s, J = {b2['cost']:.4g}, decay rate "
            f"{b2['decay_rate']:.3g} /s. `tradeoff.png` shows every row.\n"
        )
    else:
        L.append(
            "No certified row beats the paper's best on transmissions, cost and decay rate at once; `tradeoff.png` "
            "shows the trade-off.\n"
        )
    L.append("## Notes\n")
    L.append(
        "- Our LMI values differ from the paper's by a few percent (SeDuMi versus Clarabel near the boundary of a strict "
        "LMI set); (19) leaves eps out of its objective, so its value is arbitrary. alpha and beta are shown in table1.csv."
    )
    L.append(
        "- The Donkers & Heemels row uses the paper's printed (19) controller (their Example 2 controller is not printed "
        "in the paper); its paper figures are for their own controller. It has no dwell time (its guaranteed bound is "
        "theirs, 6.5e-9 s) and gives practical stability only."
    )
    L.append(
        "- The PETC and Donkers & Heemels rows are evaluated on at most 1000 conditions in the large sample (their "
        "inter-transmission times are short, so each condition costs many steps)."
    )
    L.append(
        "- Figures: `fig2_<row>.png` (the plant state, the held input and the inter-transmission times for "
        "(x(0), e(0)) = (10, -10, 0, 0, 0, 0), Figure 2), `hist_<row>.png` (histograms of the large sample) for "
        "every row, `tradeoff.png` (tau_avg against J, every row); `table1.csv` has every column."
    )
    return "\n".join(L) + "\n"


NAMES = ["report.md", "table1.csv", "tradeoff.png"]


def reproduce(
    out="reproduce_out",
    samples: int = 10_000,
    quick: bool = False,
    quiet: bool = False,
    force: bool = False,
    cost_q=None,
    cost_r=None,
    executor=None,
):
    """The paper's example end to end into the folder `out` (written whole at the end: a killed run leaves
    the previous report as it was)."""
    from ..plots import tradeoff
    from ..stats.simulate import simulate

    t0 = time.perf_counter()
    samples = checks.positive_int(samples, "--samples")
    od = OutputDir(out, NAMES, force)
    out_p = od.staging
    if quick:
        # one batch shape for every evaluation (100 conditions): one compilation per scheme
        samples = 100
    _say(f"jaxetc reproduce: designs (quick = {quick}) ...", quiet)
    rows = build_rows(quick, quiet, tune_samples=100, cost_q=cost_q, cost_r=cost_r)
    _say(f"  evaluating {len(rows)} rows: 100 conditions and {samples} ...", quiet)
    for i, row in enumerate(rows):
        _say(f"  [{i + 1}/{len(rows)}] {row.description}", quiet)
        _evaluate(row, samples, quiet, cost_q, cost_r, executor)
        fig = simulate(row.results["system"], [10, -10, 0, 0, 0, 0], horizon=20.0, dt=0.01)
        fig.plot(out_p / f"fig2_{row.slug}.png", title=f"Figure 2: {row.description}"[:110])
        row.results["rl"].plot_histogram(out_p / f"hist_{row.slug}.png", title=row.description[:110])
    values = [_row_values(r) for r in rows]
    _write_csv(out_p / "table1.csv", values)
    pts = [(v["row"], v["tau_avg_large"], v["cost"]) for v in values if not v["row"].startswith("paper_")]
    ref = [(v["row"], v["tau_avg_large"], v["cost"]) for v in values if v["row"].startswith("paper_")]
    tradeoff(
        pts,
        out_p / "tradeoff.png",
        reference=ref,
        title="Table I's rows: transmissions against control cost (non-dominated rows marked)",
    )
    wall = time.perf_counter() - t0
    args_d = {
        "samples": samples,
        "quick": quick,
        "cost_q": 1 if cost_q is None else cost_q,
        "cost_r": 0 if cost_r is None else cost_r,
    }
    report = _report(values, rows, args_d, wall, out_p)
    write_text(out_p / "report.md", report)
    od.commit()
    return values, report
