"""A disturbance and measurement noise (issue 20: jaxetc/environment.py, the kernel's `env_body`)."""

import math

import numpy as np
import pytest

import jaxetc
from jaxetc import channel, monte_carlo, simulate
from jaxetc import environment as env
from jaxetc.errors import InputError

from .helpers import LOC_CONTRACT, U, cli, dwell_bound, event_time_bound, refused, sum_bound
from .reference_env import reference_continuous_cost, reference_env_events, reference_env_sampled

Z0 = np.array([3.0, 1.0, -2.0, 5.0, 0.5, -1.0])
H = 1.0


def design():
    """The paper's loop with a trigger that often waits past its dwell time (the paper's designs fire at T)."""
    return jaxetc.load_design("paper-19").with_trigger(T=0.005, gamma=10.0, eps1=1.0)


def _held(spec, stream, seed=0, gid=0, nd=1):
    """`j -> values` of a signal's held term, from the documented draws (`environment.held_value`)."""
    t = env.parse_signal(spec).held
    sk = env.stream_key(channel.condition_key(seed, gid), stream)
    return (lambda j: np.array([env.held_value(t, sk, j, i, nd) for i in range(nd)])), t.get("hold")


@pytest.mark.parametrize(
    "w, v, sine",
    [
        ("gauss:std=2:hold=0.01", "gauss:std=0.05:hold=0.007", None),  # the default run's check of a signal
        pytest.param(
            "uniform:std=2:hold=0.013+sine:amp=3:freq=5:phase=0.3", None, (3.0, 5.0, 0.3), marks=pytest.mark.slow
        ),
    ],
)
def test_events_agree_with_an_independent_reference(w, v, sine):
    """Held disturbance and noise, and a sine, against the loop written afresh in its own coordinates (exact expm,
    scan and brentq): every transmission time within the bound of two runs that localise to 1e-12 s each."""
    d = design()
    r = simulate(d, Z0, horizon=H, disturbance=w, noise=v, seed=0)
    w_of, hw = _held(w, env.STREAM_W)
    kw = {}
    if v is not None:
        v_of, hv = _held(v, env.STREAM_V)
        kw = dict(v_of=v_of, hold_v=hv)
    ref = reference_env_events(d, Z0, d.plant.B, w_of, hw, n_events=r.event_times.size + 1, horizon=H, sine=sine, **kw)
    assert r.status == "ok"
    assert ref.size == r.event_times.size > 40
    assert np.all(np.abs(ref - r.event_times) <= event_time_bound(ref))
    # a discriminating case: many transmissions wait past the dwell time, and the signals move them
    iet = np.diff(r.event_times)
    assert np.mean(iet > d.T + dwell_bound(r.event_times[1:], d.T)) > 0.1
    nominal = simulate(d, Z0, horizon=H).event_times
    assert nominal.size != r.event_times.size or np.any(np.abs(nominal - r.event_times) > 2 * event_time_bound(ref))


@pytest.mark.slow
def test_l2_of_a_held_disturbance_is_its_closed_form():
    """`l2_w = sum_j w_j^2 |[j h, (j + 1) h] within [0, H]|`, the draws of condition i; and the L2 gain is the
    ratio it is defined as."""
    d = design()
    spec = "gauss:std=0.5:hold=0.03"
    r = monte_carlo(d, samples=6, radius=5.0, horizon=H, disturbance=spec, seed=3)
    for i in range(6):
        w_of, hold = _held(spec, env.STREAM_W, seed=3, gid=i)
        n = math.ceil(H / hold)
        want = sum(float(w_of(j)[0] ** 2) * (min((j + 1) * hold, H) - j * hold) for j in range(n))
        got = r.rows["l2_w"][i]
        # sums of positive pieces (the kernel's: at most steps_for's; here n), each a product of two roundings
        assert abs(got - want) <= (sum_bound(r.system.steps_for(H) + n) + 4 * U) * want, (got, want)
    # a quotient and a square root on each side: 2 roundings each
    ratio = np.sqrt(r.rows["l2_x"] / r.rows["l2_w"])
    np.testing.assert_array_less(np.abs(r.rows["l2_gain"] - ratio), 4 * U * ratio)
    assert np.all(r.rows["ultimate_bound"] > 0)


@pytest.mark.slow
@pytest.mark.parametrize(
    "w, v, r_, sine",
    [
        ("gauss:std=2:hold=0.01", "uniform:std=0.05:hold=0.007", 0.5, None),
        ("uniform:std=1:hold=0.02+sine:amp=3:freq=5:phase=0.3", None, 0.0, (3.0, 5.0, 0.3)),
        ("sine:amp=2:freq=1.5", "gauss:std=0.1:hold=0.05", 0.2, (2.0, 1.5, 0.0)),
    ],
)
def test_the_continuous_baseline_under_the_same_signals(w, v, r_, sine):
    """`cost_continuous` under a disturbance and noise: the same controller fed back continuously, driven by each
    condition's own draws, against the loop written afresh (`reference_continuous_cost`: expm per segment, Gauss-Legendre
    quadrature of the cost). The two sum one term per segment, each exact to a few rounding errors of a state carried
    from the last (a stable loop: they add up), so the bound is 64 eps per segment; and the ratio is the one formed."""
    d = design()
    Z = np.array([Z0, [1.0, -2.0, 0.3, 0.0, 0.0, 0.0], [0.0, 4.0, 1.0, -1.0, 2.0, 0.0]])
    r = monte_carlo(d, z0=Z, horizon=H, disturbance=w, noise=v, seed=3, cost_r=r_)
    held_w = env.parse_signal(w).held is not None
    for i in range(Z.shape[0]):
        w_of, hw = _held(w, env.STREAM_W, seed=3, gid=i) if held_w else (None, None)
        kw = {}
        if v is not None:
            v_of, hv = _held(v, env.STREAM_V, seed=3, gid=i)
            kw = dict(v_of=v_of, hold_v=hv)
        ref, segments = reference_continuous_cost(d, d.plant.B, Z[i, :4], w_of, hw, H, R=r_, sine=sine, **kw)
        got = r.rows["cost_continuous"][i]
        assert abs(got - ref) <= 64 * segments * np.finfo(float).eps * ref, (got, ref)
    np.testing.assert_array_equal(r.rows["cost_ratio"], r.rows["cost"] / r.rows["cost_continuous"])
    # the signals move the baseline (it is not the nominal closed form), and it is not the event-triggered cost
    nominal = monte_carlo(d, z0=Z, horizon=H, cost_r=r_)
    assert np.all(r.rows["cost_continuous"] != nominal.rows["cost_continuous"])
    assert np.all(r.rows["cost_continuous"] != r.rows["cost"])


def test_zero_signals_are_the_nominal_kernel():
    """Zero disturbance and zero noise: today's kernel, bit-identical rows, no environment figures."""
    d = jaxetc.load_design("paper-21a")
    a = monte_carlo(d, samples=40, horizon=2.0, seed=1)
    b = monte_carlo(d, samples=40, horizon=2.0, seed=1, disturbance="gauss:std=0:hold=0.01", noise="sine:amp=0:freq=1")
    assert b.system.env is None
    assert set(a.rows) == set(b.rows)
    for k in a.rows:
        np.testing.assert_array_equal(a.rows[k], b.rows[k], err_msg=k)


@pytest.mark.slow
def test_draws_do_not_depend_on_chunks_or_devices():
    """Counter-based keys: a condition's signals, hence its figures, are the same whatever the chunk size, the lanes
    and the device count."""
    d = design()
    kw = dict(
        samples=48,
        radius=5.0,
        horizon=0.5,
        seed=7,
        disturbance="gauss:std=1:hold=0.01",
        noise="uniform:std=0.01:hold=0.02",
    )
    a = monte_carlo(d, **kw)
    b = monte_carlo(d, chunk_size=16, chunk=8, devices=1, **kw)  # (below 8 lanes XLA takes its scalar path)
    for k in ("n_events", "t_last", "iet_min", "l2_x", "l2_w", "cost", "cost_continuous", "ultimate_bound", "status"):
        np.testing.assert_array_equal(a.rows[k], b.rows[k], err_msg=k)
    c = monte_carlo(d, **{**kw, "seed": 8})
    assert not np.array_equal(a.rows["l2_w"], c.rows["l2_w"])


def test_the_continuous_baseline_does_not_depend_on_its_blocks_or_devices():
    """`sim.baseline` runs the conditions in blocks of `BLOCK` over the devices: a condition's baseline is the same
    bits whichever block, companions and device count it has (more conditions than a block, against a few alone)."""
    from jaxetc.environment import parse_environment
    from jaxetc.sim import baseline
    from jaxetc.sim.system import HybridSystem

    sysm = HybridSystem.from_design(
        design(), env=parse_environment("gauss:std=1:hold=0.01", "uniform:std=0.01:hold=0.02", explicit=True)
    )
    n = baseline.BLOCK + 7
    z = jaxetc.sample_ball(n, sysm.nz, 5.0, seed=3)
    q = sysm.queue_rows(z, np.ones(n), np.arange(n), 0)
    every = sysm.cost_continuous(z, 0.5, queue=q, devices=2)
    some = [0, baseline.BLOCK - 1, baseline.BLOCK, n - 1]
    alone = sysm.cost_continuous(z[some], 0.5, queue=q[some], devices=1)
    np.testing.assert_array_equal(every[some], alone)
    np.testing.assert_array_equal(every, sysm.cost_continuous(z, 0.5, queue=q, devices=1))
    assert np.all(np.isfinite(every)) and np.all(every > 0)


def test_the_step_under_a_held_signal_is_its_shortest_hold():
    """A continuously checked rule under a held random signal steps at most the shortest hold (a hair longer: a
    piece ends at each boundary anyway), so its series and polynomial take a lower degree; a given `h`, a sampled
    rule's period, a sine alone and a zero signal (the nominal kernel) keep theirs."""
    from jaxetc.environment import parse_environment
    from jaxetc.sim.system import HybridSystem

    d = jaxetc.load_design("paper-21b")
    nominal = HybridSystem.from_design(d)

    def hsys(w, v=None, **kw):
        return HybridSystem.from_design(d, env=parse_environment(w, v, explicit=True), **kw)

    a = hsys("gauss:std=1:hold=0.01", "uniform:std=0.1:hold=0.007")
    assert a.h == 0.007 * (1.0 + 1e-9) and a.degree < nominal.degree  # the shortest hold and a hair (system.py)
    assert hsys("gauss:std=1:hold=0.01", h=0.02).h == 0.02
    assert hsys("sine:amp=1:freq=2").h == nominal.h
    assert hsys("gauss:std=0:hold=0.01").h == nominal.h
    assert hsys("gauss:std=1:hold=0.001", mode="petc", h=0.005).params["period"] == 0.005


def test_a_boundary_inside_the_dwell_time_takes_no_iteration_of_its_own():
    """Under a held signal a piece ends at every boundary of a held value, but a boundary inside the dwell time,
    where the trigger is not checked, is passed in the iteration that goes on from it (`loop.dwell_boundary`). So
    one condition's iterations are its transmissions, the boundaries outside the dwell times and the second
    boundary of a dwell time that holds two (within the first piece and the last), not its transmissions plus
    every boundary (341 of them here when each boundary took an iteration, against 201 allowed)."""
    from jaxetc.stats import driver

    hold, H = 0.01, 2.0
    system = driver.run_system("paper-21b", *[None] * 8, f"gauss:std=1:hold={hold}", None, None)
    kw = dict(samples=1, radius=25.0, horizon=H, seed=3, z0=None, chunk=None, devices=1, dtype="float64")
    kw.update(first_events=400, max_steps=None, capacity_fraction=1 / 32, histogram=False, cost=False)
    spec, _ = driver.plan_run(system, None, **kw, keep_rows=True, chunk_size=None, store=None)
    res = driver.run_chunk(spec, 0)  # one condition: the launch's iterations are its own
    n = int(res["rows"]["n_events"][0])
    assert 0 < n < 400
    T = float(system.params["T"])
    starts = np.r_[0.0, res["rows"]["first_events"][0][:n]]  # the dwell times start at 0 and at each transmission
    b = np.arange(1, round(H / hold)) * hold  # boundary(j) = (j + 1) hold, as the kernel forms it
    per = ((starts[:, None] < b[None]) & (b[None] <= starts[:, None] + T)).sum(axis=1)
    outside = int(b.size - per.sum())
    assert per.max() >= 1 and n + b.size > n + outside + 100  # the case this is about: most boundaries inside
    assert res["iterations"] <= n + outside + int(np.maximum(per - 1, 0).sum()) + 2
    # where boundaries seldom fall inside a dwell time the first piece would cost more than it saves: it runs for a
    # hold of at most run.PRE_HOLD dwell times, or with a delay (its update always falls inside the dwell time)
    from jaxetc.sim import run as R

    def pre(w, delay=None):
        s = driver.run_system("paper-21b", *[None] * 7, delay, w, None, None)
        return R.make_cfg(s, capacity=16, max_events=0, dtype="float64").env_pre

    assert pre(f"gauss:std=1:hold={hold}") and pre(f"uniform:std=1:hold={1.1 * T}")
    assert not pre(f"gauss:std=1:hold={1.3 * T}") and not pre("step:amp=1:at=0.3")
    assert pre("gauss:std=1:hold=0.05", delay=0.004) and pre("step:amp=1:at=0.3", delay=0.004)


def test_newton_under_a_signal_starts_where_a_bent_crossing_converges():
    """`parts.quadratic_start`: after a boundary of a held value the trigger's polynomial on a piece often falls
    and then rises steeply (`c2` large against `c1`). From the false position Newton first meets a negative slope
    and then halves its error for steps, so the fast path's five steps leave many such crossings unconverged (to
    the slow path, whose buffer then holds lanes back); from the root of the quadratic part they converge. Checked
    on random polynomials of that shape, with small higher terms, against the root NumPy finds."""
    import jax.numpy as jnp

    from jaxetc.sim import parts

    rng = np.random.default_rng(2)
    n, D = 4000, 10
    c = np.zeros((n, D + 1))
    c[:, 0] = -rng.uniform(0.01, 1.0, n)
    c[:, 1] = rng.uniform(-10.0, 1.0, n)
    c[:, 2] = rng.uniform(5.0, 100.0, n)
    for m in range(3, D + 1):  # the series' decay: |c_m| ~ c_2 0.1^(m-2) / m!
        c[:, m] = c[:, 2] * rng.uniform(-1, 1, n) * 0.1 ** (m - 2) / math.factorial(m)
    c = c[c.sum(axis=1) > 0]  # p(0) < 0 <= p(1): a crossing
    roots = []
    for row in c:
        r = np.roots(row[::-1])
        r = r[(np.abs(r.imag) < 1e-12) & (r.real >= 0) & (r.real <= 1)].real
        roots.append(r)
    one = np.array([len(r) == 1 for r in roots])
    c, want = c[one], np.array([r[0] for r in roots if len(r) == 1])
    assert len(c) > 3000
    P = jnp.asarray(c.T[None])  # (1, D + 1, n)
    pa, pb = P[:, 0], jnp.sum(P, axis=1)
    tol = 1e-10  # in units of the step: 1e-12 s on a step of 0.01 s
    got = {}
    for quadratic in (False, True):
        sg, err = parts.fast_roots(P, pa, pb, 1.0, quadratic=quadratic)
        sg, err = np.asarray(sg)[0], np.asarray(err)[0]
        conv = err <= tol
        # where it says it converged it holds the root within its error (plus the root's own conditioning)
        assert np.all(np.abs(sg[conv] - want[conv]) <= err[conv] + 1e-12), quadratic
        got[quadratic] = conv.mean()
    assert got[True] == 1.0
    assert got[False] < 0.9  # the shape this is about: from the false position many do not converge


def test_a_disturbance_dominated_run_keeps_its_lanes_out_of_the_slow_paths_buffer():
    """From conditions of radius 1 under gauss:std=1 held 0.01 s the disturbance dominates, the case where
    crossings bend most; with the fast path converging, no lane waits for the slow path's buffer (1024 lanes, 32
    places), so the launch takes one iteration per hold interval. From the false position it took 207 for 200 over
    2 s (and 3500 for 2000 over 20 s, 1.8 times the time)."""
    from jaxetc.stats import driver

    hold, H, n = 0.01, 2.0, 1024
    system = driver.run_system("paper-21b", *[None] * 8, f"gauss:std=1:hold={hold}", None, None)
    kw = dict(samples=n, radius=1.0, horizon=H, seed=3, z0=None, chunk=n, devices=1, dtype="float64")
    kw.update(first_events=0, max_steps=None, capacity_fraction=1 / 32, histogram=False, cost=False)
    spec, _ = driver.plan_run(system, None, **kw, keep_rows=True, chunk_size=None, store=None)
    res = driver.run_chunk(spec, 0)
    assert res["lanes"] == n and res["capacity"] == 32
    assert res["iterations"] <= round(H / hold) + 1


@pytest.mark.parametrize(
    "spec", ["gauss:std=0.7:hold=0.01", "uniform:std=2:hold=0.05", "step:amp=2:at=0.1", "pulse:amp=1:at=0:width=0.2"]
)
def test_the_hosts_draws_for_many_conditions_are_the_documented_ones(spec):
    """The host's first draws for a whole queue (`channel.condition_key_array`, `environment.held_values_array`, what
    `initial_states` uses) are bit for bit the documented scalar ones (`condition_key`, `stream_key`, `held_value`),
    for seeds past 2^63, conditions past 2^32 and both streams; so are the keys' 16-bit parts."""
    rng = np.random.default_rng(5)
    t = env.parse_signal(spec).held
    for seed in (0, 2**63 + 7):
        gids = np.concatenate([np.arange(40), rng.integers(2**32, 2**40, 40)])
        keys = channel.condition_key_array(seed, gids)
        want = [channel.condition_key(seed, int(g)) for g in gids]
        assert [int(k) for k in keys] == want
        parts_ = [[(k >> (16 * (channel.KEY_PARTS - 1 - q))) & 0xFFFF for q in range(channel.KEY_PARTS)] for k in want]
        assert np.array_equal(channel.condition_keys(seed, gids), np.array(parts_, float))
        for stream in (env.STREAM_W, env.STREAM_V):
            sk = channel.splitmix64_array(keys ^ np.uint64((stream * env._STREAM_MUL) & env._M64))
            assert [int(k) for k in sk] == [env.stream_key(k, stream) for k in want]
            for j, i, nd in ((0, 0, 1), (1, 0, 1), (7, 1, 2)):
                got = env.held_values_array(t, sk, j, i, nd)
                ref = [env.held_value(t, env.stream_key(k, stream), j, i, nd) for k in want]
                assert np.array_equal(got, np.array(ref)), (seed, stream, j, i)


@pytest.mark.slow
def test_kernel_draws_are_the_documented_ones():
    """The kernel's held values after a boundary are `environment.held_value`'s: with a constant input (no feedback
    effect on w), l2_w over two intervals is w_0^2 h + w_1^2 h for the documented draws of both models."""
    d = design()
    for spec in ("gauss:std=1:hold=0.25", "uniform:std=1:hold=0.25"):
        r = monte_carlo(d, samples=3, radius=1.0, horizon=0.5, disturbance=spec, seed=11)
        for i in range(3):
            w_of, h = _held(spec, env.STREAM_W, seed=11, gid=i)
            want = h * (w_of(0)[0] ** 2 + w_of(1)[0] ** 2)
            assert abs(r.rows["l2_w"][i] - want) <= (sum_bound(r.system.steps_for(0.5)) + 4 * U) * want


@pytest.mark.slow
def test_step_and_pulse_and_the_plants_E():
    """Deterministic signals: a step's l2_w is amp^2 (H - at); a pulse's amp^2 width; `E` from the plant document."""
    d = design()
    r = monte_carlo(d, samples=2, radius=1.0, horizon=H, disturbance="step:amp=2:at=0.25")
    rel = sum_bound(r.system.steps_for(H)) + 4 * U  # a sum of positive pieces, each a product of two roundings
    np.testing.assert_allclose(r.rows["l2_w"], 4 * 0.75, rtol=rel)
    r = monte_carlo(d, samples=2, radius=1.0, horizon=H, disturbance="pulse:amp=2:at=0.25:width=0.1")
    np.testing.assert_allclose(r.rows["l2_w"], 4 * 0.1, rtol=rel)
    doc = d.to_dict()
    doc["plant"]["E"] = [[1.0, 0.0], [0.0, 0.5]]
    d2 = jaxetc.load_design(doc)
    assert d2.plant.E.shape == (2, 2)
    r2 = monte_carlo(d2, samples=2, radius=1.0, horizon=H, disturbance="step:amp=2:at=0.25")
    np.testing.assert_allclose(r2.rows["l2_w"], 2 * 4 * 0.75, rtol=rel)  # two components
    assert jaxetc.load_design(d2.to_dict()).plant.E.tolist() == doc["plant"]["E"]


@pytest.mark.slow
def test_the_design_documents_environment():
    d = design()
    doc = d.to_dict()
    doc["environment"] = {"disturbance": "gauss:std=1:hold=0.01"}
    a = monte_carlo(jaxetc.load_design(doc), samples=8, radius=2.0, horizon=0.3)
    b = monte_carlo(d, samples=8, radius=2.0, horizon=0.3, disturbance="gauss:std=1:hold=0.01")
    np.testing.assert_array_equal(a.rows["l2_w"], b.rows["l2_w"])
    np.testing.assert_array_equal(a.rows["n_events"], b.rows["n_events"])
    # a signal given replaces the document's of its kind only
    both = {**doc, "environment": {"disturbance": "gauss:std=1:hold=0.01", "noise": "sine:amp=0.01:freq=3"}}
    m = monte_carlo(jaxetc.load_design(both), samples=8, radius=2.0, horizon=0.3, noise="sine:amp=0.02:freq=3")
    assert m.system.env.to_dict() == {"disturbance": "gauss:hold=0.01:std=1", "noise": "sine:amp=0.02:freq=3"}
    # zero signals given explicitly are the run's, over the document's: the nominal loop
    c = monte_carlo(jaxetc.load_design(doc), samples=8, radius=2.0, horizon=0.3, disturbance="gauss:std=0:hold=0.01")
    n = monte_carlo(d, samples=8, radius=2.0, horizon=0.3)
    assert c.system.env is None and "l2_w" not in c.rows
    np.testing.assert_array_equal(c.rows["t_last"], n.rows["t_last"])
    # a zero disturbance over the document's, its noise kept: the noise alone, neither listed nor simulated (its
    # boundaries would split the pieces), so the figures are the noise alone's, bit for bit
    z = monte_carlo(jaxetc.load_design(both), samples=8, radius=2.0, horizon=0.3, disturbance="gauss:std=0:hold=0.01")
    v = monte_carlo(d, samples=8, radius=2.0, horizon=0.3, noise="sine:amp=0.01:freq=3")
    assert z.system.env.to_dict() == {"noise": "sine:amp=0.01:freq=3"}
    for k in v.rows:
        np.testing.assert_array_equal(z.rows[k], v.rows[k], err_msg=k)


@pytest.mark.slow
def test_other_rules_take_a_disturbance():
    """`compare` under a disturbance: the dynamic rule and the decentralised one run on the same draws (no dwell time
    violated, figures finite, the rows hold the L2 gain and the ultimate bound)."""
    from jaxetc.studies.compare import compare

    d = design()
    res = compare(
        d,
        ["dynamic:lam=1:theta=1", "decentralized"],
        samples=8,
        radius=2.0,
        horizon=0.5,
        disturbance="gauss:std=1:hold=0.01",
    )
    dyn, dec = res.rows
    assert dyn["tau_min"] >= d.T - dwell_bound(0.5, d.T)
    for row in res.rows:
        assert np.isfinite(row["l2_gain"]) and row["l2_gain"] > 0 and np.isfinite(row["ultimate_bound"])
    assert dec["events_per_ic"] > 0


@pytest.mark.parametrize(
    "spec, match",
    [
        ("foo:std=1", "unknown model 'foo'"),
        ("gauss:std=-1:hold=0.01", "std must be >= 0"),
        ("gauss:std=1:hold=0", "hold must be > 0"),
        ("gauss:std=1", "needs hold"),
        ("gauss:std=x:hold=1", "expected a number"),
        ("gauss:std=1:hold=1:bad=2", "no parameter 'bad'"),
        ("gauss:std=1:hold=1+step:amp=1", "at most one held term"),
        ("sine:amp=1:freq", "expected name=value"),
        ("", "expected a signal"),
        ("gauss:std=1:hold=0.01+", "an empty term in 'gauss:std=1:hold=0.01\\+'"),
        ("sine:amp=1:freq=1e12", "sine freq must be at most 1.592e\\+08 Hz"),
        ("gauss:std=1:hold=0.01:lowpass=1e9", "gauss lowpass must be at most"),
    ],
)
def test_bad_specs(spec, match):
    with pytest.raises(InputError, match=match):
        env.parse_signal(spec, "--disturbance")


def test_refusals_on_the_command_line(capsys, tmp_path):
    out = tmp_path / "out"
    refused(
        capsys, "evaluate", "paper-21a", "--disturbance", "gauss:std=-1:hold=0.01", "--out", out, match="std must be"
    )
    refused(capsys, "evaluate", "paper-21a", "--noise", "nope", "--out", out, match="unknown model")
    refused(
        capsys,
        "evaluate",
        "paper-21a",
        "--disturbance",
        "sine:amp=1:freq=1e300",
        "--out",
        out,
        match="freq must be at most",
    )
    # a hold so short that its boundaries alone exceed the step limit: the hold is named, not the horizon or --h
    refused(capsys, "evaluate", "paper-21a", "--noise", "gauss:std=1:hold=1e-9", "--horizon", 1, "--out", out,
            match=r"^jaxetc: error: --noise: a hold of 1e-09 s ends a piece .* \(a longer hold or a shorter horizon\)$")  # fmt: skip
    assert not out.exists()
    with pytest.raises(InputError, match=r"Plant.E: expected 2 rows"):
        jaxetc.Plant([[0, 1], [-2, 3]], [[0], [1]], [[1, 0]], E=[[1.0]])
    doc = jaxetc.load_design("paper-21a").to_dict()
    doc["plant"]["E"] = [[1.0]]
    with pytest.raises(InputError, match=r"plant.*E"):
        jaxetc.load_design(doc)


def test_cli_evaluate_reports_the_environment(capsys):
    rc, text, _ = cli(
        capsys,
        "evaluate",
        "paper-21a",
        "--samples",
        20,
        "--horizon",
        0.5,
        "--quiet",
        "--disturbance",
        "gauss:std=1:hold=0.01",
        "--json",
    )
    assert rc == 0
    import json

    d = json.loads(text)
    assert d["environment"] == {"disturbance": "gauss:hold=0.01:std=1"}
    assert d["l2_gain"]["mean"] > 0 and "no disturbance" in d["guarantee"]["channel"]
    # the text says the gain, the ultimate bound and the count of short intervals (the same run, compiled once)
    rc, text, _ = cli(
        capsys, "evaluate", "paper-21a", "--samples", 20, "--horizon", 0.5, "--quiet", "--disturbance",
        "gauss:std=1:hold=0.01",
    )  # fmt: skip
    gain = f"empirical L2 gain w -> xp = {d['l2_gain']['mean']:.4g} (95% CI"
    short = f"bursts: {d['bursts']['mean']:.4g} inter-transmission times below 0.001 s per condition"
    assert rc == 0 and gain in text and short in text and "ultimate bound" in text
    from jaxetc.cli.sim import _gain

    assert _gain(float("nan")).startswith("n/a (no disturbance energy")  # noise alone: l2_w = 0, no gain


@pytest.mark.slow
def test_the_sampled_trajectory_under_a_disturbance_and_noise(capsys, tmp_path):
    """`simulate --plot/--csv`: the host's reconstruction (exact flow between transmissions and boundaries): the signals
    on the grid are the documented draws of their hold intervals, and after each transmission the error the trigger
    reads is 0 (`y_hat = y + v`, including transmissions at a boundary of the noise, which come after its change)."""
    d = design()
    w, v = "gauss:std=2:hold=0.01", "gauss:std=0.05:hold=0.007"
    r = simulate(d, Z0, horizon=0.3, disturbance=w, noise=v, dt=0.001)
    tr = r.trajectory
    w_of, hw = _held(w, env.STREAM_W)
    v_of, hv = _held(v, env.STREAM_V)
    t = np.asarray(tr["t"])
    grid = tr["transmission"] == 0
    # the hold interval of a grid time: s / h up to its two roundings (a grid point on a boundary belongs to the next)
    np.testing.assert_array_equal(tr["w"][grid, 0], [w_of(int(math.floor(s / hw * (1 + 4 * U))))[0] for s in t[grid]])
    np.testing.assert_array_equal(tr["v"][grid, 0], [v_of(int(math.floor(s / hv * (1 + 4 * U))))[0] for s in t[grid]])
    e_meas = np.asarray(tr["e"]).copy()  # the true e = y_hat - y; the trigger reads y_hat - (y + v)
    e_meas[:, 0] -= np.asarray(tr["v"])[:, 0]
    after = tr["transmission"] == 1
    # a transmission sets y_hat = y + v: e = y_hat - y and e - v, two roundings of numbers of |y| + |v|'s size;
    # and u_hat = Cc xc: e_u = u_hat - Cc xc, a dot product (2 roundings of |Cc| |xc|) and a difference
    size = np.abs(np.asarray(tr["y"])[after]) + np.abs(np.asarray(tr["v"])[after])
    np.testing.assert_array_less(np.abs(e_meas[after, :1]), 4 * U * size + 1e-300)
    Cc = np.abs(np.asarray(d.controller.C))
    size_u = np.abs(np.asarray(tr["xc"])[after]) @ Cc.T
    np.testing.assert_array_less(np.abs(e_meas[after, 1:]), 6 * U * size_u + 1e-300)
    plot, csvp = tmp_path / "t.png", tmp_path / "t.csv"
    rc, text, _ = cli(
        capsys,
        "simulate",
        "paper-21a",
        "--z0",
        ",".join(map(str, Z0)),
        "--horizon",
        0.5,
        "--disturbance",
        "sine:amp=1:freq=3",
        "--noise",
        "uniform:std=0.01:hold=0.01",
        "--plot",
        plot,
        "--csv",
        csvp,
    )
    assert rc == 0 and plot.stat().st_size > 0
    assert "w_0" in csvp.read_text().splitlines()[0] and "v_0" in csvp.read_text().splitlines()[0]


@pytest.mark.slow
def test_the_records_of_a_run_under_a_signal(capsys, tmp_path):
    """What the reports say under a disturbance or noise: compare's JSON names the environment and its CSV has the
    robustness columns (a nominal comparison keeps its columns), simulate --json has the L2 figures, the plot's title
    reads the ratio to the continuous baseline under the same signal, and Tabuada's nominal bound on the intervals is not claimed under noise."""
    import csv
    import json

    out = tmp_path / "cmp"
    w = "gauss:std=1:hold=0.01"
    rc, _, _ = cli(
        capsys, "compare", "paper-21a", "--rules", "rule14", "--samples", 16, "--horizon", 0.5, "--quiet",
        "--disturbance", w, "--out", out,
    )  # fmt: skip
    assert rc == 0
    rec = json.loads((out / "compare.json").read_text())
    assert rec["environment"] == {"disturbance": "gauss:hold=0.01:std=1", "burst_below": 1e-3}
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert float(rows[0]["l2_gain"]) == rec["rows"][0]["l2_gain"] and rows[0]["l2_gain"]  # both repr: exact
    nominal = jaxetc.compare("paper-21a", ["rule14"], samples=4, horizon=0.2)
    assert "environment" not in nominal.to_dict() and "l2_gain" not in nominal.columns

    z0 = ",".join(map(str, Z0))
    rc, text, _ = cli(capsys, "simulate", "paper-21a", "--z0", z0, "--horizon", 0.5, "--disturbance", w, "--json")
    d = json.loads(text)
    r = simulate("paper-21a", Z0, horizon=0.5, disturbance=w)
    assert rc == 0 and d["l2_gain"] == r.robustness["l2_gain"] > 0 and d["ultimate_bound"] > 0
    assert r.cost_ratio > 0 and d["cost_ratio"] == r.cost_ratio  # the baseline under the same signal
    fig = jaxetc.plots.trajectory(simulate("paper-21a", Z0, horizon=0.5, disturbance=w, dt=0.01))
    title = fig._suptitle.get_text()
    assert "nan" not in title and "L2 gain" in title and "x continuous" in title

    rc, text, _ = cli(
        capsys, "simulate", "tabuada2007-sf", "--z0", "1,1,0,0", "--horizon", 0.5, "--noise", "gauss:std=1e-3:hold=0.01",
    )  # fmt: skip
    line = next(s for s in text.splitlines() if "guarantee" in s)
    assert rc == 0 and "not claimed" in line and ">=" not in line
    cost = next(s for s in text.splitlines() if s.strip().startswith("cost"))
    assert "nan" not in cost and "continuous feedback" in cost and "ratio" in cost
    rc, text, _ = cli(capsys, "simulate", "tabuada2007-sf", "--z0", "1,1,0,0", "--horizon", 0.5)
    assert ">=" in next(s for s in text.splitlines() if "guarantee" in s)  # the nominal loop keeps its bound


def test_signals_and_inputs_beyond_float64_are_refused(capsys, tmp_path):
    with pytest.raises(InputError, match="std must be at most 1e\\+100"):
        env.parse_signal("gauss:std=1e308:hold=0.01")
    with pytest.raises(InputError, match="amp must be at most"):
        env.parse_signal("sine:amp=-1e200:freq=1")
    doc = jaxetc.load_design("paper-21b").to_dict()
    doc["plant"]["E"] = [[1e300], [0.0]]
    path = tmp_path / "e.json"
    path.write_text(__import__("json").dumps(doc))
    refused(
        capsys, "evaluate", path, "--samples", 4, "--disturbance", "gauss:std=1:hold=0.01", "--out", tmp_path / "o",
        match="flow matrix has norm 1e\\+300",
    )  # fmt: skip
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.parametrize("mode, period", [("petc", 0.002), ("petc", 0.0035), ("periodic", 0.003)])
def test_sampled_rules_under_a_disturbance_and_noise(mode, period):
    """PETC and periodic sampling under held w and v against the independent reference: the transmissions sit on the
    sampling instants `k period` (the same float64 products), so they agree exactly; the signals move them (PETC skips
    other samples than without them) and the run ends as the sampled kernel's does (the last instant within H)."""
    d = design()
    w, v = "gauss:std=2:hold=0.007", "gauss:std=0.05:hold=0.004"
    r = simulate(d, Z0, horizon=H, mode=mode, h=period, disturbance=w, noise=v, dt=0.01)
    tr = r.trajectory  # the host's reconstruction: a transmission sets y_hat = y + v
    after = tr["transmission"] == 1
    assert after.sum() == r.n_events
    size = np.abs(np.asarray(tr["y"])[after, 0]) + np.abs(np.asarray(tr["v"])[after, 0])  # as the test above
    np.testing.assert_array_less(
        np.abs(np.asarray(tr["e"])[after, 0] - np.asarray(tr["v"])[after, 0]), 4 * U * size + 1e-300
    )
    w_of, hw = _held(w, env.STREAM_W)
    v_of, hv = _held(v, env.STREAM_V)
    ref = reference_env_sampled(
        d, Z0, d.plant.B, w_of, hw, v_of, hv, period=period, always=mode == "periodic", horizon=H
    )
    assert r.status == "ok" and ref.size > 40
    np.testing.assert_array_equal(r.event_times, ref)
    nominal = simulate(d, Z0, horizon=H, mode=mode, h=period)
    if mode == "petc":
        assert nominal.event_times.size != ref.size or np.any(nominal.event_times != ref)
    else:
        np.testing.assert_array_equal(nominal.event_times, ref)  # every sample, with or without signals
    assert r.robustness["l2_w"] > 0 and r.cost_ratio > 0


@pytest.mark.slow
def test_compare_takes_sampled_rules_under_a_signal():
    """compare's rules, the sampled ones included, on the same draws of a disturbance."""
    res = jaxetc.compare(
        "paper-21a", ["rule14", "periodic", "petc:h=0.01"], samples=16, horizon=0.5, disturbance="gauss:std=1:hold=0.01"
    )
    assert [r["rule"] for r in res.rows] == ["rule14", "periodic", "petc:h=0.01"]
    assert all(r["l2_gain"] > 0 for r in res.rows)
    per = res.rows[1]
    # the periodic rule's times are k T (one rounding each, jaxetc/sim/loop.py), their differences one more; the
    # mean of 16 * 0.5 / T intervals adds its sum's rounding
    tol = 4 * U * 0.5
    assert abs(per["tau_min"] - per["T"]) <= tol
    assert abs(per["tau_avg"] - per["T"]) <= tol + sum_bound(16 * 0.5 / per["T"]) * per["T"]


@pytest.mark.slow
def test_bursts_count_the_short_intervals(capsys):
    """`bursts`: per condition, the inter-transmission times below `burst_below`, against the count from the kept
    transmission times; Tabuada's rule without a dwell time under noise has them (Borgers and Heemels), rule (14)'s
    dwell time keeps them at 0 below T; the option is refused without a signal, and a bad value on the command line."""
    noise = "gauss:std=1e-2:hold=0.01"
    m = monte_carlo("tabuada2007-sf", samples=16, horizon=10, noise=noise, first_events=4000, burst_below=0.01)
    n, ev = m.rows["n_events"], m.rows["first_events"]
    assert n.max() < 4000
    counts = [int(np.sum(np.diff(ev[i, : n[i]]) < 0.01)) for i in range(n.size)]
    assert counts == m.rows["bursts"].tolist() and min(counts) > 0
    d = design()
    below = d.T - dwell_bound(0.5, d.T)  # below T by the rounding of an interval that the dwell time ends
    r = monte_carlo(d, samples=8, horizon=0.5, noise=noise, burst_below=below)
    assert r.rows["bursts"].tolist() == [0] * 8 and r.tau_min >= below
    with pytest.raises(InputError, match="burst_below: the count"):
        monte_carlo(d, samples=4, horizon=0.5, burst_below=0.01)
    # a system's own threshold survives the rebuild that other arguments (here the cost's weight) make
    import dataclasses

    s = dataclasses.replace(r.system, burst_below=1.0)
    again = monte_carlo(s, samples=4, horizon=0.5, cost_q=2.0)
    assert again.system.burst_below == 1.0 and again.rows["bursts"].tolist() == (again.rows["n_events"] - 1).tolist()
    z0 = ",".join(map(str, Z0))
    refused(capsys, "simulate", "paper-21a", "--z0", z0, "--burst-below", "0.01", match="--burst-below: the count")
    refused(capsys, "simulate", "paper-21a", "--z0", z0, "--burst-below", "-1", match="--burst-below")
    rc, text, _ = cli(capsys, "simulate", "paper-21a", "--z0", z0, "--noise", noise, "--burst-below", "0.5", "--json")
    d = __import__("json").loads(text)
    assert rc == 0 and d["burst_below"] == 0.5 and d["bursts"] == int(np.sum(np.diff(d["event_times"]) < 0.5))


@pytest.mark.slow
@pytest.mark.parametrize(
    "mode, period, d", [("rule14", None, 0.002), ("rule14", None, 0.0045), ("petc", 0.0035, 0.001)]
)
def test_a_delay_under_a_disturbance_and_noise(mode, period, d):
    """A constant delay together with held w and v: the held values take the values sampled at t_k (y + v, Cc xc) at
    t_k + d. Transmission times against the independent references (within the bound of two localisations; exactly
    for PETC's sampling instants); with a signal of 1e-16 the cost and decay rate are those of the nominal delay
    kernel (its own tables, sim.tables.delay_tables) within the rounding of their sums over the pieces."""
    dsg = design()
    w, v = ("gauss:std=2:hold=0.01", "gauss:std=0.05:hold=0.007") if period is None else (
        "gauss:std=2:hold=0.007", "gauss:std=0.05:hold=0.004")  # fmt: skip
    r = simulate(dsg, Z0, horizon=H, mode=mode, h=period, disturbance=w, noise=v, delay=d)
    w_of, hw = _held(w, env.STREAM_W)
    v_of, hv = _held(v, env.STREAM_V)
    assert r.status == "ok" and r.event_times.size > 40
    if period is None:
        ref = reference_env_events(
            dsg, Z0, dsg.plant.B, w_of, hw, v_of=v_of, hold_v=hv, n_events=r.event_times.size + 1, horizon=H, delay=d
        )
        assert ref.size == r.event_times.size
        assert np.all(np.abs(ref - r.event_times) <= event_time_bound(ref))
        undelayed = simulate(dsg, Z0, horizon=H, disturbance=w, noise=v).event_times
        assert undelayed.size != ref.size or np.any(np.abs(undelayed - ref) > 2 * event_time_bound(ref))
    else:
        ref = reference_env_sampled(dsg, Z0, dsg.plant.B, w_of, hw, v_of, hv, period=period, horizon=H, delay=d)
        np.testing.assert_array_equal(r.event_times, ref)
    a = simulate(dsg, Z0, horizon=H, mode=mode, h=period, delay=d)
    b = simulate(dsg, Z0, horizon=H, mode=mode, h=period, delay=d, disturbance="gauss:std=1e-16:hold=0.007")
    assert a.n_events == b.n_events and np.all(np.abs(a.event_times - b.event_times) <= event_time_bound(a.event_times))
    # sums over the pieces, each within 8 roundings (a piece's polynomial, its sum), over the two runs (16 u a
    # piece) and at most 2 pieces a transmission; the signal's own effect is ~1e-17
    eps = 2 * 16 * a.n_events * U
    assert b.cost == pytest.approx(a.cost, rel=eps) and b.decay_rate == pytest.approx(a.decay_rate, rel=eps)


def _slack_at_transmissions(d, tr, delayed, noise):
    """Rule (14)'s `phi = gamma^2 |e|^2 - eps1 |y|^2` as the trigger reads it (`y + v`, `y_hat - (y + v)`) just
    before each transmission of a sampled trajectory, from its columns alone: with a delay nothing changes at a
    transmission (its row); without, the held values before it are those of the grid row before (`y_hat = y + e_y`,
    `u_hat`, constant between transmissions). Returns the times, phi, `|z|^2` as the trigger reads it, whether the
    transmission waited past T and whether it is at a boundary of the hold of `noise` (where phi may jump above 0)."""
    from jaxetc.model import closed_loop

    cl = closed_loop(d.plant, d.controller)
    t = np.asarray(tr["t"])
    ev = np.flatnonzero(tr["transmission"] == 1)
    x = np.concatenate([tr["xp"], tr["xc"]], axis=1)
    y, v, uh, e = (np.asarray(tr[k], float) for k in ("y", "v", "uhat", "e"))
    ny = v.shape[1]
    ym = x @ cl.Cbar.T
    ym[:, :ny] += v
    if delayed:
        em = e[ev].copy()
    else:  # the error before the reset: the held values of the row before against the state at the transmission
        prev = ev - 1
        em = np.concatenate([(y + e[:, :ny])[prev] - y[ev], uh[prev] - uh[ev]], axis=1)
    em[:, :ny] -= v[ev]
    phi = d.gamma**2 * np.sum(em**2, 1) - d.eps1 * np.sum(ym[ev] ** 2, 1)
    size = np.sum(x[ev] ** 2, 1) + np.sum(em**2, 1) + np.sum(v[ev] ** 2, 1)
    te = t[ev]
    wait = np.diff(np.concatenate([[0.0], te])) > d.T + dwell_bound(te, d.T)
    hold = env.parse_signal(noise).held.get("hold")
    # a boundary is (j + 1) hold, one rounding (jaxetc/sim/parts.held_boundary), and the quotient one more
    on_b = np.abs(te / hold - np.round(te / hold)) <= 4 * U * np.abs(te / hold)
    return te, phi, size, wait, on_b


@pytest.mark.slow
@pytest.mark.parametrize("kind, delay", [("rule14", 0.002), ("dynamic", None), ("dynamic", 0.003)])
def test_the_sampled_trajectory_of_a_delay_and_a_dynamic_rule_under_signals(kind, delay):
    """`simulate --dt` with a delay or a dynamic rule under held w and v (the host walks the transmissions, the
    boundaries and the delayed updates in time order; `eta` over the same breakpoints). Checked from the trajectory's
    columns, against the kernel's transmission times: the rule is on its threshold at every transmission that waited
    past T (rule (14): phi = 0; the dynamic rule: theta phi = eta), at or above it on a boundary of the noise; `eta
    >= 0`; with a delay the held `y_hat` is the value sampled at t_k (y + v there) from t_k + d to the next update.
    Bound: the kernel localises to 1e-10 s (the contract), which moves phi by at most 1e-10 |phi'|, |phi'| <=
    2 |Q| |z| |z'| with |z'| <= (|F| |z| + |E w|), and the host's exact flow adds its rounding (64 eps |Q| |z|^2)."""
    d = design() if kind == "rule14" else design().for_rule("dynamic", {"lam": 5.0, "theta": 0.5})
    w, v = "gauss:std=2:hold=0.01", "gauss:std=0.05:hold=0.007"
    r = simulate(d, Z0, horizon=0.3, disturbance=w, noise=v, delay=delay, dt=0.001)
    tr = r.trajectory
    np.testing.assert_array_equal(np.asarray(tr["t"])[tr["transmission"] == 1], r.event_times)
    te, phi, size, wait, on_b = _slack_at_transmissions(d, tr, delay is not None, v)
    assert wait.sum() >= 8 and r.n_events > 20
    from jaxetc.model import closed_loop

    cl = closed_loop(d.plant, d.controller)
    qn = max(d.gamma**2, d.eps1 * np.linalg.norm(cl.Cbar, 2) ** 2)
    wmax = np.max(np.abs(tr["w"])) * np.linalg.norm(d.plant.B, 2)  # E = B in these signals (the plant's default)
    fn = np.linalg.norm(cl.flow_matrix, 2)
    tol = LOC_CONTRACT * 2 * qn * np.sqrt(size) * (fn * np.sqrt(size) + wmax) + 64 * np.finfo(float).eps * qn * size
    level = phi
    if kind == "dynamic":
        eta = np.asarray(tr["eta"])[:, 0]
        assert np.all(eta >= 0)
        eta_ev = eta[tr["transmission"] == 1]
        level = 0.5 * phi - eta_ev  # psi = theta phi - eta
        tol = 0.5 * tol + 64 * np.finfo(float).eps * np.abs(eta_ev)
    off = wait & ~on_b
    assert off.sum() >= 5
    assert np.all(np.abs(level[off]) <= tol[off])
    assert np.all(level[wait & on_b] >= -tol[wait & on_b])
    if delay is not None:  # y_hat between t_k + d and the next update: the value sampled at t_k
        t = np.asarray(tr["t"])
        yhat = np.asarray(tr["y"]) + np.asarray(tr["e"])[:, :1]
        sampled = (np.asarray(tr["y"]) + np.asarray(tr["v"]))[tr["transmission"] == 1]
        k = np.searchsorted(te + delay, t, side="right") - 1  # the last update at or before each row
        edge = 4 * U * np.abs(t)  # rows off the update instants t_k + d by more than their rounding
        inside = (k >= 0) & (t > te[np.maximum(k, 0)] + delay + edge)
        inside &= (k + 1 >= te.size) | (t < np.append(te, np.inf)[k + 1] + delay - edge)
        scale = np.max(np.abs(np.concatenate([tr["xp"], tr["xc"], tr["e"]], axis=1)))
        np.testing.assert_allclose(
            yhat[inside, 0], sampled[k[inside], 0], rtol=0, atol=64 * np.finfo(float).eps * scale * te.size
        )


def test_the_figures_integrals_keep_the_rows_that_count():
    """Under a signal the kernel integrates the cost, `|xp|^2` and `|w|^2` over a piece with the rows of their
    polynomials that count in float64 (`tables.significant_rows`): a held w's `|w|^2` is constant over a piece (one
    row), an oscillator's is not. The rows dropped sum to at most eps / 8 of the first, so on random plant states and
    piece lengths the cost's integral from the kept rows is the full one's within eps / 8 |c_0|_1 max|ww| (the dropped
    terms) and the rounding of the two sums (one rounding per term and per addition: 2 (D1 + 1) u of the terms' sizes)."""
    from jaxetc.sim import tables
    from jaxetc.stats import driver

    np.testing.assert_array_equal(tables.significant_rows(np.array([[1.0, 2.0], [0.0, 0.0]])), [[1.0, 2.0]])
    rows = np.array([[1.0], [1e-10], [1e-17], [1e-30]])  # the tail from the third row, 1e-17, is below eps / 8
    assert tables.significant_rows(rows).shape == (2, 1)
    assert tables.significant_rows(np.zeros((3, 2))).shape == (1, 2)
    eps = np.finfo(float).eps
    held = driver.run_system(design(), *[None] * 8, "gauss:std=1:hold=0.01", None, None).params
    sine = driver.run_system(design(), *[None] * 8, "sine:amp=1:freq=2", None, None).params
    assert held["l2w_rows"].shape[0] == 1
    assert sine["l2w_rows"].shape[0] > 1
    rng = np.random.default_rng(0)
    for p in (held, sine):
        f, k = p["cost_rows"], p["cost_rows_env"]
        assert 1 <= k.shape[0] <= f.shape[0] and np.array_equal(k, f[: k.shape[0]])
        assert np.abs(f[k.shape[0] :]).sum() <= eps / 8 * np.abs(f[0]).sum()
        nw = int(round((np.sqrt(8 * f.shape[1] + 1) - 1) / 2))  # f has nw (nw + 1) / 2 columns
        iu, ju = np.triu_indices(nw)
        for _ in range(50):
            w = rng.standard_normal(nw) * 10.0 ** rng.uniform(-3, 3, nw)
            ww = w[iu] * w[ju]
            x = rng.uniform(0, 1)
            t_full = (f @ ww) * x ** np.arange(1, f.shape[0] + 1)
            t_kept = (k @ ww) * x ** np.arange(1, k.shape[0] + 1)
            bound = eps / 8 * np.abs(f[0]).sum() * np.abs(ww).max() + 2 * (f.shape[0] + 1) * U * np.abs(t_full).sum()
            assert abs(t_kept.sum() - t_full.sum()) <= bound, (t_kept.sum(), t_full.sum(), bound)


def test_the_draws_cosine_is_within_two_ulps():
    """`environment.cos_2pi`, the cosine of the Gaussian draws on the host and in the kernel: the quarter split off
    exactly, `x = 2 pi r` rounded once (at most pi / 4 u_r of error, times |sin| <= 1) and a Taylor polynomial whose
    first omitted term is below 3e-21, evaluated by Horner (about 1 eps): within 2 eps of cos(2 pi u) on random and
    edge points of [0, 1), against an extended-precision reference where the platform has one (else against libm's
    cos of the rounded 2 pi u, itself within pi eps + 1 eps). The kernel's (jax.numpy, XLA) agrees with the host's
    within 1 eps."""
    import jax
    import jax.numpy as jnp

    from jaxetc.sim import jaxconf

    jaxconf.configure()  # float64 in JAX, as the kernel runs
    rng = np.random.default_rng(0)
    k = np.arange(1, 54)
    u = np.concatenate([rng.uniform(0, 1, 200_000), np.arange(0, 1, 1 / 64), 1 - 2.0**-k, 2.0**-k])
    eps = np.finfo(float).eps
    host = env.cos_2pi(u)
    if np.finfo(np.longdouble).eps < eps / 16:
        two_pi = np.longdouble(2) * np.longdouble("3.14159265358979323846264338327950288")
        err = np.abs(host - np.cos(two_pi * u.astype(np.longdouble))).astype(float)
        assert err.max() <= 2 * eps, err.max() / eps
    else:  # no wider type: libm's cos of fl(2 pi u) is within (pi + 1) eps of the exact value
        assert np.abs(host - np.cos(2 * np.pi * u)).max() <= (2 + np.pi + 1) * eps
    kern = np.asarray(jax.jit(lambda v: env.cos_2pi(v, jnp))(jnp.asarray(u)))
    assert np.abs(kern - host).max() <= eps


def test_a_huge_disturbance_keeps_finite_intervals():
    """std = 1e100: costs about 1e200, whose squares leave float64; the intervals stay finite and around the mean
    (jaxetc/summaries.py keeps the second moment scaled), they were -inf..inf."""
    r = monte_carlo("paper-21a", samples=16, horizon=0.5, seed=2, disturbance="gauss:std=1e100:hold=0.01")
    c = r.summary("cost")
    assert c["mean"] > 1e150 and c["ci"][0] < c["mean"] < c["ci"][1] and all(np.isfinite(c["ci"]))
