"""Where the simulator's time goes, on the benchmark workload (the paper's third printed design).

Measures, on one device: the rule (14) kernel with and without the control figures (cost, decay rate);
the same design time-triggered with the same number of iterations (the floor: propagation, bookkeeping,
the while loop); iterations per transmission; unresolved slow-path sub-intervals. `--trace` also prints the
XLA kernels that take the most time (jax.profiler), and with `--lines` that time by line of jaxetc's source (each
kernel mapped to the lines that produced it through the stack frames of the compiled step; the kernels are traced
anew, not read from the cache of exported modules, whose steps carry no source lines). `--smoke` uses 200 lanes
and 2 s.

`--disturbance SPEC` (jaxetc/environment.py) measures the kernel under that signal beside the nominal one, per
iteration and in iterations: with and without the control figures, and without the piece inside the dwell time
(`loop.dwell_boundary`, turned off through `sim/run.py: PRE_HOLD` for the measurement only). With `--trace` the
profile is that of the kernel under the signal. Run it pinned to one core for per-iteration figures that do not
depend on the thread pool: `taskset -c 0 python experiments/profile_sim.py --disturbance gauss:std=1:hold=0.01`."""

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
p.add_argument("--lines", action="store_true", help="with --trace: the kernels' time by line of jaxetc's source")
p.add_argument("--disturbance", metavar="SPEC", default=None, help="also the kernel under this held signal")
a = p.parse_args()
if a.lines:  # trace the kernels here: a step read from the exported modules' cache has no source lines
    os.environ["JAXETC_NO_EXPORT"] = "1"
N, horizon = (200, 2.0) if a.smoke else (a.lanes, 20.0)
d = jaxetc.load_design("paper-21b")
z_raw = sample_ball(N, 6, 25.0, 0)
z, _ = normalise(z_raw)  # the homogeneous kernels start from z(0) / |z(0)| (as the driver hands them)
valid = np.ones(N, bool)


def queue(system):
    """The kernel's queue rows as the driver forms them: renormalised where the system is homogeneous, else as drawn
    (a signal has a scale of its own); with a signal its first draws and the conditions' keys."""
    return system.queue_rows(z if system.homogeneous else z_raw, np.ones(N), np.arange(N), 0)


def run(system, control, repeat=3):
    cfg = R.make_cfg(system, capacity=max(16, N // 32), max_events=0, dtype="float64", control=control)
    ms = 10**8
    rows = queue(system)
    R.run_batch(system, cfg, rows, valid, horizon, ms, 1)  # compile, warm up
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out, _ = R.run_batch(system, cfg, rows, valid, horizon, ms, 1)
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
traced = [(cont, False, cfg_off), (cont, True, cfg_on)]
if a.disturbance:
    from jaxetc.stats.driver import run_system

    env = run_system(d, None, None, None, None, None, None, None, None, a.disturbance, None, None)
    e_off, eo_off, ecfg_off = run(env, False)
    e_on, eo_on, ecfg_on = run(env, True)
    pre_hold, R.PRE_HOLD = R.PRE_HOLD, 0.0  # without the piece inside the dwell time (a measurement only)
    try:
        e_np, eo_np, _ = run(env, True)
    finally:
        R.PRE_HOLD = pre_hold
    eit, eit_np = eo_off["iterations"], eo_np["iterations"]
    nom_on = t_on / o_on["iterations"]
    print(f"under {a.disturbance} (step h = {env.h:.4g} s, degree {env.degree}, series terms {env.taylor}):")
    print(
        f"  control figures off: {e_off:.3f} s, {eit} iterations ({eit / it:.2f} x nominal), "
        f"{e_off / eit * 1e6:.0f} us per iteration ({e_off / eit / (t_off / it):.2f} x nominal)"
    )
    print(
        f"  control figures on: {e_on:.3f} s, {e_on / eo_on['iterations'] * 1e6:.0f} us per iteration "
        f"({e_on / eo_on['iterations'] / nom_on:.2f} x nominal); the run takes {e_on / t_on:.2f} x the nominal one"
    )
    print(
        f"  without the piece inside the dwell time (control figures on): {e_np:.3f} s, {eit_np} iterations, "
        f"{e_np / eit_np * 1e6:.0f} us per iteration: that piece costs about "
        f"{(e_on / eo_on['iterations'] - e_np / eit_np) * 1e6:.0f} us of an iteration"
    )
    traced = [(env, False, ecfg_off), (env, True, ecfg_on)]


def source_lines(cfg):
    """Each XLA instruction of the compiled step of `cfg` -> the innermost line of jaxetc that produced it."""
    import re

    step = next(v[1] for k, v in R._COMPILED.items() if k[0] == cfg)
    text = step.as_text()
    tables: dict = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
    sec = None
    for ln in text.splitlines():
        t = ln.strip()
        if t in tables:
            sec = t
            continue
        m = re.match(r"^(\d+) (.*)$", t)
        if sec is None or not m:
            sec = None if sec is not None and t else sec
            continue
        i, rest = int(m.group(1)), m.group(2)
        if sec in ("FileNames", "FunctionNames"):
            tables[sec][i] = rest.strip('"')
        else:
            tables[sec][i] = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}

    def innermost(fid):
        seen = set()
        while fid in tables["StackFrames"] and fid not in seen:  # a frame's parent_frame_id is its parent's index + 1
            seen.add(fid)
            fr = tables["StackFrames"][fid]
            loc = tables["FileLocations"][fr["file_location_id"]]
            f = tables["FileNames"][loc["file_name_id"]]
            if "jaxetc" in f:
                return f"{f.split('jaxetc/')[-1]}:{loc['line']} {tables['FunctionNames'][loc['function_name_id']]}"
            fid = fr["parent_frame_id"] - 1
        return None

    where = {}
    for ln in text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*?stack_frame_id=(\d+)", ln)
        if m and m.group(1) not in where:
            where[m.group(1)] = innermost(int(m.group(2)))
    return where


if a.trace:
    import re

    from jax._src.profiler import ProfileData

    for system, control, cfg in traced:
        d_ = tempfile.mkdtemp()
        rows = queue(system)
        with jax.profiler.trace(d_):
            out_t, _ = R.run_batch(system, cfg, rows, valid, horizon, 10**8, 1)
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
        if a.lines:
            where = source_lines(cfg)
            by = collections.Counter()
            for k, v in tot.items():
                if re.match(r"^(while|cond)\.\d+$", k) or k.startswith("end:"):
                    continue  # containers: their kernels are counted themselves
                by[where.get(k) or "(no line of jaxetc: copies, loop bookkeeping)"] += v
            leaf = sum(by.values())
            its = out_t["iterations"]
            print(f"   by line of jaxetc ({its} iterations; the profiler's own cost included, shares are what counts):")
            for k, v in by.most_common(15):
                print(f"   {v / 1e3 / its:8.1f} us/it {v / leaf:6.1%}  {k}")
