"""The guarantee reported for a design: never "holds" for a trigger that condition (8) does not certify.

A hand-written trigger `{"gamma": 1e-3, "eps1": 1, "T": 1}` on paper-21b's stable loop passes the checks
that need no `P` (A1 Hurwitz; its MASP is about 1.6e3 s, so T = 1 < MASP) and every trajectory diverges:
the guarantee must rest on (8) with a `P` certified in float64, searched for where the document has none.
Independent evidence that a verdict is right: a design said to hold must decay in simulation, and the
diverging one must grow.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from jaxetc.design.guarantee import guarantee
from jaxetc.document import load_design
from jaxetc.examples import paper_design

from .helpers import cli, refused, strict_json, write

ADVERSARY = {"gamma": 1e-3, "eps1": 1.0, "T": 1.0}
SCHEMES = ["rule14", "continuous", "periodic", "petc", "decentralized"]


def adversary_doc():
    d = paper_design("paper-21b")
    d["trigger"] = dict(ADVERSARY)
    return d


@pytest.mark.parametrize("mode", SCHEMES)
def test_a_trigger_that_eight_does_not_certify_never_holds(mode):
    g = guarantee(load_design(adversary_doc()), mode, 1.0 if mode in ("periodic", "petc") else None)
    assert g["holds"] is False
    if mode in ("rule14", "continuous", "periodic"):
        assert g["status"] == "fails" and g["certificate"] == "failed"
        assert any("condition (8) does not hold" in r for r in g["reasons"]), g["reasons"]
        assert g["margins"]["lmi8"] < 0  # not a borderline case: (8) is violated, not merely unproved
    else:  # Theorem 1 says nothing about these schemes: nothing that reads as a guarantee
        assert g["status"] == "not covered" and g["covered"] is False


@pytest.mark.parametrize("name", ["paper-21a", "paper-21b"])
def test_a_printed_controller_without_P_is_certified_by_a_search(name):
    """The paper's printed controllers come without P: (8) is certified with a P found by the Lyapunov search,
    its margins above the threshold by orders of magnitude (so the verdict does not hang on rounding)."""
    g = guarantee(load_design(name))
    assert g["status"] == "holds" and g["certificate"] == "found", g
    assert g["margins"]["lmi8"] > 1e3 * g["margins"]["tol"] and g["margins"]["P"] > 1e3 * g["margins"]["tol"]


def test_the_documents_P_is_verified_and_an_edited_trigger_is_searched_again(paper_designs):
    design = paper_designs[(1.0, 0.0, 0.0, 1e4)]
    doc = design.to_dict()
    assert guarantee(load_design(doc))["certificate"] == "verified"
    edited = copy.deepcopy(doc)  # a smaller gamma than the document's P proves: that P cannot certify it
    edited["trigger"].update(gamma=design.gamma * 0.5, mu=(design.gamma * 0.5) ** 2)
    g = guarantee(load_design(edited))
    assert g["certificate"] in ("found", "failed")
    if g["certificate"] == "failed":
        assert any("the document's P does not certify" in r for r in g["reasons"])
    tampered = copy.deepcopy(doc)
    tampered["trigger"] = dict(ADVERSARY)
    g = guarantee(load_design(tampered))
    assert g["status"] == "fails" and "the document's P does not certify this trigger" in g["reasons"]


def test_evaluate_refuses_the_diverging_design_and_reports_it_when_allowed(tmp_path, capsys):
    f = write(tmp_path / "adv.json", adversary_doc())
    refused(
        capsys,
        "evaluate",
        f,
        "--samples",
        "8",
        "--horizon",
        "2",
        "--quiet",
        match=r"condition \(8\) does not hold for gamma = 0\.001.*--allow-uncertified",
    )
    refused(capsys, "simulate", f, "--z0", "1,0,0,0,0,0", "--horizon", "1", match=r"condition \(8\) does not hold")
    rc, out, _ = cli(
        capsys, "evaluate", f, "--samples", "16", "--horizon", "5", "--quiet", "--json", "--allow-uncertified"
    )
    s = strict_json(out)
    assert rc == 0 and s["guarantee"]["holds"] is False and s["guarantee"]["status"] == "fails"
    assert s["decay_rate"]["mean"] > 0  # the simulation agrees: the state grows


def test_a_design_said_to_hold_decays_in_simulation(capsys):
    rc, out, _ = cli(capsys, "evaluate", "paper-21b", "--samples", "16", "--horizon", "10", "--quiet", "--json")
    s = strict_json(out)
    assert rc == 0 and s["guarantee"]["status"] == "holds"
    assert s["decay_rate"]["mean"] < 0 and s["status_counts"] == {"ok": 16}


def test_uncovered_schemes_print_no_guarantee(capsys):
    rc, out, _ = cli(
        capsys, "evaluate", "paper-21b", "--mode", "petc", "--h", "0.01", "--samples", "8", "--horizon", "1", "--quiet"
    )
    line = next(x for x in out.splitlines() if "guarantee:" in x)
    assert rc == 0 and "not covered" in line and "holds" not in line


def test_gamma_zero_is_not_certified():
    d = adversary_doc()
    d["trigger"] = {"gamma": 0.0, "eps1": 1.0, "T": 0.01}
    g = guarantee(load_design(d))
    assert g["status"] == "fails" and any("gamma > 0" in r for r in g["reasons"])
    assert np.isfinite(guarantee(load_design("paper-21b"), "periodic", 0.005)["margins"]["T"])


def test_the_search_is_cached_but_its_P_is_certified_again(tmp_path, monkeypatch):
    """A repeated run of a printed design reuses the P an earlier search found (no cvxpy import), and certifies it
    again in float64: a cache entry that does not certify is searched for anew."""
    import json as _json

    from jaxetc.design import guarantee as G
    from jaxetc.design import trigger

    monkeypatch.setenv("JAXETC_CACHE_DIR", str(tmp_path))
    calls = []
    real = trigger.certify
    monkeypatch.setattr(trigger, "certify", lambda d, *a, **k: calls.append(1) or real(d, *a, **k))
    d = load_design("paper-21b")
    first = guarantee(d)
    assert first["status"] == "holds" and calls == [1]
    again = guarantee(d)
    assert again["status"] == "holds" and calls == [1] and again["margins"] == first["margins"]
    entry = next((tmp_path / "guarantee").glob("*.json"))
    rec = _json.loads(entry.read_text())
    rec["P"] = (-np.asarray(rec["P"])).tolist()  # not positive definite: must not pass
    entry.write_text(_json.dumps(rec))
    third = guarantee(d)
    assert third["status"] == "holds" and calls == [1, 1]
    assert G._cached_P(d) is not None  # stored again


def test_an_edited_trigger_holds_the_same_with_the_cache(tmp_path, monkeypatch, paper_designs):
    """The document's P no longer certifies an edited trigger, a searched P does: the verdict is the same whether
    that P comes from the search or from its cache."""
    monkeypatch.setenv("JAXETC_CACHE_DIR", str(tmp_path))
    design = paper_designs[(1.0, 0.0, 0.0, 1e4)]
    doc = design.to_dict()
    doc["trigger"].update(gamma=design.gamma * 1.5, mu=(design.gamma * 1.5) ** 2, T=design.T / 2)  # looser: (8) holds
    first = guarantee(load_design(doc))
    again = guarantee(load_design(doc))
    assert first["status"] == again["status"] and first["reasons"] == again["reasons"]
    assert first["certificate"] in ("verified", "found")
