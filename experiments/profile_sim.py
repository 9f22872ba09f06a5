"""Where the simulator's time goes, on the benchmark workload (the paper's third printed design).

Measures, on one device: the rule (14) kernel with and without the control figures (cost, decay rate);
the same design time-triggered with the same number of iterations (the floor: propagation, bookkeeping,
the while loop); iterations per transmission; unresolved slow-path sub-intervals. `--trace` also prints the
XLA kernels that take the most time (jax.profiler). `--smoke` uses 200 lanes and 2 s."""

import argparse
import collections
import glob
import os
import tempfile
import time

os.environ.setdefault("JAXETC_NO_HOST_DEVICES", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxetc  # noqa: E402
from jaxetc.sim import run as R  # noqa: E402
from jaxetc.sim.system import HybridSystem  # noqa: E402
from jaxetc.stats.sampling import normalise, sample_ball  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
p.add_argument("--lanes", type=int, default=1024)  # the default lanes per device
p.add_argument("--trace", action="store_true")
a = p.parse_args()
N, horizon = (200, 2.0) if a.smoke else (a.lanes, 20.0)
d = jaxetc.load_design("paper-21b")
z, _ = normalise(sample_ball(N, 6, 25.0, 0))
valid = np.ones(N, bool)


def run(system, control, repeat=3):
    cfg = R.make_cfg(system, capacity=max(16, N // 32), max_events=0, dtype="float64", control=control)
    ms = 10**8
    R.run_batch(system, cfg, z, valid, horizon, ms, 1)  # compile, warm up
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out, _ = R.run_batch(system, cfg, z, valid, horizon, ms, 1)
        best = min(best, time.perf_counter() - t0)
    return best, out, cfg


cont = HybridSystem.from_design(d)
t_off, o_off, cfg_off = run(cont, False)
t_on, o_on, cfg_on = run(cont, True)
it = o_off["iterations"]
per = HybridSystem.from_design(d, mode="periodic", h=horizon / it)
t_p, _, _ = run(per, False)
ev = o_off["per"]["n_ev"].mean()
print(
    f"lanes {N}, horizon {horizon:g} s, step h = {cont.h:.4g} s, trigger polynomial degree {cont.degree}, series terms {cont.taylor}"
)
print(
    f"rule (14), control figures off: {t_off:.3f} s, {it} iterations ({it / ev:.2f} per transmission), "
    f"{t_off / it * 1e6:.0f} us per iteration, {t_off / it / N * 1e9:.0f} ns per lane-step"
)
print(f"rule (14), control figures on: {t_on:.3f} s ({t_on / t_off - 1:+.0%})")
print(f"time-triggered, same iteration count: {t_p:.3f} s ({t_p / t_off:.0%} of the rule's time: the loop's floor)")
print(
    f"event logic (polynomial, Bernstein, Newton, event state, slow path): {t_off - t_p:.3f} s ({(t_off - t_p) / t_off:.0%})"
)
print(
    f"unresolved slow-path sub-intervals: {o_off['per']['unresolved'].sum() / (it * N):.2e} of lane-steps; "
    f"max localisation error estimate {o_off['per']['loc_err'].max():.1e} s"
)
if a.trace:
    from jax._src.profiler import ProfileData

    for control, cfg in ((False, cfg_off), (True, cfg_on)):
        d_ = tempfile.mkdtemp()
        with jax.profiler.trace(d_):
            R.run_batch(cont, cfg, z, valid, horizon, 10**8, 1)
        pd = ProfileData.from_file(glob.glob(f"{d_}/**/*.xplane.pb", recursive=True)[0])
        tot = collections.Counter()
        for plane in pd.planes:
            for line in plane.lines:
                for e in line.events:
                    if not e.name.startswith(("$", "ThunkExecutor", "np.", "Pjit")):
                        tot[e.name] += e.duration_ns
        print(f"-- control figures {'on' if control else 'off'}: the XLA kernels that take the most time")
        for k, v in tot.most_common(12):
            print(f"   {v / 1e6:8.1f} ms  {k}")
