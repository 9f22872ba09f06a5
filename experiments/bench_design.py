"""Design benchmark: the time of one co-design (with its certificate) and the solves per second of a
weight sweep that reuses the compiled cvxpy problem (Parameters, DPP). `--smoke`: 10 points."""

import argparse
import time

import numpy as np

import jaxetc

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
a = p.parse_args()
n = 10 if a.smoke else 100
plant = jaxetc.donkers2012()
t0 = time.perf_counter()
jaxetc.codesign(plant, (1, 1, 1, 1))
first = time.perf_counter() - t0
t0 = time.perf_counter()
jaxetc.codesign(plant, (1, 1, 1, 1))
one = time.perf_counter() - t0
designer = jaxetc.Designer(plant)
t0 = time.perf_counter()
ok = sum(designer.solve((1, 0, 0, float(v))).certified for v in np.geomspace(1e-2, 1e4, n))
dt = time.perf_counter() - t0
print(f"first co-design (builds and compiles the problem): {first:.3f} s")
print(f"one co-design with its certificate, problem reused: {one * 1e3:.1f} ms")
print(f"weight sweep: {n} points, {ok} certified, {dt:.2f} s = {n / dt:.1f} solves/s")
