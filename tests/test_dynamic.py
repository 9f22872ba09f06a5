"""The dynamic rule (jaxetc/rules/dynamic.py, docs/dynamic-rule.md): event times against an independent
reference, eta >= 0 and the decrease of the storage function V + eta along simulated solutions, its
guarantee, its parameters' round trip and refusals."""

import json
import math
import re

import numpy as np
import pytest
import scipy.linalg

import jaxetc
from jaxetc.design.lmi import find_lyapunov
from jaxetc.errors import InputError
from jaxetc.model import closed_loop
from jaxetc.sim.system import HybridSystem

from .helpers import LOC_TOL, cli, dwell_bound, event_time_bound, flow_bound, refused
from .reference import ETA_QUAD_RTOL, _slack_form, eta_along, reference_dynamic
from .test_sim import Z0S

PARAMS = [(0.1, 1.0, 0.0), (2.0, 0.2, 5.0)]


def dyn(lam, theta, eta0=0.0, name="paper-21b"):
    return jaxetc.load_design(name).with_trigger(kind="dynamic", lam=lam, theta=theta, eta0=eta0)


def _rebuilt_tol(F, forms, z, eta, t, pieces):
    """Bound on the rounding of a form of z and of eta rebuilt along the kernel's transmissions (fresh expm, eta
    by quadrature) at time `t`: the quadrature's relative tolerance on eta, and the flow's (`flow_bound` over
    `pieces` products) on the forms `forms` (the sum of their norms) of z."""
    # quad is asked for 1e-13 (ETA_QUAD_RTOL); where it warns of round-off near that, it is within 10 times it
    return 10 * ETA_QUAD_RTOL * abs(eta) + flow_bound(F, t, pieces) * forms * (z @ z)


def _crossing_tol(F, S, lam, theta, z, eta, tol):
    """Bound on |eta + theta s| at a crossing the kernel located to LOC_TOL: the residual's slope there,
    d/dt (eta + theta s) = -lam eta + s + theta z' (F' S + S F) z, over LOC_TOL, and `tol`, the rounding of the
    rebuilt values (theta times that of s, and that of eta)."""
    slope = -lam * eta + float(z @ S @ z) + theta * float(z @ (F.T @ S + S @ F) @ z)
    return abs(slope) * LOC_TOL + (1 + theta) * tol


@pytest.mark.slow
@pytest.mark.parametrize("lam,theta,eta0", PARAMS)
def test_event_times_agree_with_reference(lam, theta, eta0):
    d = dyn(lam, theta, eta0)
    for z0 in Z0S[:2]:
        # the reference scans psi every T / 16 for a sign change (every crossing here is simple: a double one inside a
        # scan step would be missed there and found by the kernel, and the times below would differ)
        ref = reference_dynamic(d, z0, lam, theta, eta0, n_events=120, scan=d.T / 16)
        ours = jaxetc.simulate(d, z0, horizon=20).event_times[:120]
        assert ours.size == ref.size == 120
        # the test means something only if crossings were localised inside steps (not all at tau = T)
        assert np.sum(np.diff(ref) > d.T + dwell_bound(ref[1:], d.T)) >= 20
        # the kernel localises each transmission to 1e-12 s (event_time_bound adds them up over k events); the
        # reference's brentq to 1e-14 s and its quadrature of eta (relative 1e-13) move a crossing by less than
        # that again: twice the bound covers both
        np.testing.assert_array_less(np.abs(ours - ref), 2 * event_time_bound(ref))


@pytest.mark.slow
def test_large_theta_tends_to_rule14():
    # theta -> inf is rule (14): psi / theta = phi - eta / theta, and |eta| / theta -> 0
    d = jaxetc.load_design("paper-21b")
    a = jaxetc.simulate(d, Z0S[0], horizon=5).event_times
    b = jaxetc.simulate(dyn(0.1, 1e12), Z0S[0], horizon=5).event_times
    c = jaxetc.simulate(dyn(0.1, 1.0), Z0S[0], horizon=5).event_times
    assert a.size == b.size
    # theta = 1e12 moves psi / theta from phi by |eta| / theta, about 1e-12 of phi's size: a crossing moves by
    # far less than a localisation; both runs localise theirs (event_time_bound), a factor 2 for that shift
    np.testing.assert_array_less(np.abs(a - b), 2 * event_time_bound(a))
    assert c.size < a.size  # and a finite theta transmits less


@pytest.mark.slow
def test_theta_zero_with_eta0_zero_is_periodic_at_T():
    d = dyn(0.5, 0.0, 0.0)
    ev = jaxetc.simulate(d, Z0S[1], horizon=1).event_times
    np.testing.assert_array_less(np.abs(np.diff(ev) - d.T), dwell_bound(ev[1:], d.T))


def _lyapunov(d):
    """The max-margin P of (8) for the design's trigger, with (8) checked here in float64 (Cholesky)."""
    cl = closed_loop(d.plant, d.controller)
    P = find_lyapunov(cl, d.mu, d.eps1)
    M = np.block(
        [
            [cl.A1.T @ P + P @ cl.A1 + cl.A2.T @ cl.A2 + d.eps1 * cl.Cbar.T @ cl.Cbar, P @ cl.B1],
            [cl.B1.T @ P, -d.mu * np.eye(cl.B1.shape[1])],
        ]
    )
    np.linalg.cholesky(-0.5 * (M + M.T))  # raises where (8) does not hold
    np.linalg.cholesky(P)
    return cl, P


@pytest.mark.slow
@pytest.mark.parametrize("lam,theta,eta0", PARAMS)
def test_eta_nonnegative_and_storage_decreases_along_solutions(lam, theta, eta0):
    """Along the kernel's solutions, rebuilt independently (expm, eta by quadrature): eta >= 0 everywhere, V + eta
    non-increasing on every stretch after the dwell time, and eta + theta s = 0 at a crossing inside a step."""
    d = dyn(lam, theta, eta0)
    cl, P = _lyapunov(d)
    F = cl.flow_matrix
    S = _slack_form(d, cl)
    nx = cl.A1.shape[0]
    forms = np.linalg.norm(P, 2) + np.linalg.norm(S, 2)
    steps = HybridSystem.from_design(d).steps_for
    rng = np.random.default_rng(7)
    crossings = 0
    for _ in range(4):
        z = rng.normal(size=6)
        z *= 25 * rng.uniform() ** (1 / 6) / np.linalg.norm(z)
        ev = jaxetc.simulate(d, z, horizon=2.0).event_times
        eta, t = eta0, 0.0
        for te in ev:
            # the dwell time: eta decays; then the flow to te on a grid of 6 pieces
            zT = scipy.linalg.expm(F * d.T) @ z
            eta_T = math.exp(-lam * d.T) * eta
            assert eta >= 0 and eta_T >= 0
            grid = np.linspace(t + d.T, te, 7)
            zs, etas = [zT], [eta_T]
            for a, b in zip(grid[:-1], grid[1:]):
                etas.append(eta_along(F, S, lam, zs[-1], etas[-1], a, b))
                zs.append(scipy.linalg.expm(F * (b - a)) @ zs[-1])
            W = np.array([zz[:nx] @ P @ zz[:nx] + e for zz, e in zip(zs, etas)])
            # the kernel's pieces to te (steps_for, an upper estimate) and the 7 of the rebuilding
            tol = _rebuilt_tol(F, forms, zs[0], max(etas), te, steps(te) + 7)
            assert min(etas) >= -tol
            assert np.all(np.diff(W) <= 2 * tol)
            zm = zs[-1]
            if te - t > d.T + dwell_bound(te, d.T):  # a crossing inside a step: eta + theta s = 0 there
                crossings += 1
                assert abs(etas[-1] + theta * float(zm @ S @ zm)) <= _crossing_tol(F, S, lam, theta, zm, etas[-1], tol)
            z = zm.copy()
            z[nx:] = 0.0
            eta, t = etas[-1], te
    assert crossings >= 10


def test_guarantee_holds_and_lists_the_rules_own_checks():
    g = jaxetc.guarantee(dyn(0.1, 1.0), "dynamic")
    assert g["status"] == "holds", g["reasons"]
    assert any("eta0" in c for c in g["checked"])
    assert g["margins"]["lmi8"] > g["margins"]["tol"]
    # the static rule's verdict on a diverging trigger carries over
    bad = jaxetc.load_design("paper-21b").with_trigger(gamma=1e-3, eps1=1.0, T=1.0)
    bad = bad.with_trigger(kind="dynamic", lam=0.1, theta=1.0)
    assert jaxetc.guarantee(bad, "dynamic")["status"] == "fails"


def test_document_round_trip(tmp_path):
    d = dyn(0.3, 2.0, 1.5)
    p = tmp_path / "d.json"
    d.save(p)
    e = jaxetc.load_design(p)
    assert e.trigger_dict()["kind"] == "dynamic"
    assert (e.trigger_dict()["lam"], e.trigger_dict()["theta"], e.trigger_dict()["eta0"]) == (0.3, 2.0, 1.5)
    a = jaxetc.simulate(d, Z0S[0], horizon=2).event_times
    b = jaxetc.simulate(e, Z0S[0], horizon=2).event_times
    np.testing.assert_array_equal(a, b)


def test_eta0_scales_with_the_state():
    # homogeneous of degree 2 in (z, sqrt(eta)): (c z0, c^2 eta0) gives the same transmissions as (z0, eta0)
    z0 = np.array(Z0S[1], float)
    a = jaxetc.simulate(dyn(1.0, 0.5, 3.0), z0, horizon=3).event_times
    b = jaxetc.simulate(dyn(1.0, 0.5, 3.0 * 4.0**2), 4.0 * z0, horizon=3).event_times
    np.testing.assert_array_less(np.abs(a - b), event_time_bound(a))


@pytest.mark.parametrize(
    "fields,what",
    [
        ({"lam": 0.0, "theta": 1.0}, "trigger.lam"),
        ({"lam": -1.0, "theta": 1.0}, "trigger.lam"),
        ({"lam": 0.1, "theta": -1.0}, "trigger.theta"),
        ({"lam": 0.1, "theta": 1.0, "eta0": -1.0}, "trigger.eta0"),
        ({"lam": float("nan"), "theta": 1.0}, "trigger.lam"),
        ({"theta": 1.0}, "trigger.lam: missing"),
        ({"lam": 0.1}, "trigger.theta: missing"),
    ],
)
def test_bad_parameters_refused(fields, what):
    d = jaxetc.load_design("paper-21b").with_trigger(kind="dynamic", **fields)
    with pytest.raises(InputError, match=what.replace(".", r"\.")):
        jaxetc.monte_carlo(d, samples=2)


def test_cli_mode_with_parameters(capsys):
    rc, out, err = cli(capsys, "simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--mode", "dynamic:lam=0.1:theta=1")
    assert rc == 0, err
    for bad, msg in [
        ("dynamic:lam=0:theta=1", "--mode: dynamic:lam: expected a positive rate"),
        ("dynamic:lam=1:theta=-2", "--mode: dynamic:theta: expected a number >= 0"),
        ("dynamic:lam=1:foo=1", "no parameter 'foo'"),
        ("dynamic:lam=x", "dynamic:lam"),
        ("dynamic", "lam: missing"),
    ]:
        refused(capsys, "simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--mode", bad, match=re.escape(msg))


def test_trajectory_has_eta_nonnegative_and_zero_slack_at_crossings():
    """`simulate(..., dt)` reconstructs eta on the host (Van Loan from each transmission): >= 0 on the grid and at
    every transmission; at a transmission after the dwell time (a crossing), eta + theta s = 0."""
    lam, theta = 0.1, 1.0
    d = dyn(lam, theta)
    cl = closed_loop(d.plant, d.controller)
    S = _slack_form(d, cl)
    r = jaxetc.simulate(d, Z0S[0], horizon=3.0, dt=0.01)
    tr = r.trajectory
    eta = np.asarray(tr["eta"])[:, 0]
    scale = np.max(np.asarray(tr["norm_z"])) ** 2
    # eta rebuilt on the host (Van Loan from each transmission, its pieces and the grid's 301 points): the flow's
    # rounding on the form s of z, at most |S| scale
    F = cl.flow_matrix
    pieces = HybridSystem.from_design(d).steps_for(3.0) + 301
    tol = flow_bound(F, 3.0, pieces) * np.linalg.norm(S, 2) * scale
    assert np.min(eta) >= -tol
    ev = np.flatnonzero(np.asarray(tr["transmission"]) == 1)
    t = np.asarray(tr["t"])
    n = 0
    for j, i in enumerate(ev[1:], 1):
        if t[i] - t[ev[j - 1]] > d.T + dwell_bound(t[i], d.T):
            # a row holds the state after its transmission (e reset): the state just before it is the previous
            # row's, flowed to the transmission
            zprev = np.r_[tr["xp"][i - 1], tr["xc"][i - 1], tr["e"][i - 1]]
            zm = scipy.linalg.expm(F * (t[i] - t[i - 1])) @ zprev
            assert abs(eta[i] + theta * float(zm @ S @ zm)) <= _crossing_tol(F, S, lam, theta, zm, eta[i], tol)
            n += 1
    assert n >= 5


def test_mode_overrides_part_of_a_dynamic_document(tmp_path, capsys):
    """`--mode dynamic:theta=5` on a dynamic document keeps its lam; `--mode dynamic` keeps both."""
    p = tmp_path / "d.json"
    dyn(0.3, 2.0).save(p)
    for mode in ("dynamic", "dynamic:theta=5"):
        rc, out, err = cli(capsys, "simulate", p, "--z0", "10,-10,0,0,0,0", "--horizon", "1", "--mode", mode, "--json")
        assert rc == 0, (mode, err)
    a = jaxetc.simulate(dyn(0.3, 5.0), Z0S[0], horizon=1).event_times
    assert json.loads(out)["event_times"] == a.tolist()
