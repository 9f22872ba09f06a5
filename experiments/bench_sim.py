"""Simulator benchmark: initial-condition-seconds per wall second for 1e2 to 1e6 initial conditions
(the paper's third printed design, 20 s; 1e6 at 2 s), compile time apart. `--smoke`: 1e2 and 1e3."""

import argparse

import jaxetc

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
a = p.parse_args()
d = jaxetc.load_design("paper-21b")
sizes = (
    [(100, 20.0), (1000, 20.0)]
    if a.smoke
    else [(100, 20.0), (1000, 20.0), (10_000, 20.0), (100_000, 20.0), (1_000_000, 2.0)]
)
print(f"{'ICs':>9} {'horizon':>7} {'compile s':>9} {'wall s':>8} {'IC-s/s':>10}")
for n, hz in sizes:
    r = jaxetc.monte_carlo(d, samples=n, horizon=hz, seed=0)
    print(f"{n:9d} {hz:7g} {r.compile_s:9.2f} {r.wall_s:8.2f} {r.ic_seconds_per_s:10.0f}")
