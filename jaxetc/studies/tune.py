"""`tune`: the trigger of a fixed controller chosen by measurement.

For a fixed controller, condition (8) gives a certified family of triggers: for each `eps1`, the smallest
`mu` (an LMI in `P, mu`), hence `gamma = sqrt(mu)` and `T < MASP(gamma, L)` (15). The paper picks one point
of it by a proxy (weights on `mu` and `eps`); `tune` traces the family over a grid of `eps1`, certifies
each point, evaluates each by Monte Carlo on the same initial conditions (common random numbers) and
returns the certified trigger with the largest measured `tau_avg` (or the largest `T`), among those that
meet the control-performance constraints (`max_cost_ratio`, `max_decay_rate`, on Monte Carlo means).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any

import numpy as np

from .. import checks
from ..design.guarantee import guarantee
from ..document import Design, load_design
from ..errors import InputError, JaxetcError

__all__ = ["tune", "TuneResult", "parse_grid", "DYNAMIC_LAM", "DYNAMIC_THETA"]

DYNAMIC_LAM = "0.01,0.1,1,10"  # tune --rule dynamic: the default grids of lam (1/s) and theta
DYNAMIC_THETA = "0.1,1,10"


def parse_grid(spec, center: float | None = None, what: str = "--eps1-grid") -> np.ndarray:
    """A grid of positive numbers: `a,b,c`, or `log:LO:HI:N` (N log-spaced from LO to HI), or `rel:LO:HI:N`
    (log-spaced from center*LO to center*HI). Default (None): `rel:1e-3:1e2:26`. At most
    `checks.MAX_GRID` points."""
    if spec is None:
        spec = "rel:1e-3:1e2:26"
    if isinstance(spec, (list, tuple, np.ndarray)):
        vals = [checks.positive_number(v, what) for v in spec]
    else:
        spec = str(spec).strip()
        if spec.startswith(("log:", "rel:")):
            parts = spec.split(":")
            if len(parts) != 4:
                raise InputError(f"{what}: expected 'log:LO:HI:N' or 'rel:LO:HI:N', got {spec!r}")
            kind, lo, hi, n = parts
            lo = checks.positive_number(lo, f"{what} LO")
            hi = checks.positive_number(hi, f"{what} HI")
            n = checks.positive_int(n, f"{what} N", maximum=checks.MAX_GRID)
            if kind == "rel":
                if center is None:
                    raise InputError(f"{what}: 'rel:' needs the design's eps1")
                lo, hi = lo * center, hi * center
            vals = list(np.geomspace(lo, hi, n))
        else:
            try:
                vals = [checks.positive_number(v, what) for v in spec.split(",") if v.strip()]
            except InputError:
                raise InputError(
                    f"{what}: expected 'a,b,c', 'log:LO:HI:N' or 'rel:LO:HI:N' of positive numbers, got {spec!r}"
                ) from None
    if not vals:
        raise InputError(f"{what}: expected at least one value, got {spec!r}")
    if len(vals) > checks.MAX_GRID:
        raise InputError(f"{what}: {len(vals):,} points; at most {checks.MAX_GRID:,}")
    if not all(math.isfinite(v) and 0 < v < 1e300 for v in vals):
        raise InputError(f"{what}: expected finite positive numbers, got {spec!r}")
    return np.asarray(vals, float)


@dataclasses.dataclass
class TuneResult:
    rows: list  # dicts: eps1, mu, T, masp, certified, feasible, tau_avg, tau_avg_ci, tau_min, events_per_ic,
    # cost, cost_ratio, decay_rate, reason
    best: Design
    criterion: str
    samples: int
    horizon: float
    constraints: dict

    def to_dict(self) -> dict:
        b = self.best.info.get("tune", {})
        return {
            "criterion": self.criterion,
            "samples": self.samples,
            "horizon": self.horizon,
            "constraints": self.constraints,
            "rows": self.rows,
            "best": {
                "eps1": self.best.eps1,
                "mu": self.best.mu,
                "T": self.best.T,
                "tau_avg": b.get("tau_avg"),
                "cost_ratio": b.get("cost_ratio"),
                "decay_rate": b.get("decay_rate"),
                **({k: b[k] for k in ("rule", "lam", "theta")} if "lam" in b else {}),
            },
        }

    def plot(self, path=None):
        from ..plots import tune_family

        return tune_family(self, path)


def _cause(rows) -> str:
    """The most frequent reason why points were not certified, in one line."""
    reasons = collections.Counter(r["reason"] for r in rows if r["reason"])
    if not reasons:
        return "no point was certified"
    text, n = reasons.most_common(1)[0]
    return f"{text} ({n} of {len(rows)} points)"


def tune(
    design,
    eps1_grid=None,
    samples: int = 100,
    radius: float = 25.0,
    horizon: float = 20.0,
    seed: int = 0,
    criterion: str = "tau_avg",
    t_safety: float | None = None,
    progress: bool = False,
    max_cost_ratio: float | None = None,
    max_decay_rate: float | None = None,
    cost_q=None,
    cost_r=None,
    executor=None,
    rule: str = "rule14",
    lam_grid=None,
    theta_grid=None,
) -> TuneResult:
    """Trace the certified family `eps1 -> (mu_min(eps1), T)` of (8) for the design's controller, evaluate
    each point on the same initial conditions, and return the best certified trigger that meets the
    constraints (`max_cost_ratio`: mean cost / continuous-feedback cost; `max_decay_rate`: mean decay rate)
    as a design.

    `rule="dynamic"` (jaxetc/rules/dynamic.py) evaluates every certified point under the dynamic rule for each
    `(lam, theta)` of `lam_grid` x `theta_grid` (default DYNAMIC_LAM x DYNAMIC_THETA; `eta0 = 0`): its guarantee is
    that point's, and the rows carry `lam` and `theta`."""
    from ..design.emulation import emulate
    from ..model import DEFAULT_T_SAFETY
    from ..progress import Progress
    from ..stats.driver import monte_carlo

    design = load_design(design)
    if criterion not in ("tau_avg", "T"):
        raise InputError(f"criterion: expected 'tau_avg' or 'T', got {criterion!r}")
    samples = checks.positive_int(samples, "samples")
    radius = checks.positive_number(radius, "radius")
    horizon = checks.positive_number(horizon, "horizon", unit=" (seconds)")
    seed = checks.seed(seed)
    if max_cost_ratio is not None:
        max_cost_ratio = checks.positive_number(max_cost_ratio, "max_cost_ratio")
    if max_decay_rate is not None:
        max_decay_rate = checks.finite_number(max_decay_rate, "max_decay_rate")
    grid = parse_grid(eps1_grid, center=design.eps1)
    from .. import rules

    rule = rules.canonical(rule, "--rule")
    if rule not in ("rule14", "dynamic"):
        raise InputError(f"--rule: expected rule14 or dynamic (the rules tune searches), got {rule!r}")
    variants: list[tuple[float, float] | None] = [None]
    if rule == "dynamic":
        lams = parse_grid(DYNAMIC_LAM if lam_grid is None else lam_grid, what="--lam-grid")
        thetas = parse_grid(DYNAMIC_THETA if theta_grid is None else theta_grid, what="--theta-grid")
        variants = [(float(a), float(b)) for a in lams for b in thetas]
        if grid.size * len(variants) > checks.MAX_GRID:
            raise InputError(
                f"--lam-grid: {grid.size} x {len(variants)} points with --eps1-grid; at most {checks.MAX_GRID:,}"
            )
    elif lam_grid is not None or theta_grid is not None:
        raise InputError("--lam-grid: only with --rule dynamic")
    t_safety = DEFAULT_T_SAFETY if t_safety is None else checks.fraction(t_safety, "t_safety")
    gd = guarantee(design, "rule14")
    if any("not stable" in r for r in gd["reasons"]):
        raise InputError(f"tune: {gd['reasons'][0]}; no trigger of (8) can be certified for this controller")
    rows: list[dict[str, Any]] = []
    designs: list[Design | None] = []
    family: dict = {}  # eps1 -> its certified design (or why there is none)
    bar = Progress(grid.size * len(variants), "tune: eps1 grid", enabled=progress, unit="pt")
    try:
        for e1, var in ((e, v) for e in grid for v in variants):
            row: dict[str, Any] = {
                "eps1": float(e1),
                "mu": None,
                "T": None,
                "masp": None,
                "certified": False,
                "feasible": False,
                "tau_avg": None,
                "tau_avg_ci": [None, None],
                "tau_min": None,
                "events_per_ic": None,
                "cost": None,
                "cost_ratio": None,
                "decay_rate": None,
                "reason": "",
            }
            if var is not None:
                row["lam"], row["theta"] = var
            try:
                if e1 not in family:  # one certified trigger of (8) per eps1, whatever the (lam, theta) on top
                    try:
                        family[e1] = emulate(design.plant, design.controller, eps1=float(e1), t_safety=t_safety)
                    except JaxetcError as exc:
                        family[e1] = exc
                if isinstance(family[e1], JaxetcError):
                    raise family[e1]
                d = family[e1]
                if var is not None:  # the dynamic rule on this certified trigger (the same (8) and T)
                    d = d.with_trigger(kind="dynamic", lam=var[0], theta=var[1], eta0=0.0)
            except JaxetcError as exc:
                row["reason"] = str(exc)
                rows.append(row)
                designs.append(None)
                bar.update_to(len(rows))
                continue
            r = monte_carlo(
                d,
                samples=samples,
                radius=radius,
                horizon=horizon,
                seed=seed,
                cost_q=cost_q,
                cost_r=cost_r,
                keep_rows=False,
                executor=executor,
            )
            cr, dr = r.summary("cost_ratio")["mean"], r.summary("decay_rate")["mean"]
            feasible = (max_cost_ratio is None or cr <= max_cost_ratio) and (
                max_decay_rate is None or dr <= max_decay_rate
            )
            row.update(
                mu=d.mu,
                T=d.T,
                masp=d.masp,
                certified=d.certified,
                feasible=bool(feasible),
                tau_avg=r.tau_avg,
                tau_avg_ci=list(r.tau_avg_ci),
                tau_min=r.tau_min,
                events_per_ic=r.events_per_ic,
                cost=r.summary("cost")["mean"],
                cost_ratio=cr,
                decay_rate=dr,
            )
            if not feasible:
                row["reason"] = (
                    f"constraint not met: cost ratio {cr:.4g}"
                    + (f" > {max_cost_ratio:g}" if max_cost_ratio is not None and cr > max_cost_ratio else "")
                    + f", decay rate {dr:.4g}"
                    + (f" > {max_decay_rate:g}" if max_decay_rate is not None and dr > max_decay_rate else "")
                )
            rows.append(row)
            designs.append(d)
            bar.update_to(len(rows))
            bar.status(
                f"eps1 = {e1:.3g}"
                + ("" if var is None else f", lam = {var[0]:.3g}, theta = {var[1]:.3g}")
                + f": T = {d.T:.4g}, tau_avg = {r.tau_avg:.4g}"
            )
    finally:
        bar.close()
    cert = [i for i, r in enumerate(rows) if r["certified"]]
    if not cert:
        raise InputError(f"tune: no point of the eps1 grid gave a certified trigger: {_cause(rows)}; widen --eps1-grid")
    ok = [i for i in cert if rows[i]["feasible"]]
    if not ok:
        raise InputError(
            f"tune: none of the {len(cert)} certified triggers meets the constraints "
            f"({_cause([rows[i] for i in cert])}); relax --max-cost-ratio / --max-decay-rate"
        )
    if criterion == "tau_avg":
        # a point without an average (fewer than two transmissions per condition within the horizon) cannot be
        # ranked by it (max() over NaN keys depends on the order of the grid)
        ranked = [i for i in ok if rows[i]["tau_avg"] is not None and math.isfinite(rows[i]["tau_avg"])]
        if not ranked:
            raise InputError(
                f"tune: none of the {len(ok)} certified triggers has two transmissions within the horizon "
                f"of {horizon:g} s, so tau_avg is undefined for all; a longer --horizon, or --criterion T"
            )
        ok = ranked
    key = (lambda i: rows[i]["tau_avg"]) if criterion == "tau_avg" else (lambda i: rows[i]["T"])
    b = max(ok, key=key)
    chosen = designs[b]
    assert chosen is not None  # b is a certified row
    best = chosen
    info = dict(best.info)
    info["tune"] = {
        "criterion": criterion,
        "samples": samples,
        "horizon": horizon,
        "radius": radius,
        "seed": seed,
        "tau_avg": rows[b]["tau_avg"],
        "tau_avg_ci": rows[b]["tau_avg_ci"],
        "cost_ratio": rows[b]["cost_ratio"],
        "decay_rate": rows[b]["decay_rate"],
        "from": design.method,
        **({"rule": "dynamic", "lam": rows[b]["lam"], "theta": rows[b]["theta"]} if rule == "dynamic" else {}),
        "constraints": {"max_cost_ratio": max_cost_ratio, "max_decay_rate": max_decay_rate},
    }
    best = dataclasses.replace(best, method="tuned", info=info, lmi=dict(best.lmi or {}), cost=design.cost)
    return TuneResult(
        rows=rows,
        best=best,
        criterion=criterion,
        samples=samples,
        horizon=horizon,
        constraints={"max_cost_ratio": max_cost_ratio, "max_decay_rate": max_decay_rate},
    )
