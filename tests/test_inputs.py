"""Bad input gets a clear one-line error, through the API and the CLI; no answer is silently wrong (feedthrough,
discrete time, booleans, extreme initial sizes, uncertified designs, NaN in JSON, weights that differ by a factor,
sweep rows); sizes are checked before anything is allocated or solved; messages name what is expected (exclusive
options, the number of weights, the API argument misused); and a seeded fuzz of malformed documents and arguments."""

import copy
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import jaxetc
from jaxetc import checks
from jaxetc.cli import main
from jaxetc.examples import paper_design

from .helpers import CONT_RTOL, COST_RTOL, PLANT, cli, design_doc, event_time_bound, refused, strict_json, write

U = np.finfo(float).eps / 2  # unit roundoff of float64
Z0 = [3.0, 1.0, -2.0, 5.0, 0.5, -1.0]

UNSTABLE = {
    "plant": PLANT,
    "controller": {"A": [[-1, 0], [0, -1]], "B": [[0], [0]], "C": [[0, 0]]},
    "trigger": {"gamma": 10, "eps1": 0.1, "T": 0.001},
}


GOOD = dict(A=[[0, 1], [-2, 3]], B=[[0], [1]], C=[[-1, 4]])


@pytest.mark.parametrize(
    "A,B,C,match",
    [
        ([[0, 1, 2], [1, 2, 3]], [[0], [1]], [[1, 0, 0]], "square"),
        ([[0, 1], [-2, 3]], [[0], [1], [2]], [[-1, 4]], "Plant.B"),
        ([[0, 1], [-2, 3]], [[0], [1]], [[-1, 4, 5]], "Plant.C"),
        ([[0, np.nan], [-2, 3]], [[0], [1]], [[-1, 4]], "finite"),
        ([[0, np.inf], [-2, 3]], [[0], [1]], [[-1, 4]], "finite"),
        ([[0, 1j], [-2, 3]], [[0], [1]], [[-1, 4]], "complex"),
        ([["a", "b"], ["c", "d"]], [[0], [1]], [[-1, 4]], "real"),
        ([[]], [[0], [1]], [[-1, 4]], "empty|non-empty"),
        ([0, 1], [[0], [1]], [[-1, 4]], "2-D"),
        ([[0, 1], [2]], [[0], [1]], [[-1, 4]], "ragged|real"),
    ],
)
def test_plant_validation(A, B, C, match):
    with pytest.raises(jaxetc.InputError, match=match):
        jaxetc.Plant(A, B, C)


def test_not_stabilisable_names_eigenvalue():
    p = jaxetc.Plant([[1.0, 0.0], [0.0, -1.0]], [[0.0], [1.0]], [[1.0, 1.0]])
    with pytest.raises(jaxetc.NotStabilizableError, match=r"not stabilisable.*eigenvalue 1"):
        jaxetc.codesign(p)


def test_not_detectable_names_eigenvalue():
    p = jaxetc.Plant([[2.0, 0.0], [0.0, -1.0]], [[1.0], [1.0]], [[0.0, 1.0]])
    with pytest.raises(jaxetc.NotStabilizableError, match=r"not detectable.*eigenvalue 2"):
        jaxetc.codesign(p)


@pytest.mark.parametrize("w", [(-1, 1, 1, 1), (0, 0, 0, 0), (1, 1), (1, float("nan"), 1, 1), ("a", 1, 1)])
def test_bad_weights(w, paper_plant):
    with pytest.raises(jaxetc.InputError, match="weights"):
        jaxetc.codesign(paper_plant, w)


def test_controller_of_wrong_order(paper_plant):
    c = jaxetc.Controller([[-1.0]], [[1.0]], [[1.0]])
    with pytest.raises(jaxetc.InputError, match="order 2"):
        jaxetc.emulate(paper_plant, c)


def test_state_space_objects_are_accepted():
    class SS:  # what python-control's StateSpace looks like
        A = np.array(GOOD["A"], float)
        B = np.array(GOOD["B"], float)
        C = np.array(GOOD["C"], float)
        D = np.zeros((1, 1))

    p = jaxetc.Plant(SS())
    assert p.n == 2
    SS.D = np.ones((1, 1))
    with pytest.raises(jaxetc.InputError, match="nonzero D"):
        jaxetc.Plant(SS())


def run_cli(args, tmp_path):
    """Run the CLI in a subprocess: checks the exit code and that no traceback is printed."""
    r = subprocess.run([sys.executable, "-m", "jaxetc", *args], capture_output=True, text=True, cwd=tmp_path)
    return r


@pytest.mark.parametrize(
    "plant,args,match",
    [
        ({"A": [[0, 1]], "B": [[0]], "C": [[1]]}, [], "square"),
        ({"A": [[0, 1], [-2, 3]], "B": [[0], [1]]}, [], "'A', 'B', 'C'"),
        (GOOD, ["--weights", "1,-1,1,1"], "weights"),
        (GOOD, ["--weights", "0,0,0,0"], "weights"),
        (GOOD, ["--weights", "1,x"], "--weights"),
        (GOOD, ["--time-scale", "-1"], "time-scale"),
        ({"A": [[1, 0], [0, -1]], "B": [[0], [1]], "C": [[1, 1]]}, [], "stabilisable"),
    ],
)
def test_cli_design_errors(tmp_path, plant, args, match):
    f = tmp_path / "plant.json"
    f.write_text(json.dumps(plant))
    r = run_cli(["design", str(f), *args], tmp_path)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert match in r.stderr


def test_cli_not_json_and_missing(tmp_path):
    f = tmp_path / "p.json"
    f.write_text("{not json")
    for arg in (str(f), str(tmp_path / "missing.json"), "no-such-example"):
        r = run_cli(["design", arg], tmp_path)
        assert r.returncode != 0 and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_design_json_and_out_is_not_overwritten(tmp_path):
    out = tmp_path / "d.json"
    r = run_cli(["design", "donkers2012", "--weights", "1,0,0,1e4", "--json", "--out", str(out)], tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["certificate"]["certified"] is True
    assert json.loads(out.read_text()) == doc
    before = out.read_text()
    r = run_cli(["design", "donkers2012", "--out", str(out)], tmp_path)
    assert r.returncode != 0 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert out.read_text() == before
    # emulate reads the design document's controller
    r = run_cli(["emulate", "donkers2012", "--controller", str(out), "--eps1", "2.4", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    e = json.loads(r.stdout)
    assert e["method"] == "emulation" and e["certificate"]["certified"]
    assert e["trigger"]["mu"] < doc["trigger"]["mu"]
    # the readable summaries, for every kind of design document
    for args in (["emulate", "donkers2012", "--controller", str(out)], ["design", "donkers2012", "--polish"]):
        r = run_cli(args, tmp_path)
        assert r.returncode == 0 and "CERTIFIED" in r.stdout and "Traceback" not in r.stderr, r.stderr
    r = run_cli(["emulate", "donkers2012", "--controller", str(out), "--time-scale", "auto"], tmp_path)
    assert r.returncode != 0 and "--time-scale" in r.stderr and "Traceback" not in r.stderr


def test_cli_emulate_wrong_order(tmp_path):
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"A": [[-1]], "B": [[1]], "C": [[1]]}))
    r = run_cli(["emulate", "donkers2012", "--controller", str(c)], tmp_path)
    assert r.returncode != 0 and "order 2" in r.stderr and "Traceback" not in r.stderr


def test_main_in_process_returns_nonzero(capsys):
    assert main(["design", "donkers2012", "--weights", "1,1"]) != 0
    assert main(["design"]) != 0
    err = capsys.readouterr().err
    assert "Traceback" not in err


def test_emulation_weights_and_eps1_are_exclusive(capsys):
    refused(
        capsys,
        "emulate",
        "donkers2012",
        "--controller",
        "paper-21b",
        "--emulation-weights",
        "1,1",
        "--eps1",
        "1",
        match=r"--emulation-weights: not with --eps1",
    )


def test_weights_message_names_three_or_four(capsys):
    refused(
        capsys, "design", "donkers2012", "--weights", "1,2", match=r"expected 3 or 4 numbers \(l1,l2,l3\[,l4\]\), got 2"
    )
    refused(
        capsys,
        "emulate",
        "donkers2012",
        "--controller",
        "paper-21b",
        "--emulation-weights",
        "1,2,3",
        match=r"expected 2 numbers",
    )


def test_api_misuse_names_the_argument():
    import pytest

    import jaxetc

    cases = [
        (lambda: jaxetc.monte_carlo(None, samples=4, horizon=0.1), r"^design: expected a Design"),
        (lambda: jaxetc.simulate([], [1, 0, 0, 0, 0, 0]), r"^design: expected .* got list"),
        (lambda: jaxetc.emulate(jaxetc.donkers2012(), None), r"^controller: expected a Controller"),
        (lambda: jaxetc.codesign(None), r"^plant: expected a Plant"),
        (lambda: jaxetc.monte_carlo("paper-21b", samples=4, horizon=0.1, store=123), r"^store: expected a folder"),
    ]
    for call, match in cases:
        with pytest.raises(jaxetc.InputError, match=match):
            call()


# ------------------------------------------------------------------------------------------------
# What answers could be silently wrong, and which sizes are refused before anything is built (issue 9)


BAD_PLANT_FIELDS = [
    ({"D": [[1]]}, r"\.D: a nonzero feedthrough"),
    ({"D": 0.5}, r"\.D: a nonzero feedthrough"),
    ({"D": float("nan")}, r"\.D: expected a finite number"),
    ({"D": [[0, 0]]}, r"\.D: expected a 1 x 1 matrix"),
    ({"D": [[False]]}, r"\.D: .*booleans"),
    ({"D": False}, r"\.D: "),
    ({"dt": 0.1}, r"\.dt: a discrete-time system"),
    ({"dt": True}, r"\.dt: a discrete-time system"),
    ({"dt": False}, r"\.dt: a discrete-time system"),
    ({"dt": "0"}, r"\.dt: a discrete-time system"),
    ({"A": [[0, True], [-2, 3]]}, r"\.A: .*booleans"),
    ({"B": [[False], [True]]}, r"\.B: .*booleans"),
    ({"C": [[-1, 4]] * (checks.MAX_IO + 1)}, r"outputs, above the supported maximum"),
]


@pytest.mark.parametrize("fields,match", BAD_PLANT_FIELDS)
def test_plant_feedthrough_discrete_time_and_booleans_are_refused_everywhere(tmp_path, capsys, fields, match):
    plant = {**PLANT, **fields}
    f = write(tmp_path / "p.json", json.dumps(plant).replace("NaN", "NaN"))
    refused(capsys, "design", f, match=match)  # a plant file
    doc = write(tmp_path / "d.json", {**design_doc(), "plant": plant})
    refused(capsys, "simulate", doc, "--z0", "1,0,0,0,0,0", match=match)  # a design document's plant
    with pytest.raises(jaxetc.InputError, match=match):  # the API
        jaxetc.load_plant(plant)
    if "C" not in fields:  # the controller section of a document, and --controller
        ctrl = {**paper_design("paper-21a")["controller"], **fields}
        refused(
            capsys,
            "simulate",
            write(tmp_path / "c.json", {**design_doc(), "controller": ctrl}),
            "--z0",
            "1,0,0,0,0,0",
            match=match,
        )
        refused(capsys, "emulate", "donkers2012", "--controller", write(tmp_path / "k.json", ctrl), match=match)


@pytest.mark.parametrize("fields", [{"D": 0}, {"D": [[0]]}, {"D": [[0.0]], "dt": 0}, {"dt": None}, {"dt": 0.0}])
def test_zero_feedthrough_in_continuous_time_is_accepted(fields):
    p = jaxetc.load_plant({**PLANT, **fields})
    np.testing.assert_array_equal(p.A, jaxetc.donkers2012().A)


class StateSpace:
    """What python-control's StateSpace looks like to jaxetc: A, B, C, D and dt attributes."""

    def __init__(self, **kw):
        p = jaxetc.donkers2012()
        self.A, self.B, self.C, self.D, self.dt = p.A.copy(), p.B.copy(), p.C.copy(), np.zeros((1, 1)), 0
        for k, v in kw.items():
            setattr(self, k, v)


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(D=np.ones((1, 1))), "nonzero D"),
        (dict(D=np.array([[np.nan]])), r"\.D: expected finite"),
        (dict(D=np.zeros((2, 3))), r"\.D: expected a 1 x 1"),
        (dict(D=np.array([[False]])), r"\.D: .*booleans"),
        (dict(dt=0.1), r"\.dt: a discrete-time"),
        (dict(dt=True), r"\.dt: a discrete-time"),
        (dict(dt=False), r"\.dt: a discrete-time"),
        (dict(dt=float("nan")), r"\.dt: a discrete-time"),
        (dict(A=np.array([[True, False], [False, True]])), r"\.A: .*booleans"),
    ],
)
def test_state_space_objects_are_refused_unless_continuous_without_feedthrough(kw, match):
    bad = StateSpace(**kw)
    for call in (
        lambda: jaxetc.codesign(bad),
        lambda: jaxetc.Plant(bad),
        lambda: jaxetc.load_plant(bad),
        lambda: jaxetc.emulate(jaxetc.donkers2012(), StateSpace(**{**kw, "B": np.ones((2, 1))})),
    ):
        with pytest.raises(jaxetc.InputError, match=match) as e:
            call()
        assert len(str(e.value).splitlines()) == 1


def test_state_space_object_codesigns_like_the_plant():
    for dt in (0, None, 0.0):
        d = jaxetc.codesign(StateSpace(dt=dt, D=0 if dt is None else np.zeros((1, 1))))
        assert d.certified
    ref = jaxetc.codesign(jaxetc.donkers2012())
    assert d.mu == ref.mu and d.T == ref.T  # the same matrices: the same problem, the same solution


def test_extreme_initial_sizes_give_the_same_transmissions():
    """The loop is homogeneous and the simulator renormalises by powers of two: a power-of-two size gives the
    same normalised state bit for bit, hence the same event times exactly; 1e-300 and 1e300 (rounded entries)
    within the bound of two runs' localisation errors. What overflows is said by the status."""
    d = jaxetc.load_design("paper-21b")
    z = np.array(Z0)
    ref = jaxetc.simulate(d, z, horizon=2.0)
    assert ref.status == "ok" and ref.n_events > 50
    for s in (2.0**-996, 2.0**996):
        r = jaxetc.simulate(d, s * z, horizon=2.0)
        np.testing.assert_array_equal(r.event_times, ref.event_times)
        # the decay rate is a difference of logarithms, each with its log-scale (k ln 2) added: rounding only
        assert abs(r.decay_rate - ref.decay_rate) <= 8 * U * (996 * math.log(2) + 50) / 1.0
    big = jaxetc.simulate(d, 2.0**996 * z, horizon=2.0)
    assert big.status.startswith("cost beyond float64") and big.cost == math.inf
    assert strict_json(jaxetc.outputs.dumps(big.to_dict()))["cost"] is None
    for s in (1e-300, 1e300):
        r = jaxetc.simulate(d, s * z, horizon=2.0)
        assert r.n_events == ref.n_events
        assert np.all(np.abs(r.event_times - ref.event_times) <= event_time_bound(ref.event_times))
    # a Monte Carlo run: the ball scaled by a power of two gives the same points scaled exactly
    a = jaxetc.monte_carlo(d, samples=64, radius=1.0, horizon=1.0, seed=3)
    for radius in (2.0**-990, 2.0**990):
        b = jaxetc.monte_carlo(d, samples=64, radius=radius, horizon=1.0, seed=3)
        np.testing.assert_array_equal(b.n_events, a.n_events)
        np.testing.assert_array_equal(b.t_last, a.t_last)
        assert b.tau_avg == a.tau_avg and b.tau_min == a.tau_min
    assert set(b.status_counts) == {
        "cost beyond float64 at this initial size (reported as inf); transmissions unaffected"
    }


def test_cli_extreme_sizes_say_what_overflows(capsys):
    z = ",".join(repr(1e300 * v) for v in Z0)
    rc, out, err = cli(capsys, "simulate", "paper-21b", "--z0", z, "--horizon", "1", "--json")
    assert rc == 1 and err == ""  # not "ok": the status says what overflowed
    d = strict_json(out)
    assert d["status"].startswith("cost beyond float64") and d["cost"] is None and d["n_events"] > 0
    rc, out, err = cli(
        capsys, "evaluate", "paper-21b", "--samples", "16", "--radius", "1e300", "--horizon", "1", "--json", "--quiet"
    )
    s = strict_json(out)
    assert rc == 0 and "ok" not in s["status_counts"] and math.isfinite(s["tau_avg"])


def test_cost_of_a_tiny_initial_condition_does_not_underflow_silently():
    d = jaxetc.load_design("paper-21b")
    ref = jaxetc.simulate(d, Z0, horizon=1.0)
    r = jaxetc.simulate(d, 2.0**-996 * np.array(Z0), horizon=1.0)
    # each within the cost's contract against the reference (COST_RTOL), and their continuous baselines within theirs
    assert r.status != "ok" or abs(r.cost_ratio - ref.cost_ratio) <= 2 * (COST_RTOL + CONT_RTOL) * ref.cost_ratio


def test_decentralized_rule_refuses_sizes_its_squares_overflow(capsys):
    z = ",".join(repr(1e155 * v) for v in Z0)
    refused(
        capsys,
        "simulate",
        "paper-21a",
        "--mode",
        "decentralized",
        "--z0",
        z,
        match=r"--z0: initial size .* above 1e\+150",
    )
    refused(
        capsys, "evaluate", "paper-21a", "--mode", "decentralized", "--radius", "1e200", match="--radius: initial size"
    )
    refused(
        capsys,
        "simulate",
        "paper-21a",
        "--mode",
        "decentralized",
        "--dtype",
        "float32",
        "--z0",
        "1e19,0,0,0,0,0",
        match="overflows float32",
    )
    # homogeneous schemes take any finite size
    rc, out, _ = cli(
        capsys, "simulate", "paper-21a", "--mode", "petc", "--h", "0.005", "--z0", z, "--horizon", "0.5", "--json"
    )
    assert strict_json(out)["n_events"] > 0


def test_api_decentralized_huge_state_is_refused():
    with pytest.raises(jaxetc.InputError):
        jaxetc.simulate(jaxetc.load_design("paper-21a"), 1e200 * np.array(Z0), mode="decentralized", horizon=0.5)
    # in a batch, the condition that overflows is flagged, the others are simulated
    from jaxetc.status import STATUS

    r = jaxetc.monte_carlo("paper-21a", z0=np.array([Z0, 1e200 * np.array(Z0)]), mode="decentralized", horizon=0.5)
    assert STATUS[int(r.status[0])] == "ok" and STATUS[int(r.status[1])] == "non-finite state"
    assert r.n_events[0] > 0


@pytest.mark.parametrize(
    "cmd",
    [
        ["simulate", "--z0", "1,0,0,0,0,0", "--horizon", "0.5"],
        ["evaluate", "--samples", "8", "--horizon", "0.5", "--quiet"],
        ["tune", "--samples", "8", "--horizon", "0.5", "--eps1-grid", "rel:1:1:1", "--quiet"],
    ],
)
def test_uncertified_designs_are_refused_unless_allowed(tmp_path, capsys, cmd):
    unstable = write(tmp_path / "u.json", UNSTABLE)
    for doc, why in (("paper-19", r"T = 0\.0114 is not in \(0, MASP"), (unstable, "closed loop is not stable")):
        line = refused(capsys, cmd[0], doc, *cmd[1:], match=why)
        assert "--allow-uncertified" in line
    if cmd[0] == "tune":  # tune re-certifies every trigger of (8): the unstable loop has none
        refused(capsys, *cmd[:1], unstable, *cmd[1:], "--allow-uncertified", match="not stable")
        return
    rc, out, err = cli(capsys, cmd[0], "paper-19", *cmd[1:], "--allow-uncertified", "--json")
    g = strict_json(out)["guarantee"]
    assert rc == 0 and g["holds"] is False and any("MASP" in r for r in g["reasons"])


def test_json_outputs_hold_null_not_nan(capsys):
    # a horizon shorter than two transmissions: no inter-transmission time
    rc, out, _ = cli(capsys, "evaluate", "paper-21a", "--samples", "16", "--horizon", "0.015", "--json", "--quiet")
    s = strict_json(out)
    assert rc == 0 and s["tau_avg"] is None and s["tau_min"] is None and s["tau_avg_ci"] == [None, None]
    assert isinstance(s["cost"], dict) and math.isfinite(s["cost"]["mean"])  # the figure, not a flag
    rc, out, _ = cli(capsys, "simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.005", "--json")
    d = strict_json(out)
    assert d["n_events"] == 0 and d["inter_event_times"] == []
    rc, out, _ = cli(
        capsys,
        "tune",
        "paper-21a",
        "--samples",
        "8",
        "--horizon",
        "0.015",
        "--eps1-grid",
        "rel:1:1:1",
        "--criterion",
        "T",
        "--json",
        "--quiet",
    )
    assert rc == 0 and strict_json(out)["rows"][0]["tau_avg"] is None
    # ranking by tau_avg needs an average: refused rather than an arbitrary choice
    refused(
        capsys,
        "tune",
        "paper-21a",
        "--samples",
        "8",
        "--horizon",
        "0.015",
        "--eps1-grid",
        "rel:0.1:10:3",
        "--quiet",
        match="tau_avg is undefined",
    )


def test_sweep_row_is_never_certified_beside_an_error(monkeypatch):
    from jaxetc.stats import driver
    from jaxetc.studies import sweep as S

    opts = {"samples": 8, "radius": 25.0, "horizon": 0.5, "seed": 0, "polish": False, "cost_q": None, "cost_r": None}
    args = (jaxetc.donkers2012().to_dict(), (1.0, 1.0, 1.0, 1.0), 1.0, opts, 0, "k")
    for exc in (RuntimeError("boom"), jaxetc.InputError("bad")):

        def fail(*a, exc=exc, **k):
            raise exc

        monkeypatch.setattr(driver, "monte_carlo", fail)
        row = S._point(args)
        assert row["certified"] is False and row["tau_avg"] == "" and row["reason"]
    monkeypatch.undo()
    row = S._point(({**args[0]}, args[1], 1.0, {**opts, "horizon": 0.015}, 0, "k"))
    assert row["certified"] is True and math.isnan(row["tau_avg"]) and "fewer than two transmissions" in row["reason"]


def test_weights_that_differ_by_a_factor_give_the_same_design():
    p = jaxetc.donkers2012()
    ref = jaxetc.codesign(p, (1, 1, 1, 1))
    for k in (1e-6, 1e6):  # the same problem: identical data for the solver, identical solution
        d = jaxetc.codesign(p, (k, k, k, k))
        assert d.lmi["mu"] == ref.lmi["mu"] and d.T == ref.T and d.lmi["status"] == "optimal"
    d = jaxetc.codesign(p, (1e9, 1, 1, 1))  # a large ratio still solves (it said "infeasible")
    assert d.certified and d.lmi["status"] == "optimal"


def test_infeasibility_at_unequal_weights_is_checked_with_equal_ones(monkeypatch):
    import cvxpy as cp

    from jaxetc.design import lmi

    p = jaxetc.donkers2012()
    calls = []
    real = lmi._solve

    def flaky(prob, what):  # "infeasible" at the first weights, the truth at equal ones
        calls.append(what)
        return cp.INFEASIBLE if len(calls) == 1 else real(prob, what)

    monkeypatch.setattr(lmi, "_solve", flaky)
    with pytest.raises(jaxetc.SolverError, match="numerical failure at these weights"):
        jaxetc.codesign(p, (1, 0, 0, 1e4))
    monkeypatch.setattr(lmi, "_solve", lambda prob, what: cp.INFEASIBLE)  # infeasible at every weight: the truth
    with pytest.raises(jaxetc.InfeasibleError, match="infeasible"):
        jaxetc.codesign(p, (1, 0, 0, 1e4))


BAD_DOCS = [
    (dict(trigger={"gamma": 1e300, "eps1": 0.03, "T": 1e-5}), r"trigger\.gamma: expected a number of at most 1e\+150"),
    (dict(trigger={"mu": 1.7e308, "eps1": 0.03}), r"trigger\.mu: expected a number of at most"),
    (dict(trigger={"gamma": 135.8, "mu": 1.0, "eps1": 0.03, "T": 0.0113}), r"mu = 1\.0 is not gamma\^2"),
    (dict(trigger={"gamma": True, "eps1": 0.03, "T": 0.0113}), r"trigger\.gamma: expected a number"),
    (dict(trigger={"gamma": 135.8, "eps1": 0.03, "T": "0.0113"}), r"trigger\.T: expected a number"),
    (dict(trigger={"gamma": 135.8, "eps1": 0.03, "T": 0.0113, "kind": "periodic", "h": True}), r"trigger\.h: expected"),
    (dict(trigger={"gamma": 135.8, "eps1": 0.03, "T": 0.0113, "kind": "petc", "h": "0.01"}), r"trigger\.h: expected"),
    (dict(trigger={"kind": "decentralized", "sigma": "0.1,0.2"}), r"trigger\.sigma: expected"),
    (dict(trigger={"kind": "decentralized", "eps": [True]}), r"trigger\.eps: expected"),
    (dict(trigger={"kind": "decentralized", "sigma": [-1, 0.1]}), r"trigger\.sigma: expected"),
    (dict(certificate="yes"), r"\.certificate: expected an object"),
    (dict(certificate={"certified": "yes"}), r"certificate\.certified: expected true or false"),
    (dict(lmi=5), r"\.lmi: expected an object"),
    (dict(info=[1]), r"\.info: expected an object"),
    (dict(method=5), r"\.method: expected a string"),
    (dict(cost={"Q": [[True, 0], [0, 1]]}), r"cost\.Q: .*booleans"),
]


@pytest.mark.parametrize("fields,match", BAD_DOCS)
def test_design_document_fields_are_checked_where_they_are_read(tmp_path, capsys, fields, match):
    doc = {**paper_design("paper-21a"), **fields}
    with pytest.raises(jaxetc.InputError, match=match):
        jaxetc.load_design(doc)
    refused(
        capsys, "simulate", write(tmp_path / "d.json", doc), "--z0", "1,0,0,0,0,0", "--allow-uncertified", match=match
    )


def test_shipped_design_names_work_as_controller(capsys):
    rc, out, err = cli(capsys, "emulate", "donkers2012", "--controller", "paper-21a", "--eps1", "1e-3", "--json")
    assert rc == 0 and strict_json(out)["certificate"]["certified"] is True
    # and the infeasibility names the user's eps1, not the working frame's
    refused(capsys, "emulate", "donkers2012", "--controller", "paper-21a", "--eps1", "1e300", match=r"eps1 = 1e\+300")


# ------------------------------------------------------------------------------------------------
# 2. bounded resources


def test_plant_order_is_refused_before_anything_is_built(tmp_path, capsys):
    n = 200
    big = {"A": np.zeros((n, n)).tolist(), "B": np.ones((n, 1)).tolist(), "C": np.ones((1, n)).tolist()}
    t0 = time.perf_counter()
    with pytest.raises(jaxetc.InputError, match=f"order {n} is above .* {checks.MAX_ORDER}"):
        jaxetc.codesign(big)
    assert time.perf_counter() - t0 < 2.0  # nothing was solved (the LMIs of 200 states took minutes and 12 GB)
    f = write(tmp_path / "big.json", big)
    refused(capsys, "design", f, match="order 200")
    wide = {**PLANT, "B": [[0] * 100_000, [1] * 100_000]}
    refused(capsys, "design", write(tmp_path / "wide.json", wide), match="100000 inputs, above the supported maximum")


def test_plant_order_is_refused_within_a_small_memory_limit(tmp_path):
    """In a process limited to 1 GiB of address space, and quickly: the refusal comes before any import of the
    solver or the simulator."""
    n = 200
    f = write(
        tmp_path / "big.json", {"A": np.eye(n).tolist(), "B": np.ones((n, 1)).tolist(), "C": np.ones((1, n)).tolist()}
    )

    code = (
        "import resource, runpy, sys; resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30)); "
        "sys.argv = ['jaxetc', 'design', sys.argv[1]]; runpy.run_module('jaxetc', run_name='__main__')"
    )
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, f], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "order 200 is above" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert time.perf_counter() - t0 < 20


@pytest.mark.parametrize(
    "argv,match",
    [
        (["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--max-events", "1e12"], "--max-events.*at most 1,000,000"),
        (["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--max-events", "1e9"], "--max-events.*at most"),
        (["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--max-steps", "1e12"], "--max-steps.*at most"),
        (["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--dt", "1e-300"], "--dt: .* points on the grid"),
        (["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--dt", "1e-4"], r"--dt: 2e\+05 points .* at most 100,000"),
        (["evaluate", "paper-21a", "--first-events", "-1"], "--first-events.*>= 0"),
        (["evaluate", "paper-21a", "--first-events", "1e8"], "--first-events.*at most"),
        (["evaluate", "paper-21a", "--samples", "1e300"], "--samples.*at most"),
        (["evaluate", "paper-21a", "--chunk-size", "1e30"], "--chunk-size.*at most"),
        (
            ["evaluate", "paper-21a", "--samples", "1e5", "--first-events", "1e6", "--out", "ev", "--quiet"],
            "first_events: .* GiB",
        ),
        (["evaluate", "paper-21a", "--horizon", "1e9", "--out", "ev", "--quiet"], "steps of the simulator"),
        (["tune", "paper-21a", "--eps1-grid", "log:1e-3:1:1e8"], "--eps1-grid N.*at most 100,000"),
        (["tune", "paper-21a", "--eps1-grid", "rel:1:1:1e8"], "--eps1-grid N.*at most"),
        (["tune", "paper-21a", "--samples", "1e300"], "--samples.*at most"),
        (["sweep", "donkers2012", "--grid", "1,0,0,{1e-2..1e4:1e8}"], "--grid N.*at most"),
        (["sweep", "donkers2012", "--weights", "1,1,1,1", "--workers", "1e9"], "--workers.*at most"),
    ],
)
def test_sizes_are_validated_before_anything_is_allocated(tmp_path, monkeypatch, capsys, argv, match):
    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    refused(capsys, *argv, match=match)
    assert time.perf_counter() - t0 < 10.0
    assert list(tmp_path.iterdir()) == []


def test_samples_beyond_memory_are_refused_with_an_estimate(capsys):
    t0 = time.perf_counter()
    refused(
        capsys,
        "evaluate",
        "paper-21a",
        "--samples",
        "1e9",
        "--horizon",
        "1",
        "--quiet",
        match=r"1,000,000,000 conditions need about [\d.]+ GiB .*evaluate --out DIR",
    )
    with pytest.raises(jaxetc.InputError, match="GiB"):
        jaxetc.monte_carlo("paper-21a", samples=10**9, horizon=1.0)
    with pytest.raises(jaxetc.InputError, match="first_events"):
        jaxetc.monte_carlo("paper-21a", samples=10**5, horizon=1.0, first_events=10**6, keep_rows=False)
    assert time.perf_counter() - t0 < 30.0  # refused, not run


@pytest.mark.parametrize(
    "kw",
    [
        dict(horizon=1e300),
        dict(horizon=1e9),
        dict(horizon=20.0, h=1e-300),
        dict(horizon=1e300, mode="periodic"),
        dict(horizon=20.0, mode="petc", h=1e-12),
    ],
)
def test_step_counts_are_bounded(kw, capsys):
    d = jaxetc.load_design("paper-21a")
    t0 = time.perf_counter()
    with pytest.raises(jaxetc.InputError, match=r"steps of the simulator per condition.*at most 1e\+09"):
        jaxetc.simulate(d, [1, 0, 0, 0, 0, 0], **kw)
    with pytest.raises(jaxetc.InputError, match="steps of the simulator"):
        jaxetc.monte_carlo(d, samples=4, **kw)
    argv = ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", repr(kw["horizon"])]
    argv += ["--mode", kw["mode"]] if "mode" in kw else []
    argv += ["--h", repr(kw["h"])] if "h" in kw else []
    refused(capsys, *argv, match="steps of the simulator")
    assert time.perf_counter() - t0 < 10.0


def test_sweep_api_checks_its_points_before_running(monkeypatch):
    from jaxetc.studies import sweep as S

    monkeypatch.setattr(S, "_point", lambda a: pytest.fail("a point ran"))
    p = jaxetc.donkers2012()
    with pytest.raises(jaxetc.InputError, match="at most 100,000 points"):
        S.sweep(p, [(1, 1, 1, 1)] * (checks.MAX_GRID + 1))
    with pytest.raises(jaxetc.InputError, match=r"weights_list\[1\]"):
        S.sweep(p, [(1, 1, 1, 1), (-1, 1, 1, 1)])
    with pytest.raises(jaxetc.InputError, match="weights_list"):
        S.sweep(p, "1,1,1,1")
    with pytest.raises(jaxetc.InputError, match="at most"):
        S.parse_weights(grid="1,0,0,{1e-2..1e4:1e8}")


# ------------------------------------------------------------------------------------------------
# 3. a short fuzz test of the command line (issue 9): seeded random malformed documents and arguments.
#
# Every case is malformed by construction (a mutation chosen among those the documents' and options' checks
# must refuse), so each must give: exit code 2, exactly one line on stderr, no traceback, nothing on stdout, and
# no file of the working folder created, changed or removed. The cases run in this process
# (`jaxetc.cli.main`, captured at the file-descriptor level); a few of them again as processes.
# (test_fuzz.py's PLANT, unused by its cases and the same as tests.helpers.PLANT, is not repeated here.)

SEED = 20261214
N_DOCUMENTS = 36
N_ARGUMENTS = 36
N_PROCESSES = 4

NAN, INF = float("nan"), float("inf")

# values that no matrix field accepts
BAD_MATRICES = [
    [[True]],
    "A",
    5,
    [],
    [[]],
    [[1, 2], [3]],
    [[None, 0], [0, 0]],
    [["1", "0"], ["0", "1"]],
    [[INF, 0], [0, 1]],
    [[NAN, 0], [0, 1]],
    {"a": 1},
    [[[1]]],
    None,
]
# values that no number field of a trigger accepts (gamma, eps1 and T are numbers; eps1 > 0; gamma, T >= 0)
BAD_NUMBERS = [True, False, "1", None, -1.0, NAN, INF, [], {}, [1.0]]
MUTATIONS = {
    # where -> (values, the commands that read that part of a design document)
    "plant.A": (BAD_MATRICES + [[[1, 2, 3]]], "plant"),
    "plant.B": (BAD_MATRICES + [[[0], [1], [2]]], "plant"),
    "plant.C": (BAD_MATRICES + [[[1, 2, 3]]], "plant"),
    "plant.D": ([[[1]], 0.5, [[0, 0]], [[True]], "0", NAN], "plant"),
    "plant.dt": ([0.1, True, False, "0", NAN, -1], "plant"),
    "plant.E": ([[[1]]], "plant"),
    "controller.A": (BAD_MATRICES + [[[1]]], "controller"),
    "controller.B": (BAD_MATRICES, "controller"),
    "controller.C": (BAD_MATRICES, "controller"),
    "controller.D": ([[[2]], 1.0], "controller"),
    "controller.dt": ([0.5, True], "controller"),
    "trigger.gamma": (BAD_NUMBERS + [1e301], "trigger"),
    "trigger.eps1": (BAD_NUMBERS + [0.0], "trigger"),
    "trigger.T": (BAD_NUMBERS, "trigger"),
    "trigger.mu": ([1.0, -1.0, True, "x"], "trigger"),
    "trigger.kind": (["x", 3, True, None, ""], "trigger"),
    "trigger.h": ([0.0, -1.0, True, "0.1", NAN, []], "trigger-h"),
    "trigger.sigma": (["0.1", [True], [-1.0], [1, 2, 3], {}], "trigger-dh"),
    "cost": (
        ["x", 5, {"Q": -1.0}, {"Q": [[1, 2], [3, 4]]}, {"Z": 1}, {"R": [[True]]}, {"Q": [[1, 0], [0, NAN]]}],
        "trigger",
    ),
    "certificate": (["x", 5, [], {"certified": "yes"}, {}], "trigger"),
    "lmi": ([5, "x", []], "trigger"),
    "method": ([5, None, []], "trigger"),
}
DELETIONS = [
    ("plant", "plant"),
    ("plant.A", "plant"),
    ("controller", "controller"),
    ("controller.C", "controller"),
    ("trigger", "trigger"),
    ("trigger.eps1", "trigger"),
    ("trigger.gamma", "trigger"),
]
# whole-file corruptions, refused by every reader
CORRUPT = [
    b"",
    b"{",
    b"[1, 2, 3]",
    b"42",
    b'"a string"',
    b"null",
    b"\xff\xfe\x00garbage",
    b"[" * 100_000,
    b'{"plant": 1e999999}',
    b'{"plant": {"A": [[0, 1], [-2, 3]]}}',
]

ARGS_FOR = {  # the commands that read each part of a design document, with their other (valid) arguments
    "plant": [
        ["design", "{doc}"],
        ["sweep", "{doc}", "--weights", "1,1,1,1", "--samples", "4", "--quiet", "--out", "sw"],
        ["simulate", "{doc}", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
    ],
    "controller": [
        ["emulate", "donkers2012", "--controller", "{doc}"],
        ["evaluate", "{doc}", "--samples", "4", "--horizon", "0.1", "--quiet"],
    ],
    "trigger": [
        ["simulate", "{doc}", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
        ["evaluate", "{doc}", "--samples", "4", "--horizon", "0.1", "--quiet", "--out", "ev"],
        ["tune", "{doc}", "--samples", "4", "--horizon", "0.1", "--eps1-grid", "rel:1:1:1", "--quiet"],
    ],
}

BASE = {
    "design": ["design", "donkers2012"],
    "emulate": ["emulate", "donkers2012", "--controller", "paper-21a"],
    "simulate": ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
    "evaluate": ["evaluate", "paper-21a", "--samples", "4", "--horizon", "0.1", "--quiet"],
    "tune": ["tune", "paper-21a", "--samples", "4", "--horizon", "0.1", "--eps1-grid", "rel:1:1:1", "--quiet"],
    "sweep": [
        "sweep",
        "donkers2012",
        "--weights",
        "1,1,1,1",
        "--samples",
        "4",
        "--horizon",
        "0.1",
        "--quiet",
        "--out",
        "sw",
    ],
}
POSITIVE = ["0", "-1", "-0.0", "nan", "inf", "-inf", "abc", "", "1e400", "0x10", "1,2", "true", "--", "1e-400"]
INTEGER = ["0", "-1", "1.5", "1e30", "abc", "", "nan", "inf", "1e400", "2**10", "1__0.5", "--"]
OPTIONS = {  # option -> (its bad values, the commands that have it)
    "--horizon": (POSITIVE, ["simulate", "evaluate", "tune", "sweep"]),
    "--h": (POSITIVE, ["simulate", "evaluate"]),
    "--radius": (POSITIVE, ["evaluate", "tune", "sweep"]),
    "--dt": (POSITIVE, ["simulate"]),
    "--max-cost-ratio": (POSITIVE, ["tune"]),
    "--eps1": (POSITIVE, ["emulate"]),
    "--samples": (INTEGER + ["1e300"], ["evaluate", "tune", "sweep"]),
    "--max-events": (INTEGER + ["1e12"], ["simulate"]),
    "--max-steps": (INTEGER + ["1e12"], ["simulate", "evaluate"]),
    "--first-events": ([x for x in INTEGER if x != "0"] + ["1e8"], ["evaluate"]),
    "--lanes": (INTEGER, ["evaluate"]),
    "--chunk-size": (INTEGER, ["evaluate"]),
    "--devices": (INTEGER + ["99"], ["evaluate"]),
    "--seed": ([x for x in INTEGER if x != "0"] + ["1e19"], ["evaluate", "tune", "sweep"]),
    "--workers": (INTEGER + ["1e9"], ["sweep"]),
    "--mode": (["foo", "", "CONTINUOUS", "petc "], ["simulate", "evaluate"]),
    "--dtype": (["float16", "int", ""], ["simulate", "evaluate"]),
    "--criterion": (["x", "tau"], ["tune"]),
    "--weights": (["1,-1,1,1", "0,0,0,0", "1,1", "a,b,c,d", "nan,1,1,1", "1e13,1,1,1", "1,1,1,1,1", ""], ["design"]),
    "--emulation-weights": (["1", "-1,1", "0,0", "a,1", "inf,1"], ["emulate"]),
    "--time-scale": (["0", "-1", "1e13", "1e-13", "abc", "nan"], ["design", "emulate"]),
    "--t-safety": (["0", "1", "2", "-0.5", "nan"], ["design", "emulate"]),
    "--dh-sigma": (["-1", "1,2,3", "a", "nan", ""], ["simulate", "evaluate"]),
    "--dh-eps": (["-1", "1,2,3", "inf"], ["simulate", "evaluate"]),
    "--z0": (["1,2", "a,b,c,d,e,f", "nan,0,0,0,0,0", "", "1,0,0,0,0,inf", "1e400,0,0,0,0,0"], ["simulate"]),
    "--eps1-grid": (["log:1:2", "rel:0:1:3", "x", "log:1:2:0", "log:1:2:1e9", ",,", "-1,2"], ["tune"]),
    "--grid": (["{1..2}", "1,0,0,{0..1:3}", "1,0,0,{1..2:0}", "1,0,0,1", "{1..2:2},{1..2:2},1,1"], ["sweep"]),
    "--time-scales": (["0", "auto", "1e13", "a", ",,"], ["sweep"]),
    "--cost-q": (["-1", "nan", "inf", "x"], ["simulate", "evaluate", "tune", "sweep"]),
    "--out": (["/dev/null", "", "dir/", "nodir/x", "fifo", "dir"], ["design", "emulate", "tune"]),
    "--out ": (["/dev/null", "", "nodir/x", "fifo", "empty.csv", "foreign"], ["evaluate", "sweep"]),  # a folder
    "--plot": (["/dev/null", "dir/", "fifo", "dir"], ["simulate", "tune"]),
    "--csv": (["/dev/null", "fifo", "dir"], ["simulate"]),
    "--z0-file": (["", "missing.csv", "dir", "empty.csv"], ["evaluate"]),
    "--cluster": (["bogus", "local:0", "local:x", "tcp://"], ["evaluate"]),
}


def _set(doc, where, value):
    *keys, last = where.split(".")
    d = doc
    for k in keys:
        d = d[k]
    d[last] = value


def _delete(doc, where):
    *keys, last = where.split(".")
    d = doc
    for k in keys:
        d = d[k]
    del d[last]


def documents(rng):
    """(bytes of a malformed document, the commands that must refuse it), N_DOCUMENTS of them."""
    cases = []
    where = sorted(MUTATIONS)
    while len(cases) < N_DOCUMENTS:
        r = rng.random()
        doc = paper_design("paper-21a")
        if r < 0.7:
            w = where[rng.integers(len(where))]
            values, part = MUTATIONS[w]
            value = values[rng.integers(len(values))]
            if part == "trigger-h":
                doc["trigger"]["kind"] = "petc"
                part = "trigger"
            elif part == "trigger-dh":
                doc["trigger"] = {"kind": "decentralized"}
                part = "trigger"
            _set(doc, w, copy.deepcopy(value))
            text = json.dumps(doc).encode()
        elif r < 0.85:
            w, part = DELETIONS[rng.integers(len(DELETIONS))]
            _delete(doc, w)
            text = json.dumps(doc).encode()
        else:
            text, part = CORRUPT[rng.integers(len(CORRUPT))], "any"
            if rng.random() < 0.3:  # a truncated document
                full = json.dumps(doc).encode()
                text, part = full[: int(rng.integers(1, len(full) - 1))], "any"
        pool = [a for p in ARGS_FOR for a in ARGS_FOR[p]] if part == "any" else ARGS_FOR[part]
        argv = pool[rng.integers(len(pool))]
        cases.append((text, argv, f"{part}: {text[:80]!r}"))
    return cases


def arguments(rng):
    """(argv with one malformed option, description), N_ARGUMENTS of them."""
    cases = []
    names = sorted(OPTIONS)
    while len(cases) < N_ARGUMENTS:
        opt = names[rng.integers(len(names))]
        values, commands = OPTIONS[opt]
        value = values[rng.integers(len(values))]
        cmd = commands[rng.integers(len(commands))]
        argv = list(BASE[cmd])
        if opt.strip() in ("--out", "--plot", "--csv"):
            argv += [opt.strip(), value, "--force"]
        else:
            argv += [opt, value]  # given twice (--z0, --horizon, --out): the last one counts
        cases.append((argv, f"{opt} {value!r} ({cmd})"))
    return cases


def _snapshot(root):
    out = {}
    for p in sorted(Path(root).rglob("*"), key=str):
        st = os.lstat(p)
        out[str(p.relative_to(root))] = (
            st.st_mode,
            st.st_size,
            st.st_mtime_ns,
            hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_fifo() else None,
        )
    return out


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "dir").mkdir()
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("not jaxetc's")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _check(rc, out, err, what):
    lines = err.strip().splitlines()
    assert rc == 2, f"{what}: exit {rc}\n{err[-800:]}"
    assert len(lines) == 1 and lines[0].startswith("jaxetc: error: "), f"{what}: stderr {err[-800:]!r}"
    assert "Traceback" not in err and "Exception ignored" not in err, what
    assert out == "", f"{what}: stdout {out[:300]!r}"


def test_fuzz_malformed_documents_and_arguments(workdir, capfd):
    rng = np.random.default_rng(SEED)
    cases = []
    for i, (text, argv, what) in enumerate(documents(rng)):
        name = f"doc{i}.json"
        (workdir / name).write_bytes(text)
        cases.append(([a.replace("{doc}", name) for a in argv], f"document {what} -> {argv[0]}"))
    cases += arguments(rng)
    before = _snapshot(workdir)
    for argv, what in cases:
        rc = main(argv)
        out, err = capfd.readouterr()
        _check(rc, out, err, f"{what}: jaxetc {' '.join(argv)}")
        assert _snapshot(workdir) == before, f"{what}: the working folder changed"
    # a few of them as processes: the whole path from the console script, interpreter exit included
    for k in rng.choice(len(cases), N_PROCESSES, replace=False):
        argv, what = cases[int(k)]
        r = subprocess.run(
            [sys.executable, "-m", "jaxetc", *argv], cwd=workdir, capture_output=True, text=True, timeout=120
        )
        _check(r.returncode, r.stdout, r.stderr, f"{what} (process)")
    assert _snapshot(workdir) == before
