"""Design front end: Theorem 1, problems (19)/(21), time scale, polishing, emulation, certificates; the design's
summary (matrices aligned, the time scale rounded)."""

import json
import math

import numpy as np
import pytest

import jaxetc
from jaxetc.design import trigger as DT
from jaxetc.design.certificate import check_certificate, emulation_lhs
from jaxetc.examples import PAPER_ROWS, paper_design
from jaxetc.model import closed_loop, masp

from .conftest import random_plant
from .helpers import LMI_GAP, PAPER_L_REL, U, printed
from .helpers import PAPER_REL as REL


def rel(a, b):
    return abs(a - b) / abs(b)


@pytest.mark.parametrize("name", ["paper-19", "paper-21a", "paper-21b"])
def test_paper_example_reproduces(paper_designs, name):
    row = PAPER_ROWS[name]
    d = paper_designs[tuple(float(x) for x in row["weights"])]
    assert d.certified, d.certificate.reasons
    lmi = d.lmi
    assert rel(lmi["mu"], row["mu"]) < REL
    assert rel(d.L, row["L"]) < PAPER_L_REL
    assert rel(d.T, row["T"]) < REL
    assert d.T < d.masp
    if name != "paper-19":  # (19) has eps out of its objective: its value is arbitrary (the paper, section VI)
        assert rel(lmi["eps"], row["eps"]) < REL
    if name == "paper-19":
        assert rel(lmi["alpha"], row["alpha"]) < REL
        assert rel(lmi["beta"], row["beta"]) < REL
    if name == "paper-21b":
        assert rel(lmi["mu"] * lmi["eps"], 8049) < REL


def test_certificate_is_recomputed_independently(paper_designs):
    for d in paper_designs.values():
        cert = d.certificate
        cl = closed_loop(d.plant, d.controller)
        # P is stored in the balanced coordinates xp = diag(d) xt: map it back by congruence
        t = np.concatenate([cert.state_scaling, np.ones(2)])
        P = cert.P / t[:, None] / t[None, :]
        M = emulation_lhs(cl, P, d.mu, d.eps1)
        assert np.linalg.eigvalsh(M)[-1] < 0
        assert np.linalg.eigvalsh(P)[0] > 0
        assert np.max(np.linalg.eigvals(cl.A1).real) < 0
        assert d.T < masp(d.gamma, cl.L)


def test_perturbed_designs_fail_the_certificate(paper_designs):
    d = paper_designs[(1.0, 1.0, 1.0, 1.0)]
    cl = closed_loop(d.plant, d.controller)
    P = d.certificate.P
    sc = d.certificate.state_scaling
    assert check_certificate(cl, P, d.mu, d.eps1, d.T, state_scaling=sc).certified
    from jaxetc.design.certificate import scaled_closed_loop

    cl = scaled_closed_loop(cl, np.asarray(sc))
    # a trigger far below what (8) allows for this P
    assert not check_certificate(cl, P, d.mu * 1e-3, d.eps1, d.T).certified
    # T above the MASP
    assert not check_certificate(cl, P, d.mu, d.eps1, 1.01 * masp(d.gamma, cl.L)).certified
    # a P that is not positive definite
    assert not check_certificate(cl, -P, d.mu, d.eps1, d.T).certified
    # an unstable controller
    bad = jaxetc.Controller(d.controller.A + 50 * np.eye(2), d.controller.B, d.controller.C)
    c2 = check_certificate(closed_loop(d.plant, bad), P, d.mu, d.eps1, d.T)
    assert not c2.certified and any("Hurwitz" in r for r in c2.reasons)


def test_time_scale_point_one_gives_larger_T(paper_plant):
    d = jaxetc.codesign(paper_plant, (1, 1, 1, 1), time_scale=0.1)
    assert d.certified
    assert d.T >= 0.03
    # the covariance of (8): the certificate is on the original plant
    assert d.plant is paper_plant


def test_time_scale_auto_beats_fixed_scales(paper_plant):
    fixed = [jaxetc.codesign(paper_plant, (1, 1, 1, 1), time_scale=s).T for s in (1.0, 0.3, 0.1)]
    auto = jaxetc.codesign(paper_plant, (1, 1, 1, 1), time_scale="auto")
    assert auto.certified
    assert auto.T >= max(fixed) * (1 - LMI_GAP)  # the search's grid holds 1 and 0.1; 0.3 it must beat
    assert auto.info["time_scale_search"]["best_time_scale"] == auto.lmi["time_scale"]


def test_polish_on_paper_third_controller(paper_plant):
    # the paper's printed controller, eps1 = 1/0.4054: (8) gives mu near 4.8e3 instead of 19856
    doc = paper_design("paper-21b")
    ctrl = jaxetc.load_controller(doc)
    e = jaxetc.emulate(paper_plant, ctrl, eps1=1 / 0.4054)
    assert e.certified
    assert 4.0e3 < e.mu < 5.6e3
    assert 0.019 < e.T < 0.025


def test_polish_keeps_eps1_and_lowers_mu(paper_designs, paper_plant):
    d = jaxetc.polish(paper_designs[(1.0, 0.0, 0.0, 1e4)])
    assert d.certified
    assert d.eps1 == paper_designs[(1.0, 0.0, 0.0, 1e4)].eps1
    assert d.mu < 0.3 * d.trigger_codesign["mu"]
    assert d.T > 1.8 * d.trigger_codesign["T"]
    assert d.trigger_codesign["T"] < d.T < d.masp


def test_emulation_of_observer_based_controller(paper_plant):
    from jaxetc.design.baselines import observer_based_controller

    ctrl = observer_based_controller(paper_plant)
    e = jaxetc.emulate(paper_plant, ctrl)
    assert e.certified and e.T > 0 and e.method == "emulation"


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("io", [(1, 1), (2, 2)])
def test_random_plants_certify_or_raise(n, io):
    nu, ny = io
    rng = np.random.default_rng(1000 * n + 10 * nu + ny)
    outcomes = []
    for _ in range(2):
        p = random_plant(rng, n, nu, ny)
        try:
            d = jaxetc.codesign(p, (1, 1, 1, 1))
        except jaxetc.InfeasibleError as exc:
            assert "only sufficient" in str(exc)
            outcomes.append("infeasible")
            continue
        cert = check_certificate(
            closed_loop(p, d.controller), d.certificate.P, d.mu, d.eps1, d.T, state_scaling=d.certificate.state_scaling
        )
        assert cert.certified, cert.reasons
        outcomes.append("certified")
    assert outcomes


def test_badly_scaled_plant(paper_plant):
    # the paper's plant 1000 times faster, states scaled by 1e4 and 1e-3
    Dm = np.diag([1e4, 1e-3])
    A = 1000 * np.linalg.inv(Dm) @ paper_plant.A @ Dm
    B = 1000 * np.linalg.inv(Dm) @ paper_plant.B
    C = paper_plant.C @ Dm
    p = jaxetc.Plant(A, B, C)
    # the time scale is relative to the plant's own (10^round(log10(1 / rho(A))) = 1e-3 here)
    d = jaxetc.codesign(p, (1, 1, 1, 1))
    assert d.certified and d.lmi["time_scale_abs"] == 10.0**-3
    ref = jaxetc.codesign(paper_plant, (1, 1, 1, 1))
    # T scales with the time factor; the LMIs are not invariant under the state scaling, so the
    # balanced coordinates give another (certified) design of the same order
    assert 0.5 * ref.T < d.T * 1000 < 3 * ref.T
    auto = jaxetc.codesign(p, (1, 1, 1, 1), time_scale="auto")
    assert auto.certified


def test_infeasible_lmis_raise_documented_error(monkeypatch, paper_plant):
    # A genuinely infeasible instance: force the solver to report infeasibility
    import cvxpy as cp

    from jaxetc.design import lmi as _lmi

    monkeypatch.setattr(_lmi, "_solve", lambda prob, what: cp.INFEASIBLE)
    with pytest.raises(jaxetc.InfeasibleError, match="only sufficient"):
        jaxetc.codesign(paper_plant, (1, 1, 1, 1))


def test_problem_is_dpp_and_reused(paper_plant):
    a = DT.codesign_lmi(2, 1, 1)
    assert a.problem.is_dpp()
    jaxetc.codesign(paper_plant, (1, 1, 1, 0))
    jaxetc.codesign(paper_plant, (1, 0, 0, 10))
    assert DT.codesign_lmi(2, 1, 1) is a


def test_masp_branches_and_continuity():
    L = 4.0
    assert masp(L, L) == 1 / L
    # continuity at gamma = L: with d = gamma / L - 1, r^2 = 2 d + d^2 and atan(r) / r = 1 - r^2 / 3 + ..., so
    # |masp L - 1| = 2 |d| / 3 to first order (atanh's branch likewise): within |d|, and the rounding
    for g in (L * (1 + 1e-9), L * (1 - 1e-9), L * (1 + 1e-3), L * (1 - 1e-3)):
        assert masp(g, L) == pytest.approx(1 / L, rel=abs(g / L - 1) + 16 * U)
    # the closed forms, each side within a few roundings (sqrt, atan or atanh, a product, a quotient: 8 u)
    g = 10.0
    r = math.sqrt((g / L) ** 2 - 1)
    assert masp(g, L) == pytest.approx(math.atan(r) / (L * r), rel=16 * U)
    g = 2.0
    r = math.sqrt(1 - (g / L) ** 2)
    assert masp(g, L) == pytest.approx(math.atanh(r) / (L * r), rel=16 * U)
    # monotone decreasing in gamma
    gs = np.linspace(0.5, 50, 200)
    vals = [masp(x, L) for x in gs]
    assert all(a > b for a, b in zip(vals, vals[1:]))
    # the MASP of Table I's (19) row: 0.011355 to the 6 decimals it is known to (the paper prints T = 0.0114)
    assert masp(math.sqrt(18433), 4.0586) == pytest.approx(0.011355, abs=printed(6))


def test_document_round_trip(paper_designs, tmp_path):
    d = paper_designs[(1.0, 1.0, 1.0, 1.0)]
    f = tmp_path / "d.json"
    d.save(f)
    e = jaxetc.load_design(str(f))
    np.testing.assert_array_equal(e.controller.A, d.controller.A)  # JSON keeps a float64 exactly (repr)
    assert e.gamma == d.gamma and e.eps1 == d.eps1 and e.T == d.T
    assert e.certified
    doc = json.loads(f.read_text())
    for k in ("plant", "controller", "trigger", "lmi", "L", "masp", "certificate"):
        assert k in doc
    for k in ("gamma", "eps1", "T"):
        assert k in doc["trigger"]
    for k in ("mu", "eps", "alpha", "beta", "weights"):
        assert k in doc["lmi"]


def test_hand_written_document_is_accepted():
    e = jaxetc.load_design(paper_design("paper-21b"))
    assert e.T == 0.0109 and e.mu == pytest.approx(19856, rel=4 * U)  # gamma = sqrt(19856) rounded, squared
    doc = paper_design("paper-21b")
    del doc["trigger"]["T"]
    e = jaxetc.load_design(doc)
    assert e.T < e.masp


def test_design_summary_aligns_matrices_and_rounds_the_time_scale(paper_designs):
    import dataclasses

    d = paper_designs[(1.0, 0.0, 0.0, 1e4)]
    d = dataclasses.replace(d, lmi={**d.lmi, "time_scale": 0.6601764074433829})
    lines = d.summary().splitlines()
    i = next(k for k, line in enumerate(lines) if "controller Ac = [[" in line)
    assert lines[i + 1].index("[") == lines[i].index("[[") + 1  # the second row under the first
    assert "time scale = 0.6602," in d.summary()


def test_similarity_invariance_of_L_and_spectrum(paper_designs):
    d = paper_designs[(1.0, 1.0, 1.0, 0.0)]
    paper = jaxetc.load_design(paper_design("paper-19"))
    # compare invariants, not entries: Cc Bc, L, closed-loop eigenvalues
    assert float(np.abs(d.controller.C @ d.controller.B).item()) == pytest.approx(
        float(np.abs(paper.controller.C @ paper.controller.B).item()), rel=PAPER_L_REL
    )
    ev = np.sort_complex(np.linalg.eigvals(d.closed_loop.A1))
    evp = np.sort_complex(np.linalg.eigvals(paper.closed_loop.A1))
    np.testing.assert_array_less(np.abs(ev - evp), REL * np.abs(evp))  # a design's values against the paper's
