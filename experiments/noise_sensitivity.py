"""Issue 20's study: what measurement noise does to the inter-transmission times, and what a disturbance does to the
state (prints its figures and writes two plots; 39 s with its kernels compiled, about 6 minutes the first time).

1. tau_min and tau_avg against the noise level, 1e-6 to 1e-1 of the output's size (`std = level * radius`: the
   conditions start in the ball of that radius), Gaussian values held `HOLD` s, for
   - a relative rule without a dwell time: Tabuada's `|e| >= sigma |x|` checked continuously on the state-feedback
     design `tabuada2007-sf` (C = I: the noise is on the whole state);
   - rule (14) with its dwell time, and the dynamic rule on top of it, on the paper's design `paper-21a`.
   A relative rule loses its positive minimum inter-event time under noise (Borgers and Heemels, IEEE TAC 59(10),
   2014); the dwell time keeps it.
2. The empirical L2 gain from w to xp against tau_avg for the designs of Table I under a Gaussian disturbance
   (std 1, held `HOLD` s, entering at the input), from small initial conditions (the gain is the disturbance's).

All runs use the same conditions and the same draws (common random numbers: the seed keys every signal).
"""

import argparse
import json
import time
from pathlib import Path

from matplotlib.ticker import MaxNLocator

import jaxetc
from jaxetc.plots import figure

p = argparse.ArgumentParser()
p.add_argument("--samples", type=int, default=1000)
p.add_argument("--horizon", type=float, default=5.0)
p.add_argument("--radius", type=float, default=1.0)
p.add_argument("--hold", type=float, default=0.01)
p.add_argument("--out", default="noise_sensitivity_out")
a = p.parse_args()
HOLD = a.hold
out = Path(a.out)
out.mkdir(parents=True, exist_ok=True)
levels = [1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1]
paper = jaxetc.load_design("paper-21a")
cases = [
    ("tabuada sigma=0.1, no dwell time", "tabuada2007-sf", "tabuada", {}),
    ("rule (14), dwell time T", "paper-21a", "rule14", {}),
    ("dynamic, lam=1, theta=1", "paper-21a", "dynamic", {"lam": 1.0, "theta": 1.0}),
]
t0 = time.time()
res: dict = {"levels": levels, "samples": a.samples, "horizon": a.horizon, "radius": a.radius, "hold": HOLD}
print(f"{'rule':36s} {'level':>8s} {'tau_min':>10s} {'tau_avg':>10s} {'events/IC':>10s}")
for name, dname, mode, params in cases:
    d = jaxetc.load_design(dname)
    if params:
        d = d.for_rule(mode, params)
    rows = []
    for lev in [0.0] + levels:
        noise = f"gauss:std={lev * a.radius:g}:hold={HOLD:g}" if lev else None
        r = jaxetc.monte_carlo(
            d, mode=mode, samples=a.samples, radius=a.radius, horizon=a.horizon, seed=0, noise=noise, progress=False
        )
        rows.append({"level": lev, "tau_min": r.tau_min, "tau_avg": r.tau_avg, "events_per_ic": r.events_per_ic})
        print(f"{name:36s} {lev:8.0e} {r.tau_min:10.4g} {r.tau_avg:10.4g} {r.events_per_ic:10.1f}", flush=True)
    res[name] = rows

fig, axes = figure(1, 2, figsize=(11, 4))
for (name, *_), style in zip(cases, ("o-", "s-", "x--")):  # rule (14) and the dynamic rule may overlap
    rows = res[name][1:]
    lv = [r["level"] for r in rows]
    (ln,) = axes[0].loglog(lv, [r["tau_min"] for r in rows], style, label=name, ms=5)
    axes[0].axhline(res[name][0]["tau_min"], color=ln.get_color(), ls=":", lw=0.8)
    axes[1].loglog(lv, [r["tau_avg"] for r in rows], style, color=ln.get_color(), label=name, ms=5)
    axes[1].axhline(res[name][0]["tau_avg"], color=ln.get_color(), ls=":", lw=0.8)
for ax, what in zip(axes, ("tau_min", "tau_avg")):
    ax.set_xlabel("noise std / radius of the initial conditions")
    ax.set_ylabel(f"{what} (s)")
    ax.grid(alpha=0.3, which="both")
axes[0].legend(fontsize=7)
fig.suptitle(
    f"measurement noise held {HOLD:g} s: {a.samples} conditions, {a.horizon:g} s (dotted: without noise)", fontsize=9
)
fig.tight_layout()
fig.savefig(out / "noise_tau.png", dpi=120)

print(f"\n{'design':10s} {'tau_avg':>9s} {'L2 gain':>9s} {'95% CI':>20s} {'ult. bound':>10s}")
l2 = []
for dname in ("paper-19", "paper-21a", "paper-21b"):
    r = jaxetc.monte_carlo(
        dname,
        samples=a.samples,
        radius=1e-6,
        horizon=2 * a.horizon,
        seed=0,
        disturbance=f"gauss:std=1:hold={HOLD:g}",
        progress=False,
    )
    g, ub = r.summary("l2_gain"), r.summary("ultimate_bound")
    l2.append(
        {"design": dname, "tau_avg": r.tau_avg, "l2_gain": g["mean"], "ci": g["ci"], "ultimate_bound": ub["mean"]}
    )
    print(f"{dname:10s} {r.tau_avg:9.4g} {g['mean']:9.4g} {g['ci'][0]:9.4g}..{g['ci'][1]:<9.4g} {ub['mean']:10.4g}")
res["l2"] = l2
fig, ax = figure(figsize=(6, 4))
for row in l2:
    ax.errorbar(
        row["tau_avg"],
        row["l2_gain"],
        yerr=[[row["l2_gain"] - row["ci"][0]], [row["ci"][1] - row["l2_gain"]]],
        fmt="o",
        capsize=3,
        label=row["design"],
    )
ax.xaxis.set_major_locator(MaxNLocator(4))
ax.set_xlabel("tau_avg (s)")
ax.set_ylabel("empirical L2 gain w -> xp")
ax.grid(alpha=0.3)
ax.legend(fontsize=8)
ax.set_title(f"Table I's designs, Gaussian disturbance std 1 held {HOLD:g} s, {2 * a.horizon:g} s", fontsize=9)
fig.tight_layout()
fig.savefig(out / "l2_tau.png", dpi=120)
(out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
print(f"\nwritten {out}/noise_tau.png, l2_tau.png, results.json ({time.time() - t0:.0f} s)")
