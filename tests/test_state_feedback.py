"""State feedback `u = K x_hat` (jaxetc.model.StaticGain) and Tabuada's relative rule (jaxetc/rules/tabuada.py):
the closed loop against its definition, event times and PETC sample indices against an independent reference
(tests/reference.py), Girard's memory, the certificate (jaxetc/design/relative.py) checked here by Cholesky,
Tabuada's bound on the inter-transmission times, the emulation design (8) for a static gain, the document's round
trip and the refusals."""

import json
import re

import numpy as np
import pytest

import jaxetc
from jaxetc.design.relative import certify_relative
from jaxetc.errors import InputError
from jaxetc.model import Plant, StaticGain, closed_loop
from jaxetc.rules.tabuada import min_interevent_bound

from .helpers import U, cli, dwell_bound, event_time_bound, refused, sum_bound
from .reference import reference_relative, reference_relative_sampled, state_feedback_flow

# Tabuada's (2007) example, the plant and gain of ETCetera's examples: A + B K = [[0, 1], [-1, -1]]
A = [[0.0, 1.0], [-2.0, 3.0]]
B = [[0.0], [1.0]]
K = [[1.0, -4.0]]
Z0S = [[1.0, -0.5, 0.0, 0.0], [-3.0, 2.0, 0.0, 0.0]]  # e(0) = 0: x_hat(0) = x(0)


def doc(sigma=0.1, **trigger):
    return {
        "plant": {"A": A, "B": B, "C": [[1.0, 0.0], [0.0, 1.0]]},
        "controller": {"K": K},
        "trigger": {"kind": "tabuada", "sigma": sigma, **trigger},
    }


def test_static_closed_loop_is_the_definition():
    cl = closed_loop(Plant(A, B, np.eye(2)), StaticGain(K))
    np.testing.assert_array_equal(cl.flow_matrix, state_feedback_flow(A, B, K))
    assert (cl.nx, cl.ne, cl.static) == (2, 2, True)
    # the input the plant receives is K x_hat = K (x + e)
    np.testing.assert_array_equal(cl.Cu, np.hstack([np.array(K), np.array(K)]))
    np.testing.assert_array_equal(cl.Mopen, np.array(A))  # between transmissions x flows with u held


@pytest.mark.parametrize("sigma", [0.1, 0.3])
def test_continuous_event_times_agree_with_reference(sigma):
    d = jaxetc.load_design(doc(sigma))
    for z0 in Z0S:
        ref = reference_relative(A, B, K, sigma, z0, n_events=60, horizon=30.0, scan=1e-3)
        ours = jaxetc.simulate(d, z0, horizon=30.0).event_times[:60]
        assert ours.size == ref.size == 60
        # each transmission is localised to 1e-12 s by the kernel and to 1e-14 s by brentq (event_time_bound adds
        # the kernel's over k events; twice it covers both runs)
        np.testing.assert_array_less(np.abs(ours - ref), 2 * event_time_bound(ref))


@pytest.mark.slow
def test_dwell_time_and_memory_agree_with_reference():
    sigma, T = 0.3, 0.15  # T above the shortest intervals of the rule without it: the dwell binds
    d = jaxetc.load_design(doc(sigma, T=T))
    ref = reference_relative(A, B, K, sigma, Z0S[0], n_events=40, horizon=30.0, T=T, scan=1e-3)
    ours = jaxetc.simulate(d, Z0S[0], horizon=30.0).event_times[:40]
    assert np.sum(np.abs(np.diff(ref) - T) <= dwell_bound(ref[1:], T)) >= 5  # some intervals end at T exactly
    np.testing.assert_array_less(np.abs(ours - ref), 2 * event_time_bound(ref))
    lam, theta = 1.0, 2.0  # Girard's rule: eta by quadrature in the reference (relative 1e-13)
    d = jaxetc.load_design(doc(sigma, lam=lam, theta=theta))
    ref = reference_relative(A, B, K, sigma, Z0S[1], n_events=30, horizon=30.0, scan=2e-3, memory=(lam, theta, 0.0))
    ours = jaxetc.simulate(d, Z0S[1], horizon=30.0).event_times[:30]
    assert ours.size == ref.size == 30
    np.testing.assert_array_less(np.abs(ours - ref), 2 * event_time_bound(ref))
    static = reference_relative(A, B, K, sigma, Z0S[1], n_events=30, horizon=30.0, scan=2e-3)
    assert ref[-1] > static[-1]  # memory delays the transmissions


@pytest.mark.parametrize("kmax", [0, 6])
def test_sampled_indices_agree_with_reference(kmax):
    sigma, h = 0.2, 0.05
    trig = {"h": h, **({"kmax": kmax} if kmax else {})}
    d = jaxetc.load_design(doc(sigma, **trig))
    for z0 in Z0S:
        ref = reference_relative_sampled(A, B, K, sigma, h, z0, n_samples=399, kmax=kmax)  # samples 1 .. 399
        ev = jaxetc.simulate(d, z0, horizon=400 * h * (1 - 1e-9)).event_times
        idx = np.rint(ev / h).astype(int)
        np.testing.assert_array_less(np.abs(ev - idx * h), 2 * U * ev)  # on the grid: k h, one rounding each
        np.testing.assert_array_equal(idx, ref)
        if kmax:
            assert np.max(np.diff(np.concatenate([[0], idx]))) <= kmax
            assert np.sum(np.diff(idx) == kmax) >= 1  # the forced sample happened


def _cholesky_certifies(cl, P, sigma):
    """Tabuada's condition checked here: -M(P) and P positive definite by Cholesky (which fails otherwise)."""
    n = cl.nx
    M = np.block([[cl.A1.T @ P + P @ cl.A1 + sigma**2 * np.eye(n), P @ cl.B1], [cl.B1.T @ P, -np.eye(n)]])
    np.linalg.cholesky(-0.5 * (M + M.T))
    np.linalg.cholesky(0.5 * (P + P.T))


@pytest.mark.slow
def test_guarantee_holds_and_bounds_the_intervals():
    sigma = 0.1
    d = jaxetc.load_design(doc(sigma))
    g = jaxetc.guarantee(d)
    assert g["status"] == "holds" and g["margins"]["relative"] > g["margins"]["tol"]
    r = certify_relative(d.closed_loop, sigma)
    _cholesky_certifies(d.closed_loop, r["P"], sigma)
    # Tabuada's bound from its closed form, against the integral of 1 / ((1 + r)(a + b r)) from 0 to sigma
    cl = d.closed_loop
    a, b = np.linalg.norm(cl.A1, 2), np.linalg.norm(cl.B1, 2)
    rr = np.linspace(0.0, sigma, 20001)
    f = 1.0 / ((1 + rr) * (a + b * rr))
    quad = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(rr)))
    # the trapezoid rule's error, sigma^3 max|f''| / (12 n^2) (f'' by second differences on the grid, which
    # converge to it), twice for the estimate, and the sum's rounding
    n = rr.size - 1
    f2 = np.max(np.abs(np.diff(f, 2))) / (sigma / n) ** 2
    assert g["tau_bound"] == pytest.approx(quad, rel=2 * sigma**3 * f2 / (12 * n**2) / quad + sum_bound(n))
    # the same closed form evaluated twice (a logarithm, products, quotients: 8 roundings a side)
    assert g["tau_bound"] == pytest.approx(min_interevent_bound(cl.A1, cl.B1, sigma), rel=16 * U)
    # the bound holds on every simulated interval (e(0) = 0), and the loop converges
    for z0 in Z0S:
        res = jaxetc.simulate(d, z0, horizon=20.0)
        ev = res.event_times
        assert np.min(np.diff(np.concatenate([[0.0], ev]))) >= g["tau_bound"] * (1 - 1e-12)
    r = jaxetc.monte_carlo(d, samples=200, horizon=10.0, seed=3)
    assert r.figures["decay_rate"]["quantiles"]["1"] < 0


def test_shipped_example():
    d = jaxetc.load_design("tabuada2007-sf")
    assert d.to_dict()["controller"] == {"K": K} and d.plant.to_dict() == doc()["plant"]
    assert jaxetc.guarantee(d)["status"] == "holds"


def test_guarantee_refused_or_not_covered():
    assert jaxetc.guarantee(jaxetc.load_design(doc(0.3)))["status"] == "fails"  # no P certifies sigma = 0.3 here
    for trig in ({"h": 0.05}, {"T": 0.05}):
        g = jaxetc.guarantee(jaxetc.load_design(doc(0.1, **trig)))
        assert g["status"] == "not covered" and not g["holds"]
    g = jaxetc.guarantee(jaxetc.load_design(doc(0.1, lam=1.0, theta=1.0)))
    assert g["status"] == "holds"


def test_emulation_design_for_a_static_gain(capsys, tmp_path):
    # condition (8) of the paper for u = K y_hat: the same LMI with x = xp, e = e_y; certified, rule (14) then runs
    plant = Plant(A, B, np.eye(2))
    d = jaxetc.emulate(plant, StaticGain(K))
    assert d.certified and d.T > 0 and d.controller.static
    res = jaxetc.simulate(d, Z0S[0], horizon=5.0)
    assert np.min(np.diff(res.event_times)) >= d.T * (1 - 1e-12)
    p = tmp_path / "k.json"
    p.write_text(json.dumps({"K": K}))
    pl = tmp_path / "plant.json"
    pl.write_text(json.dumps(plant.to_dict()))
    out = tmp_path / "design.json"
    rc, _, err = cli(capsys, "emulate", str(pl), "--controller", str(p), "--out", str(out))
    assert rc == 0, err
    back = jaxetc.load_design(str(out))
    assert back.controller.static and np.array_equal(back.controller.K, np.array(K))
    assert back.certified


def test_round_trip_and_trajectory(tmp_path):
    d = jaxetc.load_design(doc(0.1, lam=0.5, theta=2.0))
    p = tmp_path / "d.json"
    d.save(p)
    back = jaxetc.load_design(str(p))
    assert back.trigger_dict() == d.trigger_dict()
    assert back.to_dict()["controller"] == {"K": K}
    tr = jaxetc.simulate(d, Z0S[0], horizon=2.0, dt=0.1).trajectory
    # u = K (xp + e): a sum and a dot product of n terms here and in the kernel, each within (n + 1) u of the terms
    Km = np.array(K)
    terms = (np.abs(tr["xp"]) + np.abs(tr["e"])) @ np.abs(Km).T
    np.testing.assert_array_less(
        np.abs(tr["uhat"] - (tr["xp"] + tr["e"]) @ Km.T), 2 * (Km.shape[1] + 1) * U * terms + 1e-300
    )
    assert tr["xc"].shape[1] == 0


def test_refusals(capsys, tmp_path):
    def write(obj):
        p = tmp_path / f"d{len(list(tmp_path.iterdir()))}.json"
        p.write_text(json.dumps(obj))
        return str(p)

    bad = [
        (doc(None), r"sigma: missing"),
        (doc(-0.1), r"sigma: expected a positive"),
        (doc(0.1, kmax=3), r"kmax: needs a sampling period h"),
        (doc(0.1, lam=1.0), r"theta: missing"),
        (doc(0.1, theta=1.0), r"lam: missing"),
        (doc(0.1, lam=-1.0, theta=1.0), r"lam: expected a positive"),
        (doc(0.1, lam=1.0, theta=1.0, h=0.1), r"checked continuously; no h"),
        (doc(0.1, h=0.1, T=0.1), r"not both"),
        ({**doc(), "plant": {"A": A, "B": B, "C": [[1.0, 0.0]]}, "controller": {"K": [[1.0]]}}, r"C = I"),
        ({**doc(), "controller": {"K": [[1.0, -4.0, 0.0]]}}, r"controller\.K: expected shape \(1, 2\)"),
        ({**doc(), "controller": {"K": K, "A": A}}, r"unexpected field"),
        ({**doc(), "trigger": {"kind": "decentralized"}}, r"a static gain does not transmit"),
    ]
    for obj, pat in bad:
        msg = refused(capsys, "evaluate", write(obj), "--samples", "10", match=pat)
        assert "\n" not in msg.strip()
    with pytest.raises(InputError, match=r"state-feedback rule"):
        jaxetc.guarantee(jaxetc.load_design("paper-21b").with_trigger(kind="tabuada", sigma=0.1))
    msg = refused(capsys, "evaluate", "paper-21b", "--mode", "tabuada:sigma=0.1", "--samples", "10")
    assert re.search(r"C = I", msg)


def test_what_an_adversary_found(capsys, tmp_path):
    """One-line refusals where a run would be degenerate or the rule's parameters would come from another rule."""
    sf = "tabuada2007-sf"
    z = ["--z0", "1,1,0,0", "--horizon", "1"]
    # theta = 0 without a dwell time transmits at once after every transmission; sigma^2 that underflows likewise
    refused(
        capsys, "simulate", sf, *z, "--mode", "tabuada:sigma=0.1:lam=1:theta=0", match=r"theta: expected a number > 0"
    )
    refused(capsys, "simulate", sf, *z, "--mode", "tabuada:sigma=1e-300", match=r"sigma\^2 = 0 is not a positive")
    # rule (14)'s gamma and eps1 do not exist on a tabuada design
    refused(capsys, "simulate", sf, *z, "--mode", "petc", "--h", "0.05", match=r"reads rule \(14\)'s gamma and eps1")
    refused(capsys, "compare", sf, "--samples", "10", match=r"--rules: rule14 reads rule \(14\)'s gamma")
    # a lost packet would be sent again at the same instant by a rule with neither dwell time nor period
    refused(capsys, "evaluate", sf, "--samples", "10", "--loss", "0.3", match=r"--loss: the rule tabuada has neither")
    # --mode tabuada on a rule (14) design does not inherit its dwell time: the rule is checked continuously
    d = jaxetc.emulate(Plant(A, B, np.eye(2)), StaticGain(K))
    p = tmp_path / "em.json"
    d.save(p)
    rc, out, err = cli(capsys, "simulate", str(p), *z, "--mode", "tabuada:sigma=0.1", "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["guarantee"]["status"] == "holds" and res["rule"] == {"kind": "tabuada", "sigma": 0.1}
    iet = np.diff(res["event_times"])
    assert iet.min() < d.T  # not periodic at the design's T
    rc, out, err = cli(capsys, "simulate", str(p), *z, "--delay", "0.01", "--json")
    assert rc == 0 and json.loads(out)["delay"] == 0.01, err
