"""Triggering rules as plug-ins: a rule defined in this file (a class and a registration, no library file
touched) runs through monte_carlo, simulate and the command line; a user's quadratic form from the design
document runs at full speed, uncertified; the four rules of before keep their names (and rule (14) its former
one) and their one-line errors.

The cross-checks are exact: a rule whose forms are rule (14)'s for the same design must give rule (14)'s
transmissions bit for bit (the same kernel, the same arithmetic), so any difference is the plug-in's fault."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import scipy.linalg

import jaxetc
from jaxetc import rules
from jaxetc.cli import main
from jaxetc.rules import Rule
from jaxetc.rules.rule14 import rule14_form

from .helpers import cli, refused, strict_json, write

H = 3.0


@dataclasses.dataclass(frozen=True)
class RelativeOutput(Rule):
    """A user's rule: transmit when |e|^2 >= sigma^2 |y|^2, after a dwell time T (rule (14) with gamma = 1,
    eps1 = sigma^2): defined here, registered here."""

    kind = "relative_output"
    doc = "|e|^2 >= sigma^2 |y|^2 after the dwell time"
    sigma: float = 0.1

    @classmethod
    def from_trigger(cls, trigger, where, options):
        s = trigger.get("sigma", 0.1)
        if not (isinstance(s, int | float) and s > 0):
            raise jaxetc.InputError(f"{where}.sigma: expected a positive number, got {s!r}")
        return cls(sigma=float(s))

    @property
    def uses_dwell(self):
        return True

    def forms(self, design, cl, nz):
        nx = cl.A1.shape[0]
        Q = np.zeros((nz, nz))
        Q[:nx, :nx] = -(self.sigma**2) * cl.Cbar.T @ cl.Cbar
        Q[nx:, nx:] = np.eye(nz - nx)
        return [Q], [0.0]

    def default_step(self, design, T, lam):
        return min(2.5 * T, 0.15 / lam)


@pytest.fixture
def user_rule():
    rules.register(RelativeOutput)
    yield RelativeOutput
    rules.unregister(RelativeOutput.kind)


def test_a_rule_both_sampled_and_with_a_dwell_time_is_refused():
    """A plug-in that is sampled and has a dwell time (the built-in rules refuse T with h): the sampled kernel has
    no dwell time, so the simulator refuses it in one line rather than ignore its T (nominal and under a signal)."""

    @dataclasses.dataclass(frozen=True)
    class SampledWithDwell(RelativeOutput):
        kind = "sampled_with_dwell"

        @property
        def sampled(self):
            return True

    rules.register(SampledWithDwell)
    try:
        d = jaxetc.load_design("paper-21b").with_trigger(kind="sampled_with_dwell", sigma=0.5)
        for kw in ({}, {"disturbance": "gauss:std=1:hold=0.01"}):
            with pytest.raises(jaxetc.InputError, match="both sampled .* and has a dwell time"):
                jaxetc.simulate(d, [1, 0, 0, 0, 0, 0], horizon=0.1, **kw)
    finally:
        rules.unregister("sampled_with_dwell")


def _same_rows(a, b):
    for k in ("n_events", "t_first", "t_last", "iet_min", "iet_max", "status"):
        np.testing.assert_array_equal(a.rows[k], b.rows[k], err_msg=k)


def test_a_rule_defined_in_a_test_file_runs_everywhere(user_rule, tmp_path, capsys):
    base = jaxetc.load_design("paper-21b")
    sigma = float(np.sqrt(base.eps1)) / base.gamma  # |e|^2 >= sigma^2 |y|^2 is rule (14) divided by gamma^2
    doc = base.to_dict()
    doc["trigger"] = {"kind": "relative_output", "sigma": sigma, "T": base.T}
    ref_doc = base.to_dict()
    ref_doc["trigger"] = {"gamma": 1.0, "eps1": sigma**2, "T": base.T}  # the same forms, as rule (14)
    r = jaxetc.monte_carlo(doc, samples=32, horizon=H, seed=2)
    ref = jaxetc.monte_carlo(ref_doc, samples=32, horizon=H, seed=2)
    assert r.mode == "relative_output" and r.T == base.T
    _same_rows(r, ref)
    s = jaxetc.simulate(doc, [10, -10, 0, 0, 0, 0], horizon=H)
    np.testing.assert_array_equal(s.event_times, jaxetc.simulate(ref_doc, [10, -10, 0, 0, 0, 0], horizon=H).event_times)
    f = write(tmp_path / "user.json", doc)
    refused(capsys, "evaluate", f, "--samples", "8", "--horizon", "1", "--quiet", match="nothing certifies it")
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert "relative_output" in capsys.readouterr().out
    rc, out, _ = cli(
        capsys,
        "evaluate",
        f,
        "--samples",
        "32",
        "--horizon",
        H,
        "--seed",
        "2",
        "--quiet",
        "--json",
        "--allow-uncertified",
    )
    js = strict_json(out)
    assert rc == 0 and js["mode"] == "relative_output" and js["guarantee"]["status"] == "uncertified"
    assert js["tau_avg"] == ref.tau_avg
    refused(
        capsys,
        "evaluate",
        write(tmp_path / "bad.json", {**doc, "trigger": {**doc["trigger"], "sigma": -1}}),
        "--samples",
        "8",
        match=r"trigger\.sigma: expected a positive number",
    )


def test_quadratic_rule_from_the_document(tmp_path, capsys):
    base = jaxetc.load_design("paper-21b")
    cl = base.closed_loop
    nz = cl.A1.shape[0] + cl.B1.shape[1]
    Q = rule14_form(base, cl, nz)
    doc = base.to_dict()
    doc["trigger"] = {"kind": "quadratic", "Q": Q.tolist(), "T": base.T, "gamma": base.gamma, "eps1": base.eps1}
    r = jaxetc.monte_carlo(doc, samples=32, horizon=H, seed=4)
    ref = jaxetc.monte_carlo("paper-21b", samples=32, horizon=H, seed=4)
    _same_rows(r, ref)  # rule (14)'s own form: the same transmissions
    f = write(tmp_path / "q.json", doc)
    line = refused(capsys, "evaluate", f, "--samples", "8", "--horizon", "1", "--quiet", match="user's rule")
    assert "--allow-uncertified" in line
    rc, out, _ = cli(capsys, "evaluate", f, "--samples", "8", "--horizon", "1", "--quiet", "--allow-uncertified")
    assert rc == 0 and "UNCERTIFIED" in out
    # sampled: checked every h, as PETC with the same form
    sampled = {**doc, "trigger": {"kind": "quadratic", "Q": Q.tolist(), "h": 0.01}}
    rs = jaxetc.monte_carlo(sampled, samples=16, horizon=H, seed=4)
    petc = jaxetc.monte_carlo("paper-21b", mode="petc", h=0.01, samples=16, horizon=H, seed=4)
    _same_rows(rs, petc)


def test_quadratic_kmax_forces_a_sample():
    """`kmax` (ETCetera's): a transmission forced kmax periods after the last. A form that never fires transmits at
    exactly every kmax h; rule (14)'s form checked every h transmits as a plain NumPy loop over the samples says."""
    base = jaxetc.load_design("paper-21b")
    cl = base.closed_loop
    nz = cl.A1.shape[0] + cl.B1.shape[1]
    doc = base.to_dict()
    h, kmax = 0.01, 3
    doc["trigger"] = {"kind": "quadratic", "Q": (-np.eye(nz)).tolist(), "h": h, "kmax": kmax}
    r = jaxetc.simulate(doc, [3, 1, -2, 5, 0.5, -1], horizon=1.0)
    k = np.arange(1, r.n_events + 1) * kmax
    np.testing.assert_array_equal(r.event_times, k * h)  # t = k h, formed as the kernel forms it
    assert r.n_events == 100 // kmax
    # rule (14)'s form with kmax = 4: the reference loop
    Q = rule14_form(base, cl, nz)
    doc["trigger"] = {"kind": "quadratic", "Q": Q.tolist(), "h": h, "kmax": 4}
    z0 = np.array([10.0, -10, 0, 0, 0, 0])
    ours = jaxetc.simulate(doc, z0, horizon=3.0).event_times
    Phi = scipy.linalg.expm(cl.flow_matrix * h)
    z, last, ref = z0.copy(), 0, []
    for i in range(1, 301):
        z = Phi @ z
        if z @ Q @ z >= 0 or i - last >= 4:
            z[cl.A1.shape[0] :] = 0.0
            ref.append(i * h)
            last = i
    assert not any(b - a > 4 * h * (1 + 1e-9) for a, b in zip(ref, ref[1:]))  # never more than kmax h apart
    assert any(b - a < 3.5 * h for a, b in zip(ref, ref[1:]))  # and the form did fire before kmax at times
    np.testing.assert_allclose(ours, ref, rtol=0, atol=0)
    assert jaxetc.load_design(doc).trigger_dict()["kmax"] == 4


@pytest.mark.parametrize(
    "trigger, match",
    [
        ({"kind": "nonesuch"}, r"trigger\.kind: expected one of rule14, periodic, petc, decentralized, quadratic"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "kmax": 3}, r"trigger\.kmax: needs a sampling period h"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "h": 0.01, "kmax": -1}, r"trigger\.kmax"),
        ({"kind": "quadratic"}, r"trigger\.Q: missing"),
        ({"kind": "quadratic", "Q": [[1, 2], [3, 4]]}, r"trigger\.Q: expected a symmetric matrix"),
        ({"kind": "quadratic", "Q": np.eye(3).tolist()}, r"trigger\.Q: expected a 6 x 6 matrix over z = \(x, e\)"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "reset": [1, 0, 1]}, r"trigger\.reset: expected 2 values"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "reset": [1, 2]}, r"trigger\.reset: expected 0 or 1"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "offset": "a"}, r"trigger\.offset"),
        ({"kind": "quadratic", "Q": np.eye(6).tolist(), "T": 0.01, "h": 0.01}, r"not both"),
        ({"kind": "quadratic", "Q": [[float("nan")] * 6] * 6}, r"trigger\.Q"),
    ],
)
def test_bad_rules_are_one_line_errors(tmp_path, capsys, trigger, match):
    doc = jaxetc.load_design("paper-21b").to_dict()
    doc["trigger"] = trigger
    refused(
        capsys,
        "evaluate",
        write(tmp_path / "d.json", json.loads(json.dumps(doc).replace("NaN", "1e999"))),
        "--samples",
        "8",
        match=match,
    )


def test_rule14_keeps_its_former_name(capsys):
    rc, out, _ = cli(
        capsys, "evaluate", "paper-21b", "--mode", "continuous", "--samples", "8", "--horizon", "1", "--quiet", "--json"
    )
    assert rc == 0 and strict_json(out)["mode"] == "rule14"
    refused(capsys, "evaluate", "paper-21b", "--mode", "nonesuch", "--samples", "8", match=None)
    assert rules.canonical("continuous") == "rule14" and "continuous" not in rules.kinds()
    with pytest.raises(jaxetc.InputError, match="jaxetc's own"):
        rules.unregister("petc")


def test_a_subclass_of_a_built_in_rule_keeps_its_own_parameters(capsys):
    """The built-in rules refuse keys they do not take (`spec_keys`); a user's subclass with a parameter of its own is
    held to what it declares itself (nothing: not checked there), not to its base's `T` and `h`."""
    from jaxetc.rules.rule14 import Rule14

    @dataclasses.dataclass(frozen=True)
    class Scaled(Rule14):
        kind = "scaled14"
        aliases = ()  # rule (14)'s own are taken
        alpha: float = 1.0

    rules.register(Scaled)
    try:
        assert rules.parse_spec("scaled14:alpha=2", "--mode") == ("scaled14", {"alpha": 2.0})
        assert rules.own_spec_keys(Scaled) is None and rules.own_spec_keys(Rule14) == ("T", "h")
        with pytest.raises(jaxetc.InputError, match=r"the rule rule14 has no parameter 'alpha' \(expected T, h\)"):
            rules.parse_spec("rule14:alpha=2", "--mode")
    finally:
        rules.unregister("scaled14")
