"""Issue 19's target on the paper's plant with a static output gain `u = k y_hat` (jaxetc.StaticGain).

    python experiments/static_gain_target.py [--out static_gain.json] [--samples 2000] [--fresh 10000]

The paper's plant (20) is stabilised by a static output gain for `k` in (-2, -0.75) (`A + B k C` has the
characteristic polynomial `s^2 - (3 + 4 k) s + 2 + k`). For each `k` of a grid the emulation design (8) gives a
certified trigger `(gamma, eps1, T)`; each is evaluated under rule (14) and the dynamic rule at a few `(lam,
theta)`, on `--samples` conditions of a tuning seed (1). The best `tau_avg` among the points with `T >= 0.07`,
mean cost `<= 3.7e3` and mean decay rate `<= -0.2` is evaluated again on `--fresh` conditions of another seed
(12345) and written to `--out` as a design document.

What differs from the paper's setting, and must be said beside any number from here: only `y` crosses the
network (the gain sits at the actuator), so `e = e_y` and the initial conditions are uniform in the ball of
radius 25 in `(xp, e_y)` (3 numbers), not in `(xp, xc, e_y, e_u)` (6 numbers) as for the paper's controllers.
"""

import argparse
import math
import time

import numpy as np

import jaxetc
from jaxetc import StaticGain

RULES = [("rule14", {})] + [("dynamic", {"lam": lam, "theta": th}) for lam in (0.1, 1.0) for th in (1.0, 10.0)]


def evaluate(d, samples, seed):
    r = jaxetc.monte_carlo(d, samples=samples, horizon=20.0, seed=seed)
    return {
        "tau_min": r.tau_min,
        "tau_avg": r.tau_avg,
        "ci": r.tau_avg_ci,
        "cost": r.summary("cost")["mean"],
        "decay": r.summary("decay_rate")["mean"],
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="static_gain.json")
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--fresh", type=int, default=10_000)
    a = p.parse_args()
    plant = jaxetc.donkers2012()
    t0 = time.time()
    best: dict = {}  # per rule family (rule14, dynamic): the best point that meets the constraints
    print(f"{'k':>6} {'T':>7} {'rule':>24} {'tau_min':>8} {'tau_avg':>8} {'cost':>8} {'decay':>7}")
    for k in np.round(np.linspace(-1.9, -0.8, 12), 3):
        d = jaxetc.emulate(plant, StaticGain([[float(k)]]))
        if not d.certified:
            print(f"{k:6.3f}  not certified")
            continue
        for kind, params in RULES:
            dd = d if kind == "rule14" else d.with_trigger(kind=kind, **params)
            if not jaxetc.guarantee(dd)["holds"]:
                continue
            f = evaluate(dd, a.samples, seed=1)
            name = kind + "".join(f":{q}={v:g}" for q, v in params.items())
            print(
                f"{k:6.3f} {d.T:7.4f} {name:>24} {f['tau_min']:8.4f} {f['tau_avg']:8.4f} {f['cost']:8.1f} {f['decay']:7.3f}"
            )
            ok = d.T >= 0.07 and f["cost"] <= 3.7e3 and f["decay"] <= -0.2
            if ok and (kind not in best or f["tau_avg"] > best[kind][0]["tau_avg"]):
                best[kind] = (f, dd, name, k)
    if not best:
        print("no point meets the constraints")
        return
    top = max(best.values(), key=lambda b: b[0]["tau_avg"])
    for kind, (_f, dd, name, k) in best.items():
        g = evaluate(dd, a.fresh, seed=12345)
        lo, hi = g["ci"]
        print(
            f"\nbest {kind} on the tuning seed: k = {k:g}, {name}, T = {dd.T:.4f} s\n"
            f"  fresh ({a.fresh} conditions, seed 12345): tau_min {g['tau_min']:.4f} s, tau_avg {g['tau_avg']:.4f} s "
            f"(95% CI {lo:.4f} .. {hi:.4f}), cost {g['cost']:.1f}, decay rate {g['decay']:.3f} /s; "
            f"guarantee: {jaxetc.guarantee(dd)['status']}"
        )
        assert math.isfinite(g["tau_avg"])
        if dd is top[1]:
            dd.save(a.out)
            print(f"  written to {a.out}")
    print(f"({time.time() - t0:.0f} s in all)")


if __name__ == "__main__":
    main()
