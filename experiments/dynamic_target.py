"""Issue 19's target with the dynamic rule, and what limits it (prints its figures; about 6 minutes).

1. The static rule's best certified design under the target's bounds (`optimize donkers2012 --constraint T>=0.07
   --constraint cost<=3700 --constraint decay_rate<=-0.2`, or `--design FILE` to start from one).
2. That design under the dynamic rule (docs/dynamic-rule.md) for a grid of (lam, theta): tau_avg, cost, decay rate
   on the same 100 conditions (common random numbers), then the best of them on 1000 fresh ones.
3. Why: the share of inter-transmission times equal to T. The dynamic rule gathers the slack s of (14) only after the
   dwell time; an interval whose slack is already negative at tau = T (eta = 0) ends at T whatever lam and theta are.
4. The dynamic rule's throughput against rule (14)'s on that design (same process, alternating runs).
"""

import argparse
import itertools
import time

import numpy as np

import jaxetc

p = argparse.ArgumentParser()
p.add_argument("--design", default=None, help="a design document to start from (default: run the static optimize)")
p.add_argument("--out", default="dynamic_target_static.json")
a = p.parse_args()
BOUNDS = {"cost": 3700.0, "decay_rate": -0.2}

if a.design is None:
    from jaxetc.studies.optimize import optimize

    t0 = time.time()
    res = optimize(
        "donkers2012", constraints=["T>=0.07", "cost<=3700", "decay_rate<=-0.2"], out=a.out, storage=None, force=True
    )
    res.best.save(a.out)
    print(f"static optimize: {time.time() - t0:.0f} s, written {a.out}")
    d = res.best
else:
    d = jaxetc.load_design(a.design)
T = d.T
print(f"design: T = {T:.5g} s, mu = {d.mu:.5g}, eps1 = {d.eps1:.5g}")


def figs(design, samples, seed, first_events=0):
    r = jaxetc.monte_carlo(design, samples=samples, seed=seed, first_events=first_events)
    return r, r.summary("cost")["mean"], r.summary("decay_rate")["mean"]


r, c, dr = figs(d, 100, 0)
print(f"  rule14:                     tau_avg {r.tau_avg:.4f}  cost {c:8.1f}  decay {dr:.3f}")
best = None
for lam, th in itertools.product([0.01, 0.1, 1.0, 10.0], [0.01, 0.1, 1.0, 10.0]):
    dd = d.with_trigger(kind="dynamic", lam=lam, theta=th, eta0=0.0)
    r, c, dr = figs(dd, 100, 0)
    ok = c <= BOUNDS["cost"] and dr <= BOUNDS["decay_rate"]
    print(
        f"  dynamic lam {lam:5g} theta {th:5g}: tau_avg {r.tau_avg:.4f}  cost {c:8.1f}  decay {dr:.3f}{'' if ok else '  (bound not met)'}"
    )
    if ok and (best is None or r.tau_avg > best[0]):
        best = (r.tau_avg, lam, th)
cands = [("rule14", d)]
if best is not None:
    cands.append(
        (f"dynamic lam {best[1]:g} theta {best[2]:g}", d.with_trigger(kind="dynamic", lam=best[1], theta=best[2]))
    )
print("on 1000 fresh conditions (seed 1):")
for name, dd in cands:
    r, c, dr = figs(dd, 1000, 1, first_events=400)
    ev, n = r.rows["first_events"], r.rows["n_events"]
    iets = np.concatenate([np.diff(ev[i, : min(n[i], 400)]) for i in range(ev.shape[0])])
    at_T = float(np.mean(np.abs(iets - T) <= 1e-9 * T))
    lo, hi = r.tau_avg_ci
    print(
        f"  {name}: tau_avg {r.tau_avg:.4f} [{lo:.4f}, {hi:.4f}], cost {c:.1f}, decay {dr:.3f}, "
        f"guarantee {jaxetc.guarantee(dd)['status']}, intervals equal to T: {at_T:.1%}"
    )
print("throughput, 20,000 conditions over 20 s, alternating (IC-s/s):")
for _ in range(2):
    for name, dd in cands:
        r = jaxetc.monte_carlo(dd, samples=20_000, seed=2)
        print(f"  {name}: {r.ic_seconds_per_s:.0f}")
