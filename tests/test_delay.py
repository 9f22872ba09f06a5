"""A constant delay between a transmission and the update of the held values (jaxetc/channel.py, issue 20): event
times, cost and decay rate against an independent reference (tests/reference_cost.py: reference_delay), the
trajectory's delayed update, no delay giving today's rows bit for bit, chunks, and the refusals."""

import json

import numpy as np
import pytest
import scipy.linalg

import jaxetc
from jaxetc.errors import InputError
from jaxetc.sim.system import HybridSystem

from .helpers import COST_RTOL, DECAY_ATOL, cli, dwell_bound, event_time_bound, flow_bound, refused
from .reference import _slack_form
from .reference_cost import delayed_update, reference_delay, reference_delay_sampled
from .test_sim import Z0S


@pytest.mark.parametrize("frac", [0.3, 0.9])
def test_events_cost_and_decay_agree_with_reference(frac):
    d = jaxetc.load_design("paper-21b")
    dd = frac * d.T
    for z0 in Z0S[:2]:
        ev, cost, decay = reference_delay(d, z0, dd, horizon=2.0)
        r = jaxetc.simulate(d, z0, horizon=2.0, delay=dd)
        assert r.event_times.size == ev.size > 100
        np.testing.assert_array_less(np.abs(r.event_times - ev), 2 * event_time_bound(ev))
        assert abs(r.cost - cost) <= COST_RTOL * cost
        assert abs(r.decay_rate - decay) <= DECAY_ATOL
    # the delay matters: other times than without it
    plain = jaxetc.simulate(d, Z0S[0], horizon=2.0).event_times
    assert plain.size != ev.size or np.any(np.abs(plain - ev) > 2 * event_time_bound(ev))


@pytest.mark.slow
def test_zero_delay_is_bit_identical_and_chunks_change_nothing():
    d = jaxetc.load_design("paper-21a")
    a = jaxetc.monte_carlo(d, samples=300, horizon=5.0, seed=2)
    b = jaxetc.monte_carlo(d, samples=300, horizon=5.0, seed=2, delay=0.0)
    for k in a.rows:
        np.testing.assert_array_equal(a.row(k), b.row(k))
    c = jaxetc.monte_carlo(d, samples=300, horizon=5.0, seed=2, delay=0.5 * d.T, loss="0.2")
    e = jaxetc.monte_carlo(d, samples=300, horizon=5.0, seed=2, delay=0.5 * d.T, loss="0.2", chunk_size=37)
    # the figures, bit for bit (loc_err, the localisation's own error estimate, depends on the path a step took)
    for k in ("n_events", "t_first", "t_last", "iet_min", "iet_mean", "cost", "decay_rate"):
        np.testing.assert_array_equal(c.row(k), e.row(k), err_msg=k)
    assert not np.array_equal(a.row("n_events"), c.row("n_events"))
    assert c.tau_min >= d.T - dwell_bound(5.0, d.T)


def test_trajectory_holds_the_update_until_d_later():
    d = jaxetc.load_design("paper-21b")
    dd = 0.5 * d.T
    z0 = np.array(Z0S[1], float)
    r = jaxetc.simulate(d, z0, horizon=0.2, delay=dd, dt=d.T / 16)
    tr, ev = r.trajectory, r.event_times
    F = d.closed_loop.flow_matrix
    z = np.concatenate([tr["xp"], tr["xc"], tr["e"]], axis=1)
    t = tr["t"]
    # between the first two transmissions: the flow from the first (nothing reset there), then the update at te + d
    te, tn = ev[0], ev[1]
    z_te = scipy.linalg.expm(F * te) @ z0
    row = np.nonzero((t == te) & (tr["transmission"] == 1))[0][0]
    steps = HybridSystem.from_design(d).steps_for  # an upper estimate of the kernel's pieces over a time
    np.testing.assert_array_less(np.abs(z[row] - z_te), flow_bound(F, te, steps(te) + 2) * np.abs(z_te).max())
    z_up = delayed_update(d, z_te, scipy.linalg.expm(F * dd) @ z_te)
    for j in np.nonzero((t > te) & (t < tn) & (tr["transmission"] == 0))[0]:
        ref = (
            scipy.linalg.expm(F * (t[j] - te)) @ z_te
            if t[j] < te + dd
            else scipy.linalg.expm(F * (t[j] - te - dd)) @ z_up
        )
        tol = flow_bound(F, t[j], steps(t[j]) + 4)  # the update's pieces included
        np.testing.assert_array_less(np.abs(z[j] - ref), tol * np.abs(ref).max())


@pytest.mark.slow
def test_dynamic_rule_with_a_delay():
    d = jaxetc.load_design("paper-21b").with_trigger(kind="dynamic", lam=0.1, theta=1.0)
    r = jaxetc.simulate(d, Z0S[0], horizon=1.0, delay=0.5 * d.T, dt=d.T / 4)
    assert np.min(np.diff(r.event_times)) >= d.T - dwell_bound(1.0, d.T)
    # eta rebuilt on the host (Van Loan over the pieces and the grid): the flow's rounding on the form s of z
    tr = r.trajectory
    F = d.closed_loop.flow_matrix
    S = _slack_form(d, d.closed_loop)
    pieces = HybridSystem.from_design(d).steps_for(1.0) + tr["t"].size
    tol = flow_bound(F, 1.0, pieces) * np.linalg.norm(S, 2) * np.max(np.asarray(tr["norm_z"])) ** 2
    assert np.all(tr["eta"] >= -tol)


@pytest.mark.slow
def test_refusals(capsys, tmp_path):
    d = jaxetc.load_design("paper-21b")
    for v, pat in (
        ("-0.001", r"--delay: expected a number >= 0"),
        ("x", r"--delay: expected a delay in seconds"),
        ("nan", r"--delay: expected a finite"),
    ):
        refused(capsys, "evaluate", "paper-21b", "--samples", "10", "--delay", v, match=pat)
    refused(capsys, "evaluate", "paper-21b", "--samples", "10", "--delay", repr(d.T), match=r"not below the dwell time")
    refused(
        capsys,
        "evaluate",
        "paper-21b",
        "--samples",
        "10",
        "--mode",
        "petc:h=0.01",
        "--delay",
        "0.01",
        match=r"not below the sampling period h",
    )
    refused(
        capsys,
        "evaluate",
        "paper-21b",
        "--samples",
        "10",
        "--mode",
        "decentralized",
        "--delay",
        "0.001",
        match=r"--delay: a delay needs a rule with a dwell time",
    )
    with pytest.raises(InputError, match=r"delay: d = "):
        jaxetc.monte_carlo(d, samples=10, delay=2 * d.T)
    out = tmp_path / "ev"
    rc, stdout, err = cli(
        capsys, "evaluate", "paper-21b", "--samples", "50", "--horizon", "2", "--delay", "0.005", "--out", str(out)
    )
    assert rc == 0, err
    assert "the guarantee assumes no delay" in stdout
    assert json.loads((out / "summary.json").read_text())["delay"] == 0.005
    rc, stdout, err = cli(
        capsys,
        "compare",
        "paper-21b",
        "--rules",
        "rule14,dynamic:lam=0.1:theta=1",
        "--samples",
        "50",
        "--horizon",
        "2",
        "--delay",
        "0.005",
    )
    assert rc == 0, err
    assert "delay: the held values are updated 0.005 s" in stdout


@pytest.mark.parametrize("mode,h,frac", [("petc", 0.01, 0.4), ("periodic", 0.01, 0.7)])
def test_sampled_rules_with_a_delay_agree_with_reference(mode, h, frac):
    d = jaxetc.load_design("paper-21b")
    dd = frac * h
    H = 1.003  # H / 2 and H off the sampling grid: the probes sit inside a period
    for z0 in Z0S[:2]:
        idx, cost, decay = reference_delay_sampled(d, z0, dd, h, H, always=mode == "periodic")
        r = jaxetc.simulate(d, z0, horizon=H, mode=mode, h=h, delay=dd)
        np.testing.assert_array_equal(np.rint(r.event_times / h).astype(int), idx)
        assert abs(r.cost - cost) <= COST_RTOL * cost
        assert abs(r.decay_rate - decay) <= DECAY_ATOL
