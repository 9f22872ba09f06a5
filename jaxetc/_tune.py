"""`jaxetc tune`: the trigger of a fixed controller chosen by measurement.

For a fixed controller, condition (8) gives a certified family of triggers: for each `eps1`, the
smallest `mu` (an LMI in `P, mu`), hence `gamma = sqrt(mu)` and `T < MASP(gamma, L)`. The paper picks
one point of it by a proxy (weights on `mu` and `eps`); `tune` traces the family over a grid of
`eps1`, certifies each point, evaluates each by Monte Carlo and returns the certified trigger with
the largest measured `tau_avg` (or the largest `T`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np

from ._document import Design, load_design
from ._errors import InputError, JaxetcError

__all__ = ["tune", "TuneResult", "parse_grid"]


def parse_grid(spec, center: float | None = None) -> np.ndarray:
    """A grid of positive numbers: `a,b,c`, or `log:LO:HI:N` (N log-spaced from LO to HI), or
    `rel:LO:HI:N` (log-spaced from center*LO to center*HI). Default (None): `rel:1e-3:1e2:26`."""
    if spec is None:
        spec = "rel:1e-3:1e2:26"
    if isinstance(spec, (list, tuple, np.ndarray)):
        vals = [float(v) for v in spec]
    else:
        spec = str(spec).strip()
        try:
            if spec.startswith(("log:", "rel:")):
                kind, lo, hi, n = spec.split(":")
                lo, hi, n = float(lo), float(hi), int(n)
                if kind == "rel":
                    if center is None:
                        raise InputError("--eps1-grid: 'rel:' needs the design's eps1")
                    lo, hi = lo * center, hi * center
                if not (lo > 0 and hi > 0 and n >= 1):
                    raise ValueError
                vals = list(np.geomspace(lo, hi, n))
            else:
                vals = [float(v) for v in spec.split(",") if v.strip()]
        except (ValueError, TypeError):
            raise InputError(f"--eps1-grid: expected 'a,b,c', 'log:LO:HI:N' or 'rel:LO:HI:N', got {spec!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(f"--eps1-grid: expected positive numbers, got {spec!r}")
    return np.asarray(vals, float)


@dataclasses.dataclass
class TuneResult:
    rows: list  # dicts: eps1, mu, T, masp, certified, tau_avg, tau_avg_ci, tau_min, events_per_ic, reason
    best: Design
    criterion: str
    samples: int
    horizon: float

    def to_dict(self) -> dict:
        return {"criterion": self.criterion, "samples": self.samples, "horizon": self.horizon, "rows": self.rows,
                "best": {"eps1": self.best.eps1, "mu": self.best.mu, "T": self.best.T,
                         "tau_avg": self.best.info.get("tune", {}).get("tau_avg")}}

    def plot(self, path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ok = [r for r in self.rows if r["certified"]]
        e = np.array([r["eps1"] for r in ok])
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(e, [r["T"] for r in ok], "o-", color="C3", label="guaranteed T (certified)")
        ax.plot(e, [r["tau_avg"] for r in ok], "s-", color="C0", label="measured tau_avg")
        lo = [r["tau_avg_ci"][0] for r in ok]
        hi = [r["tau_avg_ci"][1] for r in ok]
        ax.fill_between(e, lo, hi, color="C0", alpha=0.2, label="95% CI of tau_avg")
        ax.axvline(self.best.eps1, color="k", ls=":", label=f"chosen eps1 = {self.best.eps1:.3g}")
        ax.set_xscale("log")
        ax.set_xlabel("eps1 (trigger parameter of (14))")
        ax.set_ylabel("seconds")
        ax.set_title(f"certified trigger family of (8): {self.samples} initial conditions, {self.horizon:g} s")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def tune(design, eps1_grid=None, samples: int = 100, radius: float = 25.0, horizon: float = 20.0, seed: int = 0,
         criterion: str = "tau_avg", t_safety: float | None = None, progress: bool = False) -> TuneResult:
    """Trace the certified family `eps1 -> (mu_min(eps1), T)` of (8) for the design's controller,
    evaluate each point, and return the best certified trigger as a design."""
    from ._design import emulate
    from ._model import DEFAULT_T_SAFETY
    from ._montecarlo import monte_carlo

    design = load_design(design)
    if criterion not in ("tau_avg", "T"):
        raise InputError(f"criterion: expected 'tau_avg' or 'T', got {criterion!r}")
    grid = parse_grid(eps1_grid, center=design.eps1)
    t_safety = DEFAULT_T_SAFETY if t_safety is None else t_safety
    rows, designs = [], []
    for i, e1 in enumerate(grid):
        row = {"eps1": float(e1), "mu": None, "T": None, "masp": None, "certified": False, "tau_avg": None,
               "tau_avg_ci": [None, None], "tau_min": None, "events_per_ic": None, "reason": ""}
        try:
            d = emulate(design.plant, design.controller, eps1=float(e1), t_safety=t_safety)
        except JaxetcError as exc:
            row["reason"] = str(exc)
            rows.append(row)
            designs.append(None)
            continue
        r = monte_carlo(d, samples=samples, radius=radius, horizon=horizon, seed=seed)
        row.update(mu=d.mu, T=d.T, masp=d.masp, certified=d.certified, tau_avg=r.tau_avg,
                   tau_avg_ci=list(r.tau_avg_ci), tau_min=r.tau_min, events_per_ic=r.events_per_ic)
        rows.append(row)
        designs.append(d)
        if progress:
            sys.stderr.write(f"\r  tune: {i + 1}/{grid.size} eps1 = {e1:.3g}: T = {d.T:.4g}, tau_avg = {r.tau_avg:.4g}   ")
            sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    ok = [i for i, r in enumerate(rows) if r["certified"]]
    if not ok:
        raise InputError("tune: no point of the eps1 grid gave a certified trigger; widen --eps1-grid")
    key = (lambda i: rows[i]["tau_avg"]) if criterion == "tau_avg" else (lambda i: rows[i]["T"])
    b = max(ok, key=key)
    best = designs[b]
    info = dict(best.info)
    info["tune"] = {"criterion": criterion, "samples": samples, "horizon": horizon, "radius": radius, "seed": seed,
                    "tau_avg": rows[b]["tau_avg"], "tau_avg_ci": rows[b]["tau_avg_ci"], "from": design.method}
    best = dataclasses.replace(best, method="tuned", info=info, lmi=dict(best.lmi or {}))
    return TuneResult(rows=rows, best=best, criterion=criterion, samples=samples, horizon=horizon)


def cmd_tune(args):
    from ._cli_sim import _pos_float, _pos_int

    if args.out and not args.force:
        import os

        if os.path.exists(args.out):
            raise InputError(f"--out: {args.out} exists already; pass --force to overwrite it")
    res = tune(args.design, eps1_grid=args.eps1_grid, samples=_pos_int(args.samples, "--samples"),
               radius=_pos_float(args.radius, "--radius"), horizon=_pos_float(args.horizon, "--horizon"),
               seed=args.seed, criterion=args.criterion, progress=not args.quiet)
    plot = args.plot or (str(args.out).rsplit(".", 1)[0] + "_tune.png" if args.out else None)
    if args.out:
        res.best.save(args.out)
    if plot:
        res.plot(plot)
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        print(f"jaxetc tune: {len(res.rows)} values of eps1, {sum(r['certified'] for r in res.rows)} certified, "
              f"criterion {res.criterion} ({res.samples} initial conditions, {res.horizon:g} s)")
        print(f"  {'eps1':>10} {'mu':>10} {'T':>9} {'tau_avg':>9} {'tau_min':>9}")
        for r in res.rows:
            if r["certified"]:
                mark = " <" if r["eps1"] == res.best.eps1 else ""
                print(f"  {r['eps1']:10.4g} {r['mu']:10.4g} {r['T']:9.4g} {r['tau_avg']:9.4g} {r['tau_min']:9.4g}{mark}")
            else:
                print(f"  {r['eps1']:10.4g}  not certified: {r['reason']}")
        b = res.best
        print(f"  chosen: eps1 = {b.eps1:.6g}, mu = {b.mu:.6g}, T = {b.T:.6g}, tau_avg = {b.info['tune']['tau_avg']:.6g}")
        if args.out:
            print(f"  design written to {args.out}" + (f", plot to {plot}" if plot else ""))
    return 0


def add_parser(sub):
    p = sub.add_parser("tune", help="choose the certified trigger of (8) with the largest measured tau_avg")
    p.add_argument("design", metavar="DESIGN")
    p.add_argument("--eps1-grid", default=None, help="a,b,c | log:LO:HI:N | rel:LO:HI:N (default rel:1e-3:1e2:26)")
    p.add_argument("--samples", default="100")
    p.add_argument("--radius", default="25")
    p.add_argument("--horizon", default="20")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--criterion", choices=("tau_avg", "T"), default="tau_avg")
    p.add_argument("--out", default=None, help="write the chosen design document here")
    p.add_argument("--plot", default=None, help="plot of T and tau_avg against eps1 (default: next to --out)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_tune)
