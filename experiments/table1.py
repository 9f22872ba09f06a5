"""Table I of the paper through the library: the three co-designs of (19)/(21), 100 initial
conditions in the ball of radius 25, 20 s. `--smoke` shrinks it for CI."""

import argparse

import jaxetc
from jaxetc.examples import PAPER_ROWS

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
a = p.parse_args()
samples, horizon = (20, 2.0) if a.smoke else (100, 20.0)

plant = jaxetc.donkers2012()
print(f"{'problem':<22} {'T':>8} {'mu':>9} {'eps':>10} {'L':>7} {'tau_min':>8} {'tau_avg':>8}   paper: T, tau_avg")
for name, row in PAPER_ROWS.items():
    d = jaxetc.codesign(plant, row["weights"])
    r = jaxetc.monte_carlo(d, samples=samples, radius=25.0, horizon=horizon, seed=0)
    print(
        f"{name:<22} {d.T:8.4g} {d.mu:9.5g} {1 / d.eps1:10.4g} {d.L:7.4g} {r.tau_min:8.4g} {r.tau_avg:8.4g}"
        f"   {row['T']}, {row['tau_avg']}"
    )
