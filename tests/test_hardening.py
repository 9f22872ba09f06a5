"""Hardening (issue 9): trustworthy under any input and on any machine, through the API and the CLI.

One section per class of failure of the issue:
1. silent wrong answers (feedthrough, discrete time, booleans, extreme initial sizes, uncertified designs,
   NaN in JSON, weights that differ by a factor, sweep rows);
2. bounded resources (sizes checked before anything is allocated or solved, step counts, Ctrl-C and SIGTERM,
   progress from the start);
3. tracebacks and panics (solver panics, overflow, malformed files, the last resort of `main`, warnings);
4. outputs (atomic files and folders, devices, FIFOs, directories and links, --force, the umask).

The CLI runs in this process (`jaxetc.cli.main(argv)`, captured by capsys) except where a process is the
point (signals, a kill, memory limits, a closed pipe).
"""

import hashlib
import json
import math
import os
import re
import signal
import stat
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import jaxetc
from jaxetc import checks
from jaxetc.examples import paper_design

from .helpers import PLANT, cli, design_doc, event_time_bound, refused, strict_json, write

U = np.finfo(float).eps / 2  # unit roundoff of float64
Z0 = [3.0, 1.0, -2.0, 5.0, 0.5, -1.0]


UNSTABLE = {
    "plant": PLANT,
    "controller": {"A": [[-1, 0], [0, -1]], "B": [[0], [0]], "C": [[0, 0]]},
    "trigger": {"gamma": 10, "eps1": 0.1, "T": 0.001},
}


# ------------------------------------------------------------------------------------------------
# 1. silent wrong answers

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
    assert r.status != "ok" or abs(r.cost_ratio - ref.cost_ratio) <= 1e-12 * ref.cost_ratio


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


def _spawn(argv, cwd, env=None):
    env = {**os.environ, **(env or {})}
    return subprocess.Popen(
        [sys.executable, "-m", "jaxetc", *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )


def _wait_for(p, predicate, timeout):
    """Read the process's stderr until `predicate(text)` holds; return the text so far."""
    os.set_blocking(p.stderr.fileno(), False)
    text, t0 = b"", time.time()
    while time.time() - t0 < timeout and p.poll() is None:
        chunk = p.stderr.read()
        if chunk:
            text += chunk
            if predicate(text.decode(errors="replace")):
                break
        time.sleep(0.05)
    return text.decode(errors="replace")


def _children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _busy(pid):
    """Alive and not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _stop_and_check(p, sig, code, seen, children=()):
    t0 = time.time()
    p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail("did not stop within 30 s")
    took = time.time() - t0
    err = seen + err.decode(errors="replace")
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and "|" not in ln]
    assert p.returncode == code, (p.returncode, err[-2000:])
    assert took < 5.0, took
    # one line; an evaluate --out adds where its chunks are and that rerunning resumes
    assert [ln.split(";")[0] for ln in lines] == [
        "jaxetc: interrupted" if sig == signal.SIGINT else "jaxetc: terminated"
    ], err[-2000:]
    time.sleep(1.0)
    assert not [c for c in children if _busy(c)], "worker processes left running"


@pytest.mark.parametrize("sig,code,when", [(signal.SIGINT, 130, "compiling"), (signal.SIGTERM, 143, "running")])
def test_signals_stop_an_evaluation_within_seconds(tmp_path, sig, code, when):
    """SIGINT while XLA compiles (a fresh compilation cache; it used to crash at exit with a segmentation fault),
    SIGTERM while the kernel runs: exit 130 / 143 within seconds, one line, nothing left behind."""
    fresh = {"JAXETC_CACHE_DIR": str(tmp_path / "cache")} if when == "compiling" else {}
    p = _spawn(["evaluate", "paper-21a", "--samples", "200000", "--horizon", "20", "--out", "ev"], tmp_path, env=fresh)
    running = re.compile(r"\|\s*(?!0\.00/)[\d.]+k?/200k")  # conditions done: the kernel runs
    seen = _wait_for(
        p,
        (lambda t: "compiling the kernel" in t) if when == "compiling" else (lambda t: running.search(t) is not None),
        120,
    )
    assert p.poll() is None, seen
    _stop_and_check(p, sig, code, seen)
    assert not (tmp_path / "ev").exists()  # the old set (none) is kept; the staging folder stays for a resume


def test_sigint_stops_a_sweep_and_its_workers(tmp_path):
    p = _spawn(
        [
            "sweep",
            "donkers2012",
            "--grid",
            "1,0,0,{1e-2..1e4:8}",
            "--samples",
            "200",
            "--horizon",
            "10",
            "--workers",
            "2",
            "--out",
            "sw",
        ],
        tmp_path,
    )
    t0, kids = time.time(), []
    seen = ""
    while time.time() - t0 < 60 and len(kids) < 2 and p.poll() is None:
        seen += _wait_for(p, lambda t: True, 0.5)
        kids = [c for c in _children(p.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text(errors="replace")]
    assert len(kids) == 2, seen
    time.sleep(2.0)  # the workers are busy with their first points
    _stop_and_check(p, signal.SIGINT, 130, seen, kids)


def test_signal_during_imports_is_held_then_raised(monkeypatch):
    """A signal that lands while jaxlib or cvxpy initialise is held and raised once the imports are done (an
    exception in the middle of a C extension's initialisation crashed the interpreter)."""
    import importlib

    from jaxetc import cli as C

    done = []

    def slow_import(name):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(100):  # bytecode runs: the handler would have fired in here
            time.sleep(0.001)
        done.append(name)

    monkeypatch.setattr(importlib, "import_module", slow_import)
    with pytest.raises(KeyboardInterrupt):
        C.shielded_import("a", "b")
    assert done == ["a", "b"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_signal_swallowed_by_a_gc_callback_is_delivered_again():
    """JAX registers a garbage-collector callback: a Ctrl-C whose handler runs inside it is "ignored" (printed
    as an unraisable exception, with a traceback, and the run went on). `main` delivers it again."""
    from jaxetc import cli as C

    class Unraisable:
        exc_value = KeyboardInterrupt()

    C._redeliver(Unraisable())
    with pytest.raises(KeyboardInterrupt):
        for _ in range(200):
            time.sleep(0.01)
    C._redeliver(type("U", (), {"exc_value": ValueError("x")})())  # anything else: nothing, silently


def test_interrupt_in_process_returns_130(monkeypatch, capsys):
    from jaxetc.cli import design as D

    def interrupted(a):
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "cmd_design", interrupted)
    rc, out, err = cli(capsys, "design", "donkers2012")
    assert rc == 130 and err.strip() == "jaxetc: interrupted"


def test_progress_from_the_start(capsys):
    rc, out, err = cli(capsys, "evaluate", "paper-21a", "--samples", "20", "--horizon", "0.2")
    assert rc == 0 and "compiling the kernel" in err and "20 conditions" in err


def test_a_status_is_cleared_when_the_bar_moves(capsys):
    """ "compiling the kernel" stayed on the bar for the whole first chunk (seconds to minutes of running)."""
    from jaxetc.progress import Progress

    bar = Progress(10, "x")
    bar.status("compiling the kernel")
    bar.update_to(0)  # a slice that finished no condition yet
    assert bar.bar.postfix == "compiling the kernel"
    bar.update_to(3)
    assert not bar.bar.postfix
    bar.close()
    assert "compiling the kernel" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# 3. tracebacks and panics


class PanicException(BaseException):
    """What a Rust panic in Clarabel arrives as (pyo3's PanicException derives from BaseException)."""


def test_solver_panic_is_a_one_line_error(monkeypatch, capsys):
    import cvxpy as cp

    def panic(self, *a, **k):
        raise PanicException("attempt to subtract with overflow\nnote: run with RUST_BACKTRACE=1")

    p = jaxetc.donkers2012()
    jaxetc.codesign(p, (1, 1, 1, 1))  # the cached problem now holds this solve's values
    monkeypatch.setattr(cp.Problem, "solve", panic)
    # not the previous solve's values passed off as this one's (a certified design for other weights)
    with pytest.raises(jaxetc.SolverError, match="PanicException: attempt to subtract with overflow") as e:
        jaxetc.codesign(p, (1, 0, 0, 1e4))
    assert "\n" not in str(e.value)
    refused(capsys, "design", "donkers2012", match="Clarabel did not return a solution .*PanicException")
    refused(capsys, "emulate", "donkers2012", "--controller", "paper-21a", match="PanicException")


@pytest.mark.parametrize(
    "argv",
    [
        ["design", "donkers2012", "--time-scale", "1e-12"],
        ["design", "donkers2012", "--time-scale", "1e12"],
        ["emulate", "donkers2012", "--controller", "paper-21a", "--time-scale", "1e-12"],
        ["emulate", "donkers2012", "--controller", "paper-21a", "--eps1", "1e-12", "--time-scale", "1e-12"],
        ["design", "donkers2012", "--time-scale", "1e-13"],
    ],
)
def test_extreme_time_scales_are_one_line_errors(capsys, argv):
    refused(capsys, *argv)


def test_plant_entries_that_overflow_the_working_frame(tmp_path, capsys):
    p = {"A": [[0, 1e300], [-1e300, 1e300]], "B": [[0], [1e300]], "C": [[1e300, 1e300]]}
    refused(capsys, "design", write(tmp_path / "p.json", p))  # not "Plant.A: expected finite entries"
    from jaxetc.design.trigger import working_plant

    with pytest.raises(jaxetc.InputError, match="overflow float64 once balanced"):
        working_plant(jaxetc.Plant(p["A"], p["B"], p["C"]), np.array([2.0**600, 1.0]), 1.0)


def test_huge_gamma_T_or_period_are_one_line_errors(tmp_path, capsys):
    for trig, match in (
        ({"gamma": 1e300, "eps1": 0.03}, r"trigger\.gamma"),
        ({"T": 1e300}, r"trigger\.T: the flow over the dwell time .* overflows float64"),
        ({"kind": "petc", "h": 1e300}, r"trigger\.h: the flow over a step of 1e\+300 s overflows float64"),
    ):
        doc = write(tmp_path / "d.json", design_doc(**trig))
        refused(capsys, "simulate", doc, "--z0", "1,0,0,0,0,0", "--horizon", "1", "--allow-uncertified", match=match)
    refused(capsys, "simulate", "paper-21a", "--mode", "petc", "--h", "1e300", "--z0", "1,0,0,0,0,0", match="--h")
    refused(capsys, "evaluate", "paper-21a", "--mode", "periodic", "--h", "1e300", "--allow-uncertified", match="--h")


def test_api_huge_sampling_period_is_an_input_error():
    from jaxetc.sim.system import HybridSystem

    with pytest.raises(jaxetc.InputError):
        HybridSystem.from_design(jaxetc.load_design("paper-21a"), mode="petc", h=1e300)


def _z0_files(tmp):
    np.save(tmp / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp / "3d.npy", np.ones((2, 6, 1)))
    np.save(tmp / "none.npy", np.ones((0, 6)))
    np.save(tmp / "ok.npy", np.ones((2, 6)))
    (tmp / "trunc.npy").write_bytes((tmp / "ok.npy").read_bytes()[:60])
    files = {
        "empty.csv": "",
        "blank.csv": "\n\n",
        "header.csv": "a,b,c,d,e,f\n1,2,3,4,5,6\n",
        "nan.csv": "1,2,3,4,5,nan\n",
        "ragged.csv": "1,2,3,4,5,6\n1,2\n",
        "cols.csv": "1,2,3\n",
        "bool.csv": "true,false,1,1,1,1\n",
    }
    for k, v in files.items():
        (tmp / k).write_text(v)
    return list(files) + ["obj.npy", "3d.npy", "none.npy", "trunc.npy", "missing.csv", "."]


def test_z0_file_errors_name_the_argument(tmp_path, capsys):
    for name in _z0_files(tmp_path):
        refused(
            capsys,
            "evaluate",
            "paper-21a",
            "--z0-file",
            tmp_path / name,
            "--horizon",
            "0.5",
            "--quiet",
            match="^jaxetc: error: --z0-file: ",
        )


@pytest.mark.parametrize("content", ["{bad", "[1, 2]", "", None])
def test_malformed_sweep_json_in_the_output_folder(tmp_path, capsys, content):
    d = tmp_path / "sw"
    d.mkdir()
    if content is None:
        (d / "sweep.json").mkdir()
    else:
        (d / "sweep.json").write_text(content)
    refused(
        capsys,
        "sweep",
        "donkers2012",
        "--weights",
        "1,1,1,1",
        "--out",
        d,
        "--quiet",
        match=r"--out: .*sweep\.json is not a sweep's description",
    )


@pytest.mark.parametrize(
    "exc",
    [
        KeyError("x"),
        RuntimeError("two\nlines"),
        PanicException("rust"),
        RecursionError(),
        MemoryError(),
        ZeroDivisionError("float division by zero"),
        OverflowError("big"),
    ],
)
def test_main_catches_what_escapes_in_one_line(monkeypatch, capsys, exc):
    from jaxetc.cli import design as D

    def boom(a):
        raise exc

    monkeypatch.setattr(D, "cmd_design", boom)
    refused(capsys, "design", "donkers2012")


def test_warnings_are_not_leaked_and_filters_are_restored(monkeypatch, capsys):
    from jaxetc.cli import design as D

    def noisy(a):
        warnings.warn("a library's warning", stacklevel=1)
        np.log(np.zeros(1))  # NumPy: divide by zero
        return 0

    monkeypatch.setattr(D, "cmd_design", noisy)
    before = list(warnings.filters)
    rc, out, err = cli(capsys, "design", "donkers2012")
    assert rc == 0 and err == ""
    assert warnings.filters == before


def test_closed_pipe_is_silent(tmp_path):
    p = subprocess.Popen(
        [sys.executable, "-m", "jaxetc", "simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--json"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    p.stdout.read(10)
    p.stdout.close()  # `| head -c 10`
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    assert p.returncode == 141 and err == "", err


def test_negative_numbers_are_values_not_options(capsys):
    from jaxetc.cli import build_parser

    a = build_parser().parse_args(["tune", "paper-21a", "--max-decay-rate", "-1e-2"])
    assert a.max_decay_rate == -0.01
    rc, out, err = cli(capsys, "simulate", "paper-21a", "--z0", "-1,0.5e-3,-.5,0,0,0", "--horizon", "0.1", "--json")
    assert rc == 0 and strict_json(out)["n_events"] > 0
    refused(capsys, "simulate", "paper-21a", "--z0", "-x", match="--z0: expected one argument")


# ------------------------------------------------------------------------------------------------
# 4. outputs


def _tree(root):
    """Every path under `root` with its kind, mode, size and content hash (links as their target)."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        st = os.lstat(p)
        if stat.S_ISLNK(st.st_mode):
            out[str(p)] = ("link", os.readlink(p))
        elif stat.S_ISREG(st.st_mode):
            out[str(p)] = ("file", st.st_mode, hashlib.sha256(p.read_bytes()).hexdigest())
        else:
            out[str(p)] = (stat.S_IFMT(st.st_mode), st.st_mode)
    return out


def _targets(tmp):
    os.mkfifo(tmp / "fifo")
    (tmp / "dir").mkdir()
    (tmp / "file.txt").write_text("keep me")
    os.symlink("/dev/null", tmp / "to_null")
    return tmp


FILE_OPTIONS = [
    ["design", "donkers2012", "--out"],
    ["emulate", "donkers2012", "--controller", "paper-21a", "--out"],
    ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--plot"],
    ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--csv"],
    ["tune", "paper-21a", "--samples", "4", "--eps1-grid", "rel:1:1:1", "--out"],
    ["tune", "paper-21a", "--samples", "4", "--eps1-grid", "rel:1:1:1", "--plot"],
]


@pytest.mark.parametrize("argv", FILE_OPTIONS)
def test_only_regular_files_are_replaced(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(_targets(tmp_path))
    before = _tree(tmp_path)
    for target, match in (
        ("/dev/null", "where jaxetc creates or replaces nothing"),
        ("fifo", "not a regular file"),
        ("dir", "is a directory"),
        ("dir/", "a directory path"),
        ("", "empty string"),
        ("nodir/x", "does not exist"),
        ("to_null", "/dev"),
        ("file.txt", "exists already"),
    ):
        for force in ([], ["--force"]):
            if target == "file.txt" and force:
                continue
            refused(capsys, *argv, target, *force, match=match)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "paper-21a", "--samples", "4", "--horizon", "0.1", "--quiet", "--out"],
        ["sweep", "donkers2012", "--weights", "1,1,1,1", "--samples", "4", "--horizon", "0.1", "--quiet", "--out"],
    ],
)
def test_output_folders_refuse_what_is_not_theirs(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(_targets(tmp_path))
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    before = _tree(tmp_path)
    for target, match in (
        ("/dev/null", r"/dev"),
        ("fifo", "not a directory"),
        ("file.txt", "not a directory"),
        ("", "empty string"),
        ("nodir/x", "does not exist"),
        ("foreign", "did not write"),
    ):
        refused(capsys, *argv, target, "--force", match=match)
    assert _tree(tmp_path) == before


def test_an_output_folder_of_another_command_is_not_replaced_without_force(tmp_path, capsys):
    """`evaluate --out` commits its set by swapping the folder whole: a sweep's folder (jaxetc's, but holding
    none of evaluate's names) was replaced, its results deleted, without --force."""
    d = tmp_path / "S"
    d.mkdir()
    (d / ".jaxetc.json").write_text('{"jaxetc": "output folder", "command": "sweep"}\n')
    (d / "sweep.csv").write_text("point\n")
    before = _tree(tmp_path)
    refused(
        capsys,
        "evaluate",
        "paper-21a",
        "--samples",
        "4",
        "--horizon",
        "0.1",
        "--quiet",
        "--out",
        d,
        match=r"already holds sweep\.csv; pass --force",
    )
    assert _tree(tmp_path) == before


def test_the_current_folder_is_not_an_output_folder(tmp_path, monkeypatch, capsys):
    """`evaluate --out .` ran the whole evaluation, then failed to swap the folder it was in ("Device or resource
    busy") and left `..jaxetc-partial` behind."""
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    for target in (".", "./", "..", tmp_path / "here"):
        refused(
            capsys,
            "evaluate",
            "paper-21a",
            "--samples",
            "4",
            "--horizon",
            "0.1",
            "--quiet",
            "--out",
            target,
            match="is the current folder or one above it",
        )
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["here"]


def test_a_link_is_written_through_not_replaced(tmp_path, capsys):
    """A rename onto a symbolic link replaces the link: `--csv /dev/stdout --force` turned /dev/stdout into a
    regular file. The file a link names is written, and the link stays."""
    target = tmp_path / "real.csv"
    target.write_text("old")
    os.symlink(target, tmp_path / "link.csv")
    refused(
        capsys,
        "simulate",
        "paper-21a",
        "--z0",
        "1,0,0,0,0,0",
        "--horizon",
        "0.1",
        "--csv",
        tmp_path / "link.csv",
        match="real.csv exists already",
    )
    rc, out, err = cli(
        capsys,
        "simulate",
        "paper-21a",
        "--z0",
        "1,0,0,0,0,0",
        "--horizon",
        "0.1",
        "--csv",
        tmp_path / "link.csv",
        "--force",
    )
    assert rc == 0, err
    assert os.path.islink(tmp_path / "link.csv") and target.read_text().startswith("t,transmission")
    # a linked output folder: the link stays, the set lands in its target
    (tmp_path / "realdir").mkdir()
    os.symlink(tmp_path / "realdir", tmp_path / "linkdir")
    for force in ([], ["--force"]):
        rc, out, err = cli(
            capsys,
            "evaluate",
            "paper-21a",
            "--samples",
            "4",
            "--horizon",
            "0.1",
            "--quiet",
            "--out",
            tmp_path / "linkdir",
            *force,
        )
        assert rc == 0, err
        assert os.path.islink(tmp_path / "linkdir") and (tmp_path / "realdir" / "summary.json").is_file()
    assert not list(tmp_path.glob(".*jaxetc*"))


def test_force_checks_the_path_actually_written(tmp_path, capsys):
    (tmp_path / "t_tune.png").write_text("old plot")
    refused(
        capsys,
        "tune",
        "paper-21a",
        "--samples",
        "4",
        "--eps1-grid",
        "rel:1:1:1",
        "--out",
        tmp_path / "t.json",
        match=r"--plot: .*t_tune\.png exists already",
    )
    assert not (tmp_path / "t.json").exists()
    rc, out, err = cli(
        capsys, "simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--plot", tmp_path / "fig"
    )
    assert rc == 0, err
    assert (tmp_path / "fig").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # exactly the path given, a PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig", "t_tune.png"]


def test_outputs_keep_the_umask_mode(tmp_path, capsys):
    old = os.umask(0o027)
    try:
        assert (
            cli(
                capsys,
                "simulate",
                "paper-21a",
                "--z0",
                "1,0,0,0,0,0",
                "--horizon",
                "0.1",
                "--csv",
                tmp_path / "c.csv",
                "--plot",
                tmp_path / "p.png",
            )[0]
            == 0
        )
        assert (
            cli(
                capsys,
                "evaluate",
                "paper-21a",
                "--samples",
                "4",
                "--horizon",
                "0.1",
                "--quiet",
                "--out",
                tmp_path / "ev",
            )[0]
            == 0
        )
    finally:
        os.umask(old)
    for p in [tmp_path / "c.csv", tmp_path / "p.png", *(tmp_path / "ev").iterdir()]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o640, p


def test_an_interrupted_write_leaves_the_old_file(tmp_path):
    from jaxetc import outputs

    f = tmp_path / "x.json"
    f.write_text("old")

    def half(fh):
        fh.write(b"new, half of it")
        raise KeyboardInterrupt

    for path in (f, tmp_path / "new.json"):
        with pytest.raises(KeyboardInterrupt):
            outputs._atomic(path, half)
    assert f.read_text() == "old" and not (tmp_path / "new.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]  # no temporary file left


def test_a_killed_evaluate_keeps_the_old_set_and_resumes(tmp_path, monkeypatch, capsys):
    args = ["evaluate", "paper-21a", "--horizon", "2", "--out", "ev", "--quiet"]
    monkeypatch.chdir(tmp_path)
    if True:
        assert cli(capsys, *args[:-3], "--samples", "8", "--out", "ev", "--quiet")[0] == 0
        old = _tree(tmp_path / "ev")
        big = args + ["--samples", "3000", "--chunk-size", "500", "--force"]
        p = subprocess.Popen(
            [sys.executable, "-m", "jaxetc", *big], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        chunks = tmp_path / ".ev.jaxetc-partial" / "chunks"
        t0 = time.time()
        while time.time() - t0 < 120 and not list(chunks.glob("chunk_*.npz")) and p.poll() is None:
            time.sleep(0.05)
        p.kill()
        p.wait()
        assert p.returncode == -signal.SIGKILL
        assert _tree(tmp_path / "ev") == old  # the old set, whole
        done = len(list(chunks.glob("chunk_*.npz")))
        assert done >= 1
        rc, out, err = cli(capsys, *big, "--json")
        s = strict_json(out)
        assert rc == 0 and s["samples"] == 3000 and s["resumed_chunks"] >= done
        assert not (tmp_path / ".ev.jaxetc-partial").exists()
        assert len((tmp_path / "ev" / "per_ic.csv").read_text().splitlines()) == 3001


@pytest.mark.parametrize("bar", [False, True])
def test_a_swallowed_interrupt_still_ends_the_process(bar):
    """The watchdog of `jaxetc.cli`: a Ctrl-C caught on its way (here by the command itself, as a library's
    callback could) still ends the process, with one line and exit 130, within WATCHDOG_S seconds; on a line
    of its own where a progress bar was on the screen (a CI run saw it glued to the bar's line)."""
    from jaxetc.cli import WATCHDOG_S

    script = textwrap.dedent(f"""
        import sys, time
        import jaxetc.cli.design as D
        def swallow(a):
            if {bar}:  # the bar's line is the last on the screen, with no newline after it
                from jaxetc.progress import Progress
                bars = [Progress(10, "work")]
                bars[0].status("compiling the kernel")
            else:
                print("ready", file=sys.stderr, flush=True)
            while True:
                try:
                    time.sleep(100)
                except KeyboardInterrupt:
                    pass
        D.cmd_design = swallow
        from jaxetc.cli import main
        sys.argv = ["jaxetc", "design", "donkers2012"]
        sys.exit(main())
    """)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen = _wait_for(p, lambda t: ("compiling the kernel]" if bar else "ready") in t, 60)
    assert p.poll() is None, seen
    t0 = time.time()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=WATCHDOG_S + 30)
    took = time.time() - t0
    assert p.returncode == 130 and took < WATCHDOG_S + 2.0, (p.returncode, took)
    if bar:
        err = seen.encode() + err
        lines = [ln for ln in err.decode().replace("\r", "\n").splitlines() if ln.strip() and "|" not in ln]
        assert lines == ["jaxetc: interrupted"], err
        return
    assert err.decode().strip().splitlines() == ["jaxetc: interrupted"]
