"""The target study of issue 12 on the paper's plant, and what limits it (writes optimize_target_out/).

1. `jaxetc optimize donkers2012 --constraint T>=0.07 --constraint cost<=3700 --constraint decay_rate<=-0.2`
   with its default budget: the wall time, the winner and its figures on fresh initial conditions, beside the
   paper's printed designs on the same conditions.
2. What limits tau_avg there: the largest certified T of the LMIs' controllers met in the study; the
   trade-off between the dwell time T and tau_avg under the cost and decay constraints (`--pareto tau_avg,T`,
   NSGA-II); the best design when the bound on T is relaxed.
3. `--bound`: beyond the LMIs, a local search over the controller itself (Nelder-Mead on the 8 entries of
   `(Ac, Bc, Cc)`, from the LMIs' controllers) for the largest guaranteed T = MASP(gamma_min, L) of (15),
   `gamma_min^2` the smallest mu of (8) as eps1 -> 0 (the squared H-infinity norm of (A1, B1, A2)),
   certified by `jaxetc.emulate`, and its trigger family measured.

`--smoke` runs each study with a few trials and initial conditions (the figures then mean nothing).
"""

import argparse
import math
import time
from pathlib import Path

import numpy as np

import jaxetc
from jaxetc.outputs import dumps, write_text
from jaxetc.studies import optimize as O

TARGET = ["T>=0.07", "cost<=3700", "decay_rate<=-0.2"]

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
p.add_argument("--bound", action="store_true", help="also the controller search beyond the LMIs (a few minutes)")
p.add_argument("--out", default="optimize_target_out")
p.add_argument("--trials", type=int, default=None, help=f"budget of the target study (default {O.DEFAULT_TRIALS})")
a = p.parse_args()
out = Path(a.out)
out.mkdir(exist_ok=True)
trials = a.trials or (6 if a.smoke else O.DEFAULT_TRIALS)
small = dict(samples=10, horizon=5.0) if a.smoke else {}
facts = {}


def row(name, f):
    return (
        f"  {name:<22} T {f['T']:.4g}  tau_avg {f['tau_avg']:.4g}  tau_min {f['tau_min']:.4g}  cost {f['cost']:.4g}  "
        f"cost/cont {f['cost_ratio']:.3g}  decay {f['decay_rate']:.3g}"
    )


def fresh_db(name):
    path = out / name
    if path.exists():
        path.unlink()
    return "sqlite:///" + str(path.resolve())


# 1. the target
print(f"1. the target: optimize donkers2012 --constraint {' --constraint '.join(TARGET)} ({trials} trials)")
t0 = time.perf_counter()
res = None
try:
    res = O.optimize("donkers2012", constraints=TARGET, trials=trials, storage=fresh_db("target.optuna.db"), **small)
except jaxetc.InputError as exc:
    print(f"  no feasible design: {exc}")
wall = time.perf_counter() - t0
facts["target_wall_s"] = wall
print(f"  wall time {wall:.0f} s (limit 600 s)")
if res is not None:
    b = res.best
    o = b.info["optimize"]
    print(
        f"  winner: trial #{o['trial']}, weights {o['params']['weights']}, time scale {o['params']['time_scale']:.4g}, "
        f"eps1 {b.eps1:.6g}, mu {b.mu:.6g}, T {b.T:.6g} (MASP {b.masp:.6g}), certified {b.certified}"
    )
    print(row(f"winner, fresh ({res.fresh['samples']})", res.fresh))
    print(row("winner, search", res.search))
    for k, v in res.paper.items():
        print(row(f"{k}, fresh", v["fresh"]) + ("" if v["fresh_feasible"] else "  (constraints not met)"))
    met = all(o["fresh"]["constraints_met"].values())
    print(
        f"  target tau_avg >= 0.2 s on fresh conditions: {'REACHED' if res.fresh['tau_avg'] >= 0.2 and met else 'not reached'} "
        f"(tau_avg {res.fresh['tau_avg']:.4g} s, constraints met on fresh conditions: {met})"
    )
    b.save(out / "target.json")
    facts["target"] = {
        "fresh": res.fresh,
        "params": o["params"],
        "T": b.T,
        "eps1": b.eps1,
        "mu": b.mu,
        "trials": res.trials,
    }

# the largest certified T of the LMIs' controllers in the study
import optuna  # noqa: E402

st = optuna.load_study(study_name="optimize", storage="sqlite:///" + str((out / "target.optuna.db").resolve()))
designs = [t.user_attrs["design"] for t in st.get_trials() if t.user_attrs.get("design")]
if designs:
    tmax = max(d["T_max"] for d in designs)
    n70 = sum(d["T_max"] >= 0.07 for d in designs)
    print(
        f"  the LMIs' controllers of the study: largest certified T (eps1 -> 0) {tmax:.4g} s; {n70} of {len(designs)} "
        "certified candidates have a trigger family that reaches T >= 0.07"
    )
    facts["lmi_T_max"] = tmax

# 2. the trade-off under the cost and decay constraints, and the target without its bound on T
print("\n2. tau_avg against T under cost<=3700, decay_rate<=-0.2 (pareto tau_avg,T, NSGA-II)")
try:
    pr = O.optimize(
        "donkers2012",
        pareto=("tau_avg", "T"),
        constraints=TARGET[1:],
        trials=trials,
        storage=fresh_db("tradeoff.optuna.db"),
        **small,
    )
    print(f"  {len(pr.pareto)} non-dominated certified designs (search conditions; fresh tau_avg beside):")
    for r in pr.pareto:
        print(
            f"  T {r['T']:.4g}  tau_avg {r['tau_avg']:.4g} (fresh {r['fresh_tau_avg']:.4g})  cost {r['cost']:.4g}  "
            f"decay {r['decay_rate']:.3g}  s {r['time_scale']:.3g}  eps1/mu0 {r['eps1_rel']:.3g}"
        )
    O.pareto_csv(pr.pareto, out / "tradeoff.csv")
    ok = [r for r in pr.pareto if r["T"] >= 0.07]
    if ok:
        print(f"  at T >= 0.07: largest tau_avg {max(r['tau_avg'] for r in ok):.4g} s")
    facts["tradeoff"] = pr.pareto
except jaxetc.InputError as exc:
    print(f"  {exc}")

print("\n3. without the bound on T: maximize tau_avg subject to cost<=3700, decay_rate<=-0.2")
try:
    rr = O.optimize(
        "donkers2012", constraints=TARGET[1:], trials=trials, storage=fresh_db("relaxed.optuna.db"), **small
    )
    print(row(f"winner, fresh ({rr.fresh['samples']})", rr.fresh))
    facts["relaxed"] = {"fresh": rr.fresh, "params": rr.best.info["optimize"]["params"]}
except jaxetc.InputError as exc:
    print(f"  {exc}")

# 4. beyond the LMIs: the controller itself
if a.bound:
    from scipy.optimize import minimize

    from jaxetc.model import Controller, closed_loop, masp
    from jaxetc.stats.driver import monte_carlo

    plant = jaxetc.donkers2012()

    def hinf(A, B, C, rtol=1e-6):
        """H-infinity norm of (A, B, C, 0) by bisection on the Hamiltonian's imaginary eigenvalues."""
        if np.max(np.linalg.eigvals(A).real) >= -1e-6 * np.linalg.norm(A, 2):
            return math.inf
        n = A.shape[0]
        lo = max(
            np.linalg.norm(C @ np.linalg.solve(1j * w * np.eye(n) - A, B), 2)
            for w in np.r_[0.0, np.geomspace(1e-2, 1e3, 60)]
        )
        hi = 2 * lo + 1e-9

        def crosses(g):
            ev = np.linalg.eigvals(np.block([[A, B @ B.T / g**2], [-C.T @ C, -A.T]]))
            return np.any(np.abs(ev.real) < 1e-7 * max(1.0, np.max(np.abs(ev))))

        for _ in range(60):
            if not crosses(hi):
                break
            hi *= 2
        else:
            return math.inf
        for _ in range(80):
            if hi - lo <= rtol * hi:
                break
            m = 0.5 * (lo + hi)
            lo, hi = (m, hi) if crosses(m) else (lo, m)
        return hi

    def ctrl(x):
        return Controller(x[:4].reshape(2, 2), x[4:6].reshape(2, 1), x[6:8].reshape(1, 2))

    def T_of(x):
        cl = closed_loop(plant, ctrl(x))
        g = hinf(cl.A1, cl.B1, cl.A2)
        return (masp(g, cl.L) if math.isfinite(g) else 0.0), g, cl.L

    print("\n4. beyond the LMIs: the largest guaranteed T over controllers (local search from LMI controllers)")
    starts = [((1, 100, 1, 0), 0.001), ((1, 1, 100, 0), 0.01), ((1, 0.0006, 0.28, 1759), 0.47)]
    best = None
    for w, s in starts[:1] if a.smoke else starts:
        c = jaxetc.codesign(plant, w, time_scale=s, allow_uncertified=True).controller
        x = np.r_[c.A.ravel(), c.B.ravel(), c.C.ravel()]
        T0 = T_of(x)[0]
        for _ in range(1 if a.smoke else 3):
            x = minimize(
                lambda z: -T_of(z)[0],
                x,
                method="Nelder-Mead",
                options={"maxfev": 200 if a.smoke else 4000, "xatol": 1e-9, "fatol": 1e-12, "adaptive": True},
            ).x
        T1, g, L = T_of(x)
        print(f"  from weights {w}, s = {s}: T {T0:.4g} -> {T1:.4g} s (gamma_min {g:.4g}, L {L:.4g})")
        if best is None or T1 > best[0]:
            best = (T1, x)
    K = ctrl(best[1])
    d0 = jaxetc.emulate(plant, K, eps1=1e-8, allow_uncertified=True)
    print(f"  its family of (8): mu0 {d0.mu:.4g}, T {d0.T:.4g} s, certified {d0.certified}")
    fam = []
    for r in (1e-4, 1e-2, 3e-2, 0.1, 1.0):
        try:
            d = jaxetc.emulate(plant, K, eps1=r * d0.mu)
        except jaxetc.JaxetcError as exc:
            print(f"  eps1/mu0 = {r:g}: {exc}")
            continue
        m = monte_carlo(
            d, samples=small.get("samples", 1000), horizon=small.get("horizon", 20.0), seed=1, keep_rows=False
        )
        f = {
            "T": d.T,
            "tau_avg": m.tau_avg,
            "tau_min": m.tau_min,
            "cost": m.summary("cost")["mean"],
            "cost_ratio": m.summary("cost_ratio")["mean"],
            "decay_rate": m.summary("decay_rate")["mean"],
        }
        fam.append({"eps1_rel": r, **f})
        print(row(f"eps1/mu0 = {r:g}", f))
    facts["beyond_lmis"] = {"controller": K.to_dict(), "T_max": best[0], "family": fam}

write_text(out / "facts.json", dumps(facts, indent=2) + "\n")
print(
    f"\nwritten {out}/facts.json, target.optuna.db, tradeoff.optuna.db, tradeoff.csv, relaxed.optuna.db"
    + (", target.json" if res is not None else "")
)
