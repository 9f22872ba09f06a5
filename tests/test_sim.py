"""The JAX hybrid simulator and the Monte Carlo statistics (issue: simulator and evaluator)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import jaxetc
from jaxetc import monte_carlo, sample_ball, simulate
from jaxetc.examples import PAPER_ROWS, paper_design
from jaxetc.sim import loop, tables
from jaxetc.sim.system import HybridSystem
from jaxetc.status import STATUS

from .helpers import COST_RTOL, LOC_TOL, U32, U, dwell_bound, event_time_bound, loc_tol, sum_bound
from .reference import reference_decentralized, reference_events

PAPER = ["paper-19", "paper-21a", "paper-21b"]
Z0S = [[10, -10, 0, 0, 0, 0], [3, 1, -2, 5, 0.5, -1], [-7, 2, 4, -1, 0, 3]]


def design(name):
    return jaxetc.load_design(paper_design(name))


@pytest.mark.parametrize("name", PAPER)
def test_first_50_transmissions_agree_with_scipy_reference(name):
    d = design(name)
    for z0 in Z0S:
        ref = reference_events(d, z0, 50)
        ours = simulate(d, z0, horizon=20).event_times[:50]
        assert ours.size == 50
        # both localise each transmission (the kernel to LOC_TOL, the reference to REF_XTOL < LOC_TOL)
        np.testing.assert_array_less(np.abs(ours - ref), event_time_bound(ref) + 1e-300)


@pytest.mark.slow
def test_whole_trajectory_agrees_with_reference():
    d = design("paper-21b")
    ref = reference_events(d, Z0S[0], 100_000, horizon=20)
    r = simulate(d, Z0S[0], horizon=20)
    assert r.n_events == ref.size
    np.testing.assert_array_less(np.abs(r.event_times - ref), event_time_bound(ref))


@pytest.mark.parametrize("name", PAPER)
def test_table_one_from_published_controllers(name):
    row = PAPER_ROWS[name]
    d = design(name)
    r = monte_carlo(d, samples=100, radius=25, horizon=20, seed=0)
    assert r.status_counts == {"ok": 100}
    assert abs(r.tau_min - d.T) <= dwell_bound(20.0, d.T)  # tau_min = T
    # the paper's 100 conditions are not ours: its tau_avg and ours are two independent estimates of the same mean,
    # whose difference has about sqrt(2) times our standard error (read off our 95% interval: a 95% test of the
    # difference), plus half a unit of the 4th digit the paper prints
    lo, hi = r.tau_avg_ci
    assert abs(r.tau_avg - row["tau_avg"]) <= math.sqrt(2) * (hi - lo) / 2 + 0.5e-4


def test_closed_form_integrator_loop():
    # xp' = u, y = xp; xc' = 0, u = xc: between transmissions e_y = -xc tau, e_u = 0, so the crossing
    # gamma |xc| tau = sqrt(eps1) |xp + xc tau| gives tau_k = 2^k for gamma = 2, eps1 = 1: t_k = 2^k - 1
    doc = {
        "plant": {"A": [[0.0]], "B": [[1.0]], "C": [[1.0]]},
        "controller": {"A": [[0.0]], "B": [[0.0]], "C": [[1.0]]},
        "trigger": {"gamma": 2.0, "eps1": 1.0, "T": 0.01},
    }
    r = simulate(doc, [1.0, 1.0, 0.0, 0.0], horizon=40)
    exact = np.array([1.0, 3, 7, 15, 31])
    np.testing.assert_array_less(np.abs(r.event_times - exact), event_time_bound(exact))
    # with a dwell time longer than the first interval, the first transmission is at T exactly
    doc["trigger"]["T"] = 1.5
    r = simulate(doc, [1.0, 1.0, 0.0, 0.0], horizon=10)
    assert r.event_times[0] == 1.5  # 0 + 1.5, exact
    # after t = 1.5, xp = 2.5: tau = sqrt(1) * 2.5 / (1 * (2 - 1)) = 2.5
    assert abs(r.event_times[1] - 4.0) <= event_time_bound([1.5, 4.0])[1]


@pytest.mark.slow
def test_batch_equals_python_loop():
    d = design("paper-21a")
    z = sample_ball(12, 6, 25.0, seed=3)
    mc = monte_carlo(d, z0=z, horizon=5.0, first_events=40)
    for i in range(z.shape[0]):
        one = simulate(d, z[i], horizon=5.0)
        n = min(40, one.n_events)
        # the same arithmetic in a batch: the localisations may end on other iterates within LOC_TOL of the root
        np.testing.assert_array_less(
            np.abs(mc.first_events[i, :n] - one.event_times[:n]), event_time_bound(one.event_times[:n])
        )
        assert mc.n_events[i] == one.n_events


@pytest.mark.slow
def test_chunks_and_devices_do_not_change_results():
    d = design("paper-21b")
    a = monte_carlo(d, samples=37, horizon=3.0, seed=5, chunk=8, histogram=True)
    b = monte_carlo(d, samples=37, horizon=3.0, seed=5, chunk=64, devices=1, histogram=True)
    assert a.hist.sum() > 0
    np.testing.assert_array_equal(a.n_events, b.n_events)
    # t_last after n transmissions whose localisations may end on other iterates (event_time_bound's k-th term)
    np.testing.assert_array_less(np.abs(a.t_last - b.t_last), 2 * a.n_events * (LOC_TOL + U * b.t_last) + 1e-300)
    np.testing.assert_array_equal(a.hist, b.hist)


def test_float32_close_to_float64():
    d = design("paper-21b")
    r64 = simulate(d, Z0S[1], horizon=5)
    r32 = simulate(d, Z0S[1], horizon=5, dtype="float32")
    # float32 localises each transmission to loc_tol(h, float32) and rounds its times to float32's u
    h = float(HybridSystem.from_design(d).params["h"])
    bound = event_time_bound(r64.event_times[:30], loc_tol(h, "float32"), U32)
    np.testing.assert_array_less(np.abs(r32.event_times[:30] - r64.event_times[:30]), bound)


def test_renormalisation_changes_no_event_time():
    d = design("paper-21b")
    z0 = np.array(Z0S[2], float)
    a = simulate(d, z0, horizon=10).event_times
    b = simulate(d, 1e6 * z0, horizon=10).event_times
    c = simulate(d, 1e-6 * z0, horizon=10).event_times
    assert a.size == b.size == c.size
    bound = event_time_bound(a)
    assert np.all(np.abs(a - b) <= bound) and np.all(np.abs(a - c) <= bound)


def test_periodic_and_petc():
    d = design("paper-21b")
    r = simulate(d, Z0S[0], horizon=1.0, mode="periodic", h=0.01)
    # the kernel's sampled times are k h, one rounding each, as here (2 u t)
    grid = 0.01 * np.arange(1, 101)
    np.testing.assert_array_less(np.abs(r.event_times - grid), 2 * U * grid)
    h = 1e-3
    r = simulate(d, Z0S[0], horizon=1.0, mode="petc", h=h)
    k = r.event_times / h  # k h rounded, then divided by h: two roundings
    np.testing.assert_array_less(np.abs(k - np.round(k)), 4 * U * k)
    assert r.n_events < 1000  # not every sample
    iet = np.diff(r.event_times)
    assert iet.min() >= h - 4 * U * r.event_times[-1]


def test_decentralized_against_reference():
    d = design("paper-19")
    z0 = [1, -1, 0.5, 0.2, 0, 0]
    ref = reference_decentralized(d, z0, n_events=12)
    r = simulate(d, z0, horizon=ref[-1] + 1e-9, mode="decentralized", sigma=[1e-3, 1e-3], eps=[1e-3, 1e-3])
    np.testing.assert_array_less(np.abs(r.event_times[:12] - ref), event_time_bound(ref))


@pytest.mark.slow
def test_decentralized_monte_carlo_against_reference():
    # condition 53 of this sample: near-simultaneous transmissions of the two nodes (intervals down
    # to 3e-8 s); the engine before the trigger polynomial was off by 1e-9 s from its 79th event
    d = design("paper-19")
    z = sample_ball(200, 6, 25.0, seed=0)[53:54]
    r = monte_carlo(d, z0=z, horizon=0.02, mode="decentralized", sigma=[1e-3, 1e-3], eps=[1e-3, 1e-3], first_events=84)
    ref = reference_decentralized(d, z[0], n_events=84, scan=1e-6, horizon=0.02)
    assert ref.size == 84
    assert np.all(np.abs(r.first_events[0] - ref) <= event_time_bound(ref))


def test_the_decentralized_rule_keeps_its_lanes_out_of_the_slow_paths_buffer():
    """The decentralised rule's crossings bend within a step; from the false position the fast path left about half
    of its checked steps unconverged, so the slow path's buffer (32 places for 1024 lanes) held lanes back: 1714
    iterations over 5 s took 20488, and a default run of 8192 conditions stopped 1366 at the step limit. From
    `parts.quadratic_start` (the rules without a dwell time) no lane waits: the launch takes the iterations it
    takes with a buffer for every lane (and every status is OK)."""
    from jaxetc.stats import driver

    system = driver.run_system("paper-21b", "decentralized", *[None] * 10)
    its = []
    for frac in (1 / 32, 1.0):  # the default buffer, and one with room for every lane
        kw = dict(samples=1024, radius=25.0, horizon=1.0, seed=3, z0=None, chunk=1024, devices=1, dtype="float64")
        kw.update(first_events=0, max_steps=None, capacity_fraction=frac, histogram=False, cost=False)
        spec, _ = driver.plan_run(system, None, **kw, keep_rows=True, chunk_size=None, store=None)
        res = driver.run_chunk(spec, 0)
        assert np.all(res["rows"]["status"] == 0)
        its.append(res["iterations"])
    assert its[0] <= its[1] + 2, its


def test_no_recompilation_across_designs_of_one_size():
    a = HybridSystem.from_design(design("paper-21a"))
    b = HybridSystem.from_design(design("paper-21b"))
    assert a.taylor == b.taylor
    monte_carlo(a, samples=16, horizon=0.5)
    n = loop.TRACE_COUNT["n"]
    monte_carlo(b, samples=16, horizon=0.7)
    monte_carlo(b.design.with_trigger(eps1=1.0), samples=16, horizon=0.7)
    assert loop.TRACE_COUNT["n"] == n


@pytest.mark.slow
def test_status_per_lane_never_kills_the_batch():
    d = design("paper-21b")
    # the rule (14) is homogeneous: a huge initial condition is renormalised exactly (by a power of two) and
    # has the transmissions of the same direction at unit size; only its cost is beyond float64 (status 4)
    big = np.array([1e308, 1e308, 1e308, 1e308, 0, 0])
    z = np.array([Z0S[0], big, Z0S[1], big * 2.0**-1020], float)
    r = monte_carlo(d, z0=z, horizon=2.0, first_events=1000)
    assert r.status[0] == 0 and r.status[2] == 0 and r.status[3] == 0
    assert STATUS[int(r.status[1])].startswith("cost beyond float64") and np.isinf(r.cost[1])
    np.testing.assert_array_equal(r.first_events[1], r.first_events[3])  # 2^-1020 apart: the same lane, bit for bit
    assert np.isfinite(r.cost[3]) and r.decay_rate[1] == r.decay_rate[3]
    # the decentralised rule has absolute thresholds (not homogeneous): that size overflows, and says so
    z = np.array([Z0S[0], [1e308, 1e308, 1e308, 1e308, 0, 0], Z0S[1]], float)
    r = monte_carlo(d, z0=z, horizon=0.01, mode="decentralized")
    assert r.status[0] == 0 and r.status[2] == 0
    assert STATUS[int(r.status[1])] == "non-finite state"
    r = monte_carlo(d, z0=z[[0, 2]], horizon=2.0, max_steps=5)
    assert all("maximum number of steps" in STATUS[int(s)] for s in r.status)
    # the same with lanes that take new conditions from a queue: the step limit is per condition
    zq = np.vstack([z] * 4)
    r = monte_carlo(d, z0=zq, horizon=0.01, chunk=2, devices=1, mode="decentralized")
    assert r.meta["queue"] > r.meta["chunk"]
    np.testing.assert_array_equal(r.status, [0, 1, 0] * 4)
    r = monte_carlo(d, z0=zq, horizon=0.5, chunk=2, devices=1, max_steps=5, mode="decentralized")
    assert all(STATUS[int(s)] in ("non-finite state", STATUS_STEPS) for s in r.status)
    assert sum(STATUS[int(s)] == STATUS_STEPS for s in r.status) == 8


STATUS_STEPS = STATUS[2]


@pytest.mark.slow
def test_lanes_refilled_from_a_queue_give_the_same_results():
    d = design("paper-21b")
    z = sample_ball(40, 6, 25.0, seed=11)
    a = monte_carlo(d, z0=z, horizon=4.0, chunk=3, devices=1, first_events=30)  # 3 lanes, a queue of 40
    b = monte_carlo(d, z0=z, horizon=4.0, chunk=64, devices=1, first_events=30)  # one lane per condition
    assert a.meta["chunk"] == 3 and a.meta["queue"] == 40 and b.meta["chunk"] == b.meta["queue"] >= 40
    np.testing.assert_array_equal(a.n_events, b.n_events)
    np.testing.assert_array_equal(a.status, b.status)
    # the same arithmetic per lane in batches of other widths: localisations within LOC_TOL of the same roots
    # (event_time_bound over the transmissions; an interval within two of them)
    tb = 2 * a.n_events * (LOC_TOL + U * b.t_last) + 1e-300
    for f in ("t_first", "t_last", "iet_min", "iet_max"):
        np.testing.assert_array_less(np.abs(getattr(a, f) - getattr(b, f)), tb)
    for i in range(40):
        n = min(30, int(a.n_events[i]))
        ev = b.first_events[i, :n]
        np.testing.assert_array_less(np.abs(a.first_events[i, :n] - ev), event_time_bound(ev) + 1e-300)


def test_statistics_definitions():
    d = design("paper-21b")
    r = monte_carlo(d, samples=20, horizon=2.0, seed=1, first_events=1000, histogram=True)
    assert np.all(r.n_events < 1000)
    iets, means = [], []
    for i in range(20):
        ev = r.first_events[i, : r.n_events[i]]
        assert r.t_first[i] == ev[0]
        iets.append(np.diff(ev))
        means.append(np.diff(ev).mean())
    pooled = np.concatenate(iets)
    # sums of positive intervals in other orders (the kernel's running sums, numpy's pairwise ones), and each
    # interval formed from two times (2 u t_last relative to the shortest)
    rel = sum_bound(pooled.size) + 4 * U * 2.0 / pooled.min()
    assert r.tau_avg == pytest.approx(pooled.mean(), rel=rel)
    assert r.tau_avg_per_ic == pytest.approx(np.mean(means), rel=rel)
    assert r.tau_min == pytest.approx(pooled.min(), rel=4 * U * 2.0 / pooled.min())
    assert r.hist.sum() == pooled.size
    lo, hi = r.tau_avg_ci
    assert lo < r.tau_avg < hi


def test_sample_ball_is_uniform_and_reproducible():
    z = sample_ball(20000, 6, 25.0, seed=7)
    r = np.linalg.norm(z, axis=1)
    assert r.max() <= 25.0
    # P(|z| <= r) = (r/25)^6 in the 6-ball: the fraction inside the median radius is binomial (20000, 1/2),
    # within 5 of its standard deviations (a false alarm once in 1.7 million seeds)
    assert np.mean(r <= 25.0 * 0.5 ** (1 / 6)) == pytest.approx(0.5, abs=5 * math.sqrt(0.25 / 20000))
    np.testing.assert_array_equal(z[5000:6000], sample_ball(1000, 6, 25.0, seed=7, start=5000))
    assert not np.array_equal(z[:10], sample_ball(10, 6, 25.0, seed=8))


def run_cli(args, cwd):
    return subprocess.run([sys.executable, "-m", "jaxetc", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow
def test_cli_simulate_and_evaluate(tmp_path):
    r = run_cli(
        ["simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--json", "--plot", str(tmp_path / "f.png")], tmp_path
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["status"] == "ok" and len(d["event_times"]) == len(d["inter_event_times"]) + 1
    assert (tmp_path / "f.png").stat().st_size > 10_000
    r = run_cli(
        ["evaluate", "paper-21b", "--samples", "50", "--horizon", "2", "--json", "--out", str(tmp_path / "ev")],
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for k in (
        "samples",
        "horizon",
        "tau_min",
        "tau_avg",
        "tau_avg_ci",
        "events_per_ic",
        "wall_s",
        "status_counts",
        "quantiles",
    ):
        assert k in s
    assert s["samples"] == 50
    lines = (tmp_path / "ev" / "per_ic.csv").read_text().splitlines()
    assert len(lines) == 51
    assert (tmp_path / "ev" / "histogram.png").stat().st_size > 10_000
    # an existing output directory is not overwritten silently
    r = run_cli(["evaluate", "paper-21b", "--samples", "5", "--horizon", "1", "--out", str(tmp_path / "ev")], tmp_path)
    assert r.returncode != 0 and "--force" in r.stderr


@pytest.mark.parametrize(
    "args,match",
    [
        (["simulate", "paper-21b", "--z0", "1,2,3"], "--z0"),
        (["simulate", "paper-21b", "--z0", "1,2,3,4,nan,0"], "finite"),
        (["simulate", "paper-21b", "--z0", "1,2,3,4,5,6", "--horizon", "0"], "--horizon"),
        (["evaluate", "paper-21b", "--samples", "0"], "--samples"),
        (["evaluate", "paper-21b", "--samples", "10", "--radius", "-1"], "--radius"),
        (["evaluate", "paper-21b", "--horizon", "-5"], "--horizon"),
        (["evaluate", "paper-21b", "--mode", "petc"], "--h"),
    ],
)
def test_cli_bad_input(tmp_path, args, match):
    r = run_cli(args, tmp_path)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert match in r.stderr


def test_cli_design_without_trigger_and_not_a_design(tmp_path):
    doc = paper_design("paper-21b")
    del doc["trigger"]
    (tmp_path / "nt.json").write_text(json.dumps(doc))
    (tmp_path / "x.json").write_text(json.dumps({"foo": 1}))
    (tmp_path / "bad.json").write_text("[1, 2")
    # a field given twice (json keeps the last silently): refused, which of the two was meant is not known
    text = json.dumps(paper_design("paper-21b"))
    (tmp_path / "dup.json").write_text(text.replace('"trigger": {', '"trigger": {"T": 1.0, ', 1))
    assert text.count('"trigger": {') == 1 and '"T": ' in text.split('"trigger": {')[1].split("}")[0]
    for f, match in (
        ("nt.json", "trigger"),
        ("x.json", "not a design"),
        ("bad.json", "not valid JSON"),
        ("dup.json", "gives the key 'T' twice in one object"),
    ):
        r = run_cli(["evaluate", str(tmp_path / f), "--samples", "5"], tmp_path)
        assert r.returncode != 0 and "Traceback" not in r.stderr and match in r.stderr, r.stderr


def test_simulator_does_not_import_cvxpy():
    code = (
        "import jaxetc, jaxetc.sim.loop, jaxetc.stats.driver, sys; jaxetc.simulate; jaxetc.monte_carlo('paper-21b', "
        "samples=4, horizon=0.1); print('cvxpy' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr


def _hump_design(w, dc, gamma=2.0, a=3.0, T=0.01):
    # an oscillator with an offset output: y = a + cos(w s), e_y = 1 - cos(w s), e_u = 0 (zero controller),
    # so phi >= 0 iff cos(w s) <= c* = -1 + dc: a smooth excursion above 0 around s = pi / w that lasts
    # 2 sqrt(2 dc) / w, far less than a step for dc = 1e-8; the first crossing is at
    # s = (pi - 2 asin(sqrt(dc / 2))) / w
    eps1 = (gamma * (2 - dc) / (a - 1 + dc)) ** 2
    doc = {
        "plant": {"A": [[0, w, 0], [-w, 0, 0], [0, 0, 0]], "B": [[0.0], [0.0], [1.0]], "C": [[1.0, 0.0, 1.0]]},
        "controller": {"A": [[0.0] * 3] * 3, "B": [[0.0]] * 3, "C": [[0.0] * 3]},
        "trigger": {"gamma": gamma, "eps1": eps1, "T": T},
    }
    z0 = [1.0, 0.0, a, 0.0, 0.0, 0.0, 0.0, 0.0]
    return doc, z0, (np.pi - 2 * np.arcsin(np.sqrt(dc / 2))) / w


@pytest.mark.parametrize("w", [1.0, 1.37, 0.83])
@pytest.mark.parametrize("dc", [1e-6, 1e-8])
def test_short_excursion_inside_a_step_is_found(w, dc):
    doc, z0, s_e = _hump_design(w, dc)
    sysm = HybridSystem.from_design(doc)
    assert 2 * np.sqrt(2 * dc) / w < sysm.h  # the excursion is shorter than a step
    r = simulate(doc, z0, horizon=s_e + 0.05)
    assert r.n_events >= 1 and r.unresolved_scans == 0
    # near a tangency float64 limits the root: phi's rounding (its degree + 1 terms of nz-term forms, each within
    # u of |Q| |z|^2) over phi's slope at the crossing, from the exact flow (expm); and the convergence tolerance
    import scipy.linalg

    from jaxetc.model import closed_loop

    d = jaxetc.load_design(doc)
    F = closed_loop(d.plant, d.controller).flow_matrix
    Q = sysm.params["Q"][0]
    z = scipy.linalg.expm(F * s_e) @ np.asarray(z0, float)
    slope = abs(z @ (F.T @ Q + Q @ F) @ z)
    bound = LOC_TOL + 2 * (sysm.degree + 1) * sysm.nz * U * np.linalg.norm(Q, 2) * (z @ z) / slope
    assert abs(r.event_times[0] - s_e) <= bound


def test_trigger_polynomial_matches_the_exact_flow():
    import scipy.linalg

    from jaxetc.model import closed_loop

    d = design("paper-21b")
    sysm = HybridSystem.from_design(d)
    F = closed_loop(d.plant, d.controller).flow_matrix
    Q = sysm.params["Q"][0]
    deg, nz = sysm.degree, sysm.nz
    iu, ju = np.triu_indices(nz)
    Wsym = sysm.params["WB"][: deg + 1]
    rng = np.random.default_rng(0)
    for _ in range(5):
        z = rng.normal(size=nz)
        P = Wsym @ (z[iu] * z[ju])
        scale = np.linalg.norm(Q, 2) * (z @ z)
        for sg in (0.0, 0.1, 0.37, 0.8, 1.0):
            zs = scipy.linalg.expm(F * sg * sysm.h) @ z
            exact = zs @ Q @ zs
            poly = np.polynomial.polynomial.polyval(sg, P)
            # the series' tail bound, and the rounding of both sides (degree + 1 terms of nz-term forms)
            assert abs(poly - exact) <= 2 * (deg + 1) * nz * U * scale + sysm.params["tail"][0] * (z @ z)
    # jaxetc/sim/system.py keeps the tail below 1e-15 of the largest coefficient's norm; the m-th coefficient of
    # z(s h)' Q z(s h) is sum over i + j = m of (F^i)' Q F^j h^m / (i! j!) (formed here afresh)
    Fh = [np.linalg.matrix_power(F * sysm.h, i) for i in range(deg + 1)]
    W = [
        sum(Fh[i].T @ Q @ Fh[m - i] / (math.factorial(i) * math.factorial(m - i)) for i in range(m + 1))
        for m in range(deg + 1)
    ]
    size = max(np.linalg.norm(Wm, 2) for Wm in W)
    assert sysm.params["tail"][0] <= 1e-15 * size * (1 + 2 * (deg + 1) * nz * U)


def test_bernstein_and_shift_matrices():
    from numpy.polynomial import polynomial as Pn

    rng = np.random.default_rng(1)
    n = 12
    B = tables.bernstein_matrix(n)
    for _ in range(5):
        p = rng.normal(size=n + 1)
        b = B @ p
        # independent: sum_j b_j C(n, j) s^j (1 - s)^(n - j) expanded with numpy gives back p
        back = sum(
            b[j] * math.comb(n, j) * Pn.polymul(Pn.polypow([0, 1], j), Pn.polypow([1, -1], n - j)) for j in range(n + 1)
        )
        # the expansion's terms: C(n, j) s^j (1 - s)^(n - j) has coefficients summing to at most C(n, j) 2^(n - j)
        # in size, each formed and summed in at most n + 1 roundings (twice: a factor 2)
        size = sum(abs(b[j]) * math.comb(n, j) * 2 ** (n - j) for j in range(n + 1))
        np.testing.assert_array_less(np.abs(back - p), 2 * (n + 1) * U * size)
        s = np.linspace(0, 1, 2001)
        v = Pn.polyval(s, p)
        # Horner's rounding on [0, 1] (within 2 n u of the sum of |p|), and the same for forming b = B p
        tol = 4 * (n + 1) * U * np.abs(p).sum()
        assert b.min() - tol <= v.min() and v.max() <= b.max() + tol
        assert b[0] == p[0] and abs(b[-1] - p.sum()) <= tol  # B's first row is e_0; its last sums p
        a, w = 0.3125, 0.0625
        q = tables.shift_matrix(n, a, w) @ p
        # q's coefficients are within (n + 1) u of sums bounded by sum |p| (a + w <= 1), and both sides evaluated
        np.testing.assert_array_less(
            np.abs(Pn.polyval(s, q) - Pn.polyval(a + w * s, p)), 8 * (n + 1) * U * np.abs(p).sum()
        )


def test_taylor_shift_against_exact_rationals():
    """`parts.taylor_shift` (the kernel's check of a piece from the end of the dwell time on, `env_body`): the
    coefficients of p(alpha + x) against the composition in exact rationals; each within the synthetic division's
    bound, 2 D eps sum_k C(k, j) |c_k| alpha^(k - j) (D rounded multiply-adds on the way); alpha = 0 exact."""
    from fractions import Fraction

    import jax.numpy as jnp

    from jaxetc.sim import jaxconf, parts

    jaxconf.configure()
    rng = np.random.default_rng(3)
    deg, M = 12, 6
    P = rng.normal(size=(2, deg + 1, M)) * 10.0 ** rng.integers(-3, 4, size=(2, deg + 1, M))
    alpha = np.array([0.0, 1e-9, 0.05, 0.3, 0.7, 1.0])
    out = np.asarray(parts.taylor_shift(jnp.asarray(P), jnp.asarray(alpha)))
    eps = np.finfo(float).eps
    for q in range(2):
        for n in range(M):
            a = Fraction(float(alpha[n]))
            c = [Fraction(float(x)) for x in P[q, :, n]]
            for j in range(deg + 1):
                exact = sum(math.comb(k, j) * c[k] * a ** (k - j) for k in range(j, deg + 1))
                size = sum(math.comb(k, j) * abs(float(c[k])) * float(alpha[n]) ** (k - j) for k in range(j, deg + 1))
                assert abs(float(Fraction(float(out[q, j, n])) - exact)) <= 2 * deg * eps * size
    assert np.array_equal(out[..., 0], P[..., 0])


@pytest.mark.slow  # 41 s; the default run re-exports a damaged cache entry and reuses it (tests/test_stores.py)
def test_exported_kernel_is_kept_and_reused_with_the_same_results(tmp_path):
    """`sim.run.exported`: the first process keeps the step and the finish as exported modules in the cache
    folder; a second process deserialises them (no tracing) and gives bit-identical figures; a corrupted
    file is exported again, not trusted; JAXETC_NO_EXPORT=1 traces as before, with the same figures."""
    import os
    import subprocess
    import sys

    code = (
        "import sys, numpy as np, jaxetc; r = jaxetc.monte_carlo('paper-21b', samples=64, horizon=1.0, seed=2, "
        "first_events=5); np.savez(sys.argv[1], n=r.n_events, fe=r.first_events, cost=r.cost, dec=r.decay_rate)"
    )
    env = {**os.environ, "JAXETC_CACHE_DIR": str(tmp_path / "cache")}

    def run(name, **extra):
        r = subprocess.run(
            [sys.executable, "-c", code, str(tmp_path / name)],
            capture_output=True,
            text=True,
            env={**env, **extra},
            timeout=600,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        return np.load(tmp_path / f"{name}.npz")

    first = run("first")
    files = sorted((tmp_path / "cache" / "export").glob("*.bin"))
    assert {f.name.split("-")[0] for f in files} == {"step", "finish"}
    stamps = {f: f.stat().st_mtime_ns for f in files}
    again = run("again")
    assert {f: f.stat().st_mtime_ns for f in files} == stamps  # read, not written again
    for f in files:
        f.write_bytes(b"not an exported module")
    broken = run("broken")
    assert all(f.read_bytes() != b"not an exported module" for f in files)  # exported again
    plain = run("plain", JAXETC_NO_EXPORT="1")
    for other in (again, broken, plain):
        for k in first.files:
            np.testing.assert_array_equal(first[k], other[k])


@pytest.mark.slow  # 68 s; the default run's queue tests refill lanes, this one with thousands of slow-path waits
def test_a_queue_with_many_slow_path_waits_cuts_no_condition():
    """The decentralised rule sends many lanes to the slow path's buffer at once; lanes that wait for it
    make no progress. Those waits once counted against the loop's bound over the queue, and conditions of a
    large batch ended with "maximum number of steps" (and the open-loop flow to H as their cost: 1e37) where
    each alone was fine. Now a batch gives every condition what a small batch gives it."""
    from jaxetc.stats.sampling import sample_ball

    Z = sample_ball(500, 6, 25.0, seed=0)
    big = monte_carlo("paper-19", mode="decentralized", z0=Z, horizon=20.0, chunk=256, devices=1)  # 2 rounds
    small = monte_carlo("paper-19", mode="decentralized", z0=Z, horizon=20.0, chunk=4, devices=1)
    np.testing.assert_array_equal(small.status, 0)
    np.testing.assert_array_equal(big.status, small.status)
    np.testing.assert_array_equal(big.n_events, small.n_events)
    # other batch widths: each run's costs within the contract of the reference (COST_RTOL; the lanes may end
    # their localisations on other iterates), and the mean of 500 positive costs summed in another grouping
    assert big.summary("cost")["mean"] == pytest.approx(
        small.summary("cost")["mean"], rel=2 * COST_RTOL + sum_bound(500)
    )
