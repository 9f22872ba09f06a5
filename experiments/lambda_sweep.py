"""The lambda heuristic measured: l4 log-spaced, crossed with time scales (writes sweep_out/).
`--smoke` runs three points with a few initial conditions."""

import argparse

from jaxetc.studies.sweep import parse_weights, sweep

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
p.add_argument("--out", default="lambda_sweep_out")
a = p.parse_args()
if a.smoke:
    w, ts, samples, horizon = parse_weights(grid="1,0,0,{1e-1..1e3:3}"), [1.0], 10, 2.0
else:
    w, ts, samples, horizon = parse_weights(grid="1,0,0,{1e-2..1e4:13}"), [1.0, 0.3, 0.1], 100, 20.0
rows = sweep("donkers2012", w, ts, samples=samples, horizon=horizon, out=a.out, workers=1 if a.smoke else 2, force=True)
for r in rows:
    print(r["l4"], r["time_scale"], r["T"], r["eps_mu"], r["L"], r["tau_avg"])
print(f"written {a.out}/sweep.csv and {a.out}/sweep.png")
