"""Where the simulator's time goes, on the benchmark workload (the paper's third printed design).

Measures, on one device and one chunk: the full rule (14) kernel; the same design time-triggered
with the same number of steps (the floor: propagation, bookkeeping, the while loop); the number of
iterations per transmission and the share of lane-steps sent to the slow path. The difference
between the first two is the price of the event logic (the trigger's polynomial and its Bernstein
coefficients, Newton, the state at the transmission, the slow path). `--smoke` uses 200 lanes and 2 s."""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxetc
from jaxetc import _sim as S
from jaxetc._montecarlo import sample_ball

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
p.add_argument("--lanes", type=int, default=2048)  # the default chunk per device
a = p.parse_args()
N, horizon = (200, 2.0) if a.smoke else (a.lanes, 20.0)
d = jaxetc.load_design("paper-21b")


def run(system, cap):
    cfg = S.make_cfg(system, capacity=cap, max_events=0, dtype="float64")
    k = S.get_kernel(cfg, 1)
    args = (S.kernel_params(system, "float64"), jnp.asarray(sample_ball(N, system.nz, 25.0, 0)), jnp.ones(N, bool),
            jnp.asarray(horizon), jnp.asarray(10**8))
    exe = k.lower(*args).compile()
    jax.block_until_ready(exe(*args))
    best = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        out = jax.block_until_ready(exe(*args))
        best = min(best, time.perf_counter() - t0)
    return best, {k: np.asarray(v) for k, v in out.items()}


cont = S.HybridSystem.from_design(d)
t_c, o_c = run(cont, max(16, N // 32))
it = int(o_c["iterations"])
per = S.HybridSystem.from_design(d, mode="periodic", h=horizon / it)
t_p, o_p = run(per, 16)
ev = o_c["n_ev"].mean()
print(f"lanes {N}, horizon {horizon:g} s, step h = {cont.h:.4g} s, trigger polynomial degree {cont.degree}, series terms {cont.taylor}")
print(f"rule (14): {t_c:.3f} s, {it} iterations ({it / ev:.2f} per transmission), {t_c / it * 1e6:.0f} us per iteration, "
      f"{t_c / it / N * 1e9:.0f} ns per lane-step")
print(f"time-triggered, same iteration count: {t_p:.3f} s ({t_p / t_c:.0%} of the rule's time: the loop's floor)")
print(f"event logic (polynomial, Bernstein, Newton, event state, slow path): {t_c - t_p:.3f} s ({(t_c - t_p) / t_c:.0%})")
print(f"unresolved slow-path sub-intervals: {o_c['unresolved'].sum() / (it * N):.2e} of lane-steps; "
      f"max localisation error estimate {o_c['loc_err'].max():.1e} s")
