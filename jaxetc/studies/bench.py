"""`bench`: jaxetc against what users would pick instead, measured side by side in one run.

Workload: the paper's third design (weights 1,0,0,1e4, the printed controller), about 750 transmissions per
initial condition in 20 s; initial conditions uniform in the ball of radius 25, float64. Figure of merit:
initial-condition-seconds simulated per wall second (ICs x horizon / wall), compile time apart, with the
largest difference of transmission times to the NumPy reference. Also measured: the price of the control
figures (cost, decay rate) against the same run without them, and the fixed overhead of a repeated
`jaxetc evaluate` (imports, the persistent compilation cache, host work).
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["bench", "bench_cluster", "table", "FLOOR_FILE"]

FLOOR_FILE = Path(__file__).resolve().parents[1] / "bench_floor.json"


KEEP = 50  # transmission times kept per condition where jaxetc is compared with the peers
DISTURBANCE = "gauss:std=1:hold=0.01"  # the disturbance of the bench's row under a signal


def _jaxetc(design, z, horizon, devices=None, keep=KEEP, repeat=2, cost=True, disturbance=None):
    """Best of `repeat` runs (the first run after compilation also warms up the thread pools)."""
    from ..stats.driver import monte_carlo

    best = None
    for _ in range(repeat):
        r = monte_carlo(
            design,
            z0=z,
            horizon=horizon,
            devices=devices,
            first_events=keep,
            cost=cost,
            keep_rows=keep > 0,
            disturbance=disturbance,
        )
        if best is None or r.wall_s < best.wall_s:
            comp = best.compile_s if best is not None else r.compile_s
            best = dataclasses.replace(r, compile_s=max(comp, r.compile_s))
    return best


def _device_kind():
    from ..sim import jaxconf

    jaxconf.configure()  # before JAX loads: one XLA host device per core
    import jax

    d = jax.devices()
    return f"{len(d)} x {d[0].device_kind} ({d[0].platform})"


def _rss_million(horizon):
    code = (
        "import resource, time, jaxetc\n"
        "from jaxetc.stats.driver import monte_carlo\n"
        "d = jaxetc.load_design('paper-21b')\n"
        f"r = monte_carlo(d, samples=1_000_000, radius=25.0, horizon={horizon}, seed=0, keep_rows=False)\n"
        "import json; print(json.dumps({'wall_s': r.wall_s, 'compile_s': r.compile_s, 'ic_s_per_s': r.ic_seconds_per_s,"
        " 'tau_avg': r.tau_avg, 'rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _startup():
    """The fixed overhead of a repeated `jaxetc evaluate paper-21b --json` (the second of two runs, so that
    JAX's persistent compilation cache is warm): the process's wall time minus the simulation's own."""
    out = {}
    for i in range(2):
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "jaxetc", "evaluate", "paper-21b", "--json", "--quiet"],
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
        d = json.loads(r.stdout)
        out = {
            "process_wall_s": wall,
            "simulation_wall_s": d["wall_s"],
            "compile_s": d["compile_s"],
            "fixed_overhead_s": wall - d["wall_s"],
            "run": i + 1,
        }
    return out


def _design_sweep(n_points):
    from ..design.codesign import codesign
    from ..examples import donkers2012

    plant = donkers2012()
    codesign(plant, (1, 1, 1, 1))  # compile the cvxpy problem once
    l4 = np.geomspace(1e-2, 1e4, n_points)
    t0 = time.perf_counter()
    ok = 0
    for v in l4:
        try:
            ok += codesign(plant, (1, 0, 0, float(v)), check_plant=False).certified
        except Exception:
            pass
    dt = time.perf_counter() - t0
    return {"points": n_points, "certified": int(ok), "wall_s": dt, "solves_per_s": n_points / dt}


def bench(quick=False, peers=("scipy", "diffrax", "numpy"), progress=True, startup=True, cluster=None):
    from ..document import load_design
    from ..stats.sampling import sample_ball
    from . import peers as _peers

    design = load_design("paper-21b")
    say = (lambda m: (sys.stderr.write(m + "\n"), sys.stderr.flush())) if progress else (lambda m: None)
    res = {
        "workload": "paper-21b (printed controller), radius 25, float64",
        "device": _device_kind(),
        "cpu_count": os.cpu_count(),
        "quick": quick,
        "jaxetc": [],
        "peers": {},
        "skipped": {},
    }
    horizon = 5.0 if quick else 20.0
    res["horizon"] = horizon
    sizes = [2000] if quick else [100, 1000, 10_000, 100_000]
    ref_n = 2000 if quick else 1000
    # jaxetc, scaling with the number of initial conditions: the statistics (tau_min, tau_avg, ...)
    for n in sizes:
        z = sample_ball(n, 6, 25.0, seed=0)
        say(f"  jaxetc: {n} initial conditions, {horizon:g} s ...")
        r = _jaxetc(design, z, horizon, keep=0)
        res["jaxetc"].append(
            {
                "samples": n,
                "wall_s": r.wall_s,
                "compile_s": r.compile_s,
                "ic_s_per_s": r.ic_seconds_per_s,
                "events_per_ic": r.events_per_ic,
                "devices": r.devices,
            }
        )
    # the control figures (cost, continuous baseline, decay rate): on (the default, above) against off,
    # side by side, alternating
    nc = 2000 if quick else 10_000
    zc = sample_ball(nc, 6, 25.0, seed=0)
    say(f"  jaxetc: {nc} initial conditions with and without the control figures, alternating ...")
    on, off = [], []
    for _ in range(2 if quick else 4):
        on.append(_jaxetc(design, zc, horizon, keep=0, repeat=1, cost=True).wall_s)
        off.append(_jaxetc(design, zc, horizon, keep=0, repeat=1, cost=False).wall_s)
    res["control_figures"] = {
        "samples": nc,
        "wall_on_s": min(on),
        "wall_off_s": min(off),
        "overhead": min(on) / min(off) - 1.0,
        "overhead_paired_median": float(np.median(np.array(on) / np.array(off)) - 1.0),
    }
    # a piecewise-constant disturbance held at 0.01 s (jaxetc.environment): its throughput against the nominal
    # run's on the same conditions, alternating (the control figures on: under the signal they include the
    # continuous-feedback baseline driven by the same draws)
    nd = 2000 if quick else 100_000
    zd = sample_ball(nd, 6, 25.0, seed=0)
    say(f"  jaxetc: {nd} initial conditions with and without a disturbance ({DISTURBANCE}), alternating ...")
    nom, dis = [], []
    for _ in range(2):
        nom.append(_jaxetc(design, zd, horizon, keep=0, repeat=1))
        dis.append(_jaxetc(design, zd, horizon, keep=0, repeat=1, disturbance=DISTURBANCE))
    res["disturbance"] = {
        "samples": nd,
        "spec": DISTURBANCE,
        "ic_s_per_s_nominal": max(r.ic_seconds_per_s for r in nom),
        "ic_s_per_s": max(r.ic_seconds_per_s for r in dis),
        "ratio_paired_median": float(np.median([b.ic_seconds_per_s / a.ic_seconds_per_s for a, b in zip(nom, dis)])),
        "events_per_ic": dis[0].events_per_ic,
        "events_per_ic_nominal": nom[0].events_per_ic,
    }
    # and with the first KEEP transmission times of every condition kept, as the peers keep them: the
    # run compared with the peers (times, ratios)
    z_ref = sample_ball(ref_n, 6, 25.0, seed=0)
    say(f"  jaxetc: {ref_n} initial conditions, {horizon:g} s, first {KEEP} transmission times kept ...")
    ours_ref = _jaxetc(design, z_ref, horizon, keep=KEEP)
    res["jaxetc_kept"] = {
        "samples": ref_n,
        "kept": KEEP,
        "wall_s": ours_ref.wall_s,
        "compile_s": ours_ref.compile_s,
        "ic_s_per_s": ours_ref.ic_seconds_per_s,
    }
    if "numpy" in peers:
        say(f"  NumPy lockstep: {ref_n} initial conditions ...")
        t0 = time.perf_counter()
        n_np, first_np = _peers.numpy_lockstep(design, z_ref, horizon)
        dt = time.perf_counter() - t0
        diff = _maxdiff(first_np, ours_ref.first_events)
        res["peers"]["numpy"] = {
            "samples": ref_n,
            "wall_s": dt,
            "ic_s_per_s": ref_n * horizon / dt,
            "max_time_diff_s": diff,
            "same_counts": bool(np.array_equal(n_np, ours_ref.n_events)),
        }
        if not quick:
            z4 = sample_ball(10_000, 6, 25.0, seed=0)
            say("  NumPy lockstep: 10000 initial conditions ...")
            t0 = time.perf_counter()
            _peers.numpy_lockstep(design, z4, horizon)
            dt = time.perf_counter() - t0
            res["peers"]["numpy_10000"] = {"samples": 10_000, "wall_s": dt, "ic_s_per_s": 10_000 * horizon / dt}
    if "scipy" in peers:
        ns = 1 if quick else 5
        say(f"  SciPy solve_ivp: {ns} initial conditions ...")
        t0 = time.perf_counter()
        n_sp, first_sp = _peers.scipy_events(design, z_ref[:ns], horizon)
        dt = time.perf_counter() - t0
        res["peers"]["scipy"] = {
            "samples": ns,
            "wall_s": dt,
            "ic_s_per_s": ns * horizon / dt,
            "max_time_diff_s": _maxdiff(first_sp, ours_ref.first_events[:ns]),
        }
    if "diffrax" in peers:
        try:
            import diffrax  # noqa: F401

            # diffrax over at most 5 s of simulated time (IC-s/s does not depend on the horizon, and
            # its vmapped loops slow down badly on long horizons)
            hd = min(horizon, 5.0)
            for nd in [20] if quick else [100]:
                say(f"  diffrax: {nd} initial conditions, {hd:g} s ...")
                zd = sample_ball(nd, 6, 25.0, seed=0)
                t0 = time.perf_counter()
                _peers.diffrax_events(design, zd, hd)  # compile (and a first run)
                tc = time.perf_counter() - t0
                t0 = time.perf_counter()
                n_dx, first_dx = _peers.diffrax_events(design, zd, hd)
                dt = time.perf_counter() - t0
                ours_d = _jaxetc(design, zd, hd)
                res["peers"][f"diffrax_{nd}"] = {
                    "samples": nd,
                    "horizon": hd,
                    "wall_s": dt,
                    "compile_s": max(tc - dt, 0.0),
                    "ic_s_per_s": nd * hd / dt,
                    "max_time_diff_s": _maxdiff(first_dx, ours_d.first_events),
                }
        except ImportError:
            res["skipped"]["diffrax"] = "not installed (pip install 'jaxetc[bench]')"
    # cores
    import jax

    if len(jax.devices()) > 1:
        ncore = 2000 if quick else 10_000
        zc = sample_ball(ncore, 6, 25.0, seed=0)
        r1 = _jaxetc(design, zc, horizon, devices=1)
        r2 = _jaxetc(design, zc, horizon)
        res["cores"] = {
            "samples": ncore,
            "one_device_ic_s_per_s": r1.ic_seconds_per_s,
            "all_devices_ic_s_per_s": r2.ic_seconds_per_s,
            "devices": r2.devices,
            "speedup": r2.ic_seconds_per_s / r1.ic_seconds_per_s,
        }
    if not quick:
        say(
            f"  one million initial conditions (horizon {horizon:g} s; a few minutes), in a child process for its peak memory ..."
        )
        res["million"] = {"horizon": horizon, **_rss_million(horizon)}
    if startup:
        say("  the fixed overhead of a repeated `jaxetc evaluate paper-21b --json` ...")
        res["startup"] = _startup()
    if cluster:
        say(f"  the same 1e5 conditions on a Dask cluster ({cluster}) against this process ...")
        try:
            res["cluster"] = bench_cluster(cluster, design, quick=quick, say=say)
        except Exception as exc:  # the figures measured so far are kept, the failure reported beside them
            res["cluster"] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
    say("  design sweep (reusing the compiled problem) ...")
    res["design_sweep"] = _design_sweep(10 if quick else 100)
    r_np = res["peers"].get("numpy")
    if r_np:
        res["ratio_vs_numpy"] = ours_ref.ic_seconds_per_s / r_np["ic_s_per_s"]
    if "scipy" in res["peers"]:
        res["ratio_vs_scipy"] = ours_ref.ic_seconds_per_s / res["peers"]["scipy"]["ic_s_per_s"]
    ours_1e4 = [r for r in res["jaxetc"] if r["samples"] == 10_000]
    if "numpy_10000" in res["peers"] and ours_1e4:
        res["ratio_vs_numpy_10000"] = ours_1e4[0]["ic_s_per_s"] / res["peers"]["numpy_10000"]["ic_s_per_s"]
    res["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["target_ic_s_per_s"] = 1e5
    return res


def _maxdiff(a, b):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    m = np.isfinite(a) & np.isfinite(b)
    if not m.any():
        return None
    return float(np.max(np.abs(a[m] - b[m])))


def table(res) -> str:
    L = [
        f"jaxetc bench ({'quick' if res['quick'] else 'full'}): {res['workload']}, horizon {res['horizon']:g} s, {res['device']}"
    ]
    L.append(f"  {'what':<34} {'ICs':>8} {'wall s':>8} {'compile s':>9} {'IC-s/s':>10} {'max |dt| s':>11}")
    for r in res["jaxetc"]:
        L.append(f"  {'jaxetc':<34} {r['samples']:>8} {r['wall_s']:8.2f} {r['compile_s']:9.2f} {r['ic_s_per_s']:10.0f}")
    if "jaxetc_kept" in res:
        r = res["jaxetc_kept"]
        L.append(
            f"  {'jaxetc, first {} times kept'.format(r['kept']):<34} {r['samples']:>8} {r['wall_s']:8.2f} {r['compile_s']:9.2f} {r['ic_s_per_s']:10.0f}"
        )
    for k, r in res["peers"].items():
        md = r.get("max_time_diff_s")
        L.append(
            f"  {k:<34} {r['samples']:>8} {r['wall_s']:8.2f} {r.get('compile_s', 0):9.2f} {r['ic_s_per_s']:10.0f} "
            f"{'' if md is None else f'{md:11.2e}'}"
        )
    for k, v in res["skipped"].items():
        L.append(f"  {k:<34} skipped: {v}")
    if "ratio_vs_numpy" in res:
        L.append(
            f"  ratio jaxetc / NumPy lockstep: {res['ratio_vs_numpy']:.1f}x"
            + (
                f" (at 10,000 conditions, statistics only: {res['ratio_vs_numpy_10000']:.1f}x)"
                if "ratio_vs_numpy_10000" in res
                else ""
            )
        )
    if "ratio_vs_scipy" in res:
        L.append(f"  ratio jaxetc / SciPy solve_ivp: {res['ratio_vs_scipy']:.0f}x")
    if "cores" in res:
        c = res["cores"]
        L.append(
            f"  cores: {c['devices']} devices {c['all_devices_ic_s_per_s']:.0f} IC-s/s vs 1 device "
            f"{c['one_device_ic_s_per_s']:.0f}: {c['speedup']:.2f}x"
        )
    if "million" in res:
        m = res["million"]
        if "error" in m:
            L.append(f"  1e6 initial conditions: failed ({m['error']})")
        else:
            L.append(
                f"  1e6 initial conditions, {m['horizon']:g} s: {m['wall_s']:.1f} s, {m['ic_s_per_s']:.0f} IC-s/s, "
                f"peak RSS {m['rss_mib']:.0f} MiB"
            )
    if "control_figures" in res:
        c = res["control_figures"]
        L.append(
            f"  control figures (cost, continuous baseline, decay rate), {c['samples']} conditions: "
            f"{100 * c['overhead']:+.0f}% wall time (best of each; paired median {100 * c['overhead_paired_median']:+.0f}%)"
        )
    if "disturbance" in res:
        c = res["disturbance"]
        L.append(
            f"  under a disturbance ({c['spec']}), {c['samples']} conditions: {c['ic_s_per_s']:.0f} IC-s/s, "
            f"{c['ratio_paired_median']:.2f} x the nominal run's (paired median; {c['events_per_ic']:.1f} against "
            f"{c['events_per_ic_nominal']:.1f} transmissions per condition)"
        )
    if "startup" in res:
        st = res["startup"]
        if "error" in st:
            L.append(f"  fixed overhead of a repeated evaluate: failed ({st['error']})")
        else:
            L.append(
                f"  fixed overhead of a repeated `jaxetc evaluate paper-21b --json`: {st['fixed_overhead_s']:.2f} s "
                f"(process {st['process_wall_s']:.2f} s, simulation {st['simulation_wall_s']:.2f} s, compile {st['compile_s']:.2f} s)"
            )
    if "cluster" in res:
        c = res["cluster"]
        if "error" in c:
            L.append(f"  cluster: failed ({c['error']})")
        else:
            L.append(
                f"  cluster {c['address']}: {c['samples']} conditions in {c['wall_s']:.1f} s = {c['ic_s_per_s']:.0f} IC-s/s "
                f"against {c['local_ic_s_per_s']:.0f} in one process (best of {c['rounds']} alternating runs each: "
                f"{100 * (c['ratio_best'] - 1):+.0f}%; median of the pairs {100 * (c['ratio'] - 1):+.0f}%); "
                f"{c['chunks']} chunks, {1e3 * c['overhead_per_chunk_s']:.0f} ms overhead per chunk"
            )
    ds = res["design_sweep"]
    L.append(
        f"  design sweep: {ds['points']} co-designs (certified {ds['certified']}) in {ds['wall_s']:.1f} s = "
        f"{ds['solves_per_s']:.1f} solves/s"
    )
    tgt = res["target_ic_s_per_s"]
    if res["quick"]:
        best = max(r["ic_s_per_s"] for r in res["jaxetc"])
        L.append(
            f"  target 1e5 IC-s/s (for 1e4 to 1e6 conditions over 20 s; not this quick workload): "
            f"{best:.0f} IC-s/s here"
        )
    else:
        pts = [(r["samples"], r["ic_s_per_s"]) for r in res["jaxetc"] if r["samples"] >= 10_000]
        if "million" in res and "ic_s_per_s" in res["million"] and res["million"]["horizon"] == res["horizon"]:
            pts.append((1_000_000, res["million"]["ic_s_per_s"]))
        parts = [f"{n:.0e}: {v:.0f} ({'reached' if v >= tgt else f'{tgt / v:.2f}x short'})" for n, v in pts]
        L.append("  target 1e5 IC-s/s for 1e4 to 1e6 conditions: " + ", ".join(parts))
    return "\n".join(L)


def bench_cluster(address: str, design, quick: bool = False, say=print, rounds: int | None = None) -> dict:
    """The same conditions on the cluster and in this process, alternately (`rounds` pairs: this machine's
    noise of 20-30% between runs is larger than the difference measured): throughput, the ratio of the
    walls (median of the pairs, and best against best), and the overhead per chunk: the workers' time not
    spent simulating (scheduling, transfers, a worker idle while the last chunks run), `(wall x worker
    threads - the chunks' own simulation times) / chunks`, in the best cluster run. The workers compile first (a
    warm-up run of the same chunk size), and this process's run is timed without its compilation."""
    from ..stats.driver import cluster_chunk, monte_carlo
    from .cluster import connect

    n = 20_000 if quick else 100_000
    horizon = 5.0 if quick else 20.0
    rounds = (1 if quick else 3) if rounds is None else rounds
    try:
        client, owned = connect(address)
    except InputError as exc:
        return {"error": str(exc)}
    pairs, idle = [], 0.0
    try:
        workers = len(client.scheduler_info().get("workers", {}))
        threads = max(1, sum(client.nthreads().values()))  # a chunk a thread at once
        chunk = cluster_chunk(n, workers)  # the default of a run
        monte_carlo(design, samples=2 * chunk, horizon=horizon, client=client, chunk_size=chunk, keep_rows=False)
        for _ in range(rounds):
            t0 = time.perf_counter()
            rc = monte_carlo(design, samples=n, horizon=horizon, client=client, keep_rows=False)
            wall_c = time.perf_counter() - t0
            rl = monte_carlo(design, samples=n, horizon=horizon, keep_rows=False)  # the workers idle meanwhile
            pairs.append((wall_c, rl.wall_s))
            if wall_c == min(p[0] for p in pairs):
                idle = max(wall_c * threads - rc.meta["chunks_wall_s"], 0.0)
    finally:
        if owned is not None:
            owned.close()
    chunks = rc.meta["chunks"]
    wc, wl = min(p[0] for p in pairs), min(p[1] for p in pairs)
    return {
        "address": address,
        "samples": n,
        "horizon": horizon,
        "workers": workers,
        "chunks": chunks,
        "rounds": rounds,
        "pairs_s": pairs,
        "wall_s": wc,
        "ic_s_per_s": n * horizon / wc,
        "local_wall_s": wl,
        "local_ic_s_per_s": n * horizon / wl,
        "ratio": float(np.median([c / l for c, l in pairs])),
        "ratio_best": wc / wl,
        "overhead_per_chunk_s": idle / max(chunks, 1),
        "same_tau_avg": abs(rc.tau_avg - rl.tau_avg) <= 1e-12 * abs(rl.tau_avg),
    }
