"""`optimize` (issue 12): the design search with the simulator in the loop, and its CLI.

The studies here are small (a few dozen trials of 40 initial conditions) so that the file runs in
about two minutes; the target study of the issue runs under `-m slow` (and in experiments/optimize_target.py).
"""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import jaxetc
from jaxetc.cli import main
from jaxetc.design.guarantee import guarantee
from jaxetc.design.trigger import BACKOFF
from jaxetc.studies import optimize as O

from .helpers import LMI_GAP, U

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(samples=40, horizon=20.0)  # one kernel shape for all the studies of this file


def _url(path):
    return "sqlite:///" + str(path)


def _study(url, name="optimize"):
    import optuna

    return optuna.load_study(study_name=name, storage=url)


def _counted(study):
    return sorted((t for t in study.get_trials() if O.storage._counted(t)), key=lambda t: t.number)


def _signature(t):
    """What a finished trial is: its parameters, state, values and figures (not its number or times)."""
    figs = t.user_attrs.get("figures") or {}
    return (
        tuple(sorted(t.params.items())),
        t.state.name,
        tuple(t.values or ()),
        tuple(sorted((k, v) for k, v in figs.items() if k in O.FIGURES)),
    )


# --------------------------------------------------------------------------------------------------
# arguments


def test_parse_constraint_and_violation():
    c = O.parse_constraint("T>=0.07")
    assert (c.name, c.op, c.bound) == ("T", ">=", 0.07)
    assert c.holds(0.07) and not c.holds(0.069)
    # violation = (bound - value) / |bound|: a difference and a quotient, 2 roundings
    assert c.violation(0.08) < 0 and c.violation(0.035) == pytest.approx(0.5, rel=4 * U)  # slack <= 0: met
    c = O.parse_constraint(" decay_rate <= -0.2 ")
    assert c.holds(-0.3) and not c.holds(-0.1) and c.violation(-0.1) == pytest.approx(0.5, rel=4 * U)
    c = O.parse_constraint("cost<3700")
    assert not c.holds(3700.0) and c.violation(3700.0) > 0  # strict: equality is a violation
    assert str(O.parse_constraint("cost_ratio<=1.5")) == "cost_ratio<=1.5"
    for bad, match in [
        ("T=0.07", "expected NAME<=VALUE"),
        ("speed<=3", "unknown figure 'speed'"),
        ("T>=abc", "finite number"),
        ("T>=nan", "finite number"),
        ("<=3", "expected NAME"),
    ]:
        with pytest.raises(jaxetc.InputError, match=match):
            O.parse_constraint(bad)
    assert O.parse_pareto("tau_avg,cost") == ("tau_avg", "cost")
    for bad in ("tau_avg", "tau_avg,tau_avg", "tau_avg,speed", "a,b,c"):
        with pytest.raises(jaxetc.InputError, match="--pareto"):
            O.parse_pareto(bad)


@pytest.mark.parametrize(
    "args,match",
    [
        (["--constraint", "T=0.07"], "--constraint: expected NAME<=VALUE"),
        (["--constraint", "speed<=3"], "--constraint: unknown figure 'speed'"),
        (["--pareto", "tau_avg"], "--pareto: expected two figures"),
        (["--pareto", "tau_avg,speed"], "--pareto: unknown figure"),
        (["--maximize", "cost"], "--maximize: expected one of"),
        (["--pareto", "tau_avg,cost", "--maximize", "tau_avg"], "--pareto: give either"),
        (["--trials", "0"], "--trials"),
        (["--storage", "nonsense"], "--storage: expected a database URL"),
        (["--storage", "sqlite:////no/such/dir/x.db"], "--storage: the directory"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, match):
    rc = main(["optimize", "donkers2012", "--out", str(tmp_path / "d.json"), "--quiet"] + args)
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert match in err


def test_cli_error_in_a_real_process_has_no_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "jaxetc", "optimize", "donkers2012", "--constraint", "cost<>3"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "Traceback" not in r.stderr
    assert r.stderr.startswith("jaxetc: error: --constraint:")
    assert not list(tmp_path.iterdir())  # refused before any work: no storage, no file


def test_missing_optuna_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna -> ImportError
    with pytest.raises(
        jaxetc.InputError, match=r"needs the optional extra jaxetc\[search\] \(pip install 'jaxetc\[search\]'\)"
    ):
        O.optimize("donkers2012", trials=1, storage=_url(tmp_path / "s.db"))
    assert main(["optimize", "donkers2012", "--out", str(tmp_path / "d.json")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "jaxetc[search]" in err


# --------------------------------------------------------------------------------------------------
# the search


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """A small study on the paper's plant under a constraint the paper's best printed design meets."""
    d = tmp_path_factory.mktemp("opt")
    res = O.optimize(
        "donkers2012", constraints=["decay_rate<=-0.15"], trials=24, seed=1, storage=_url(d / "s.db"), **SMALL
    )
    return res, d


@pytest.mark.slow
def test_small_study_beats_the_papers_best_design_on_fresh_conditions(small_study):
    res, _ = small_study
    c = O.parse_constraint("decay_rate<=-0.15")
    # the paper's designs, on the same fresh conditions as the winner: only 21b meets the constraint
    feasible = {k: v["fresh"]["tau_avg"] for k, v in res.paper.items() if c.holds(v["fresh"]["decay_rate"])}
    assert set(feasible) == {"paper-21b"}
    assert res.trials["finished"] == 24 and res.trials["feasible"] >= 1
    assert c.holds(res.search["decay_rate"]) and c.holds(res.fresh["decay_rate"])
    assert res.fresh["tau_avg"] > 1.5 * max(feasible.values())
    assert res.fresh["samples"] == 10 * SMALL["samples"] and res.fresh["seed"] != res.config["seed"]
    # what is reported is the fresh evaluation, not the search's (which selected the winner)
    o = res.best.info["optimize"]
    assert o["fresh"]["figures"]["tau_avg"] == res.fresh["tau_avg"] != res.search["tau_avg"]
    # every simulated candidate was certified; the winner is the best feasible one of the search
    study = _study(res.storage)
    done = [t for t in study.get_trials() if t.state.name == "COMPLETE"]
    assert all(t.user_attrs["design"]["certified"] for t in done)
    ok = [t for t in done if c.holds(t.user_attrs["figures"]["decay_rate"])]
    assert o["trial"] == max(ok, key=lambda t: t.values[0]).number
    # what could not be certified is recorded with its reason, never returned
    for t in study.get_trials():
        if t.state.name == "PRUNED":
            assert t.user_attrs.get("reason")


@pytest.mark.slow
def test_written_design_certifies_and_records_the_search(small_study):
    res, d = small_study
    path = d / "best.json"
    res.best.save(path)
    doc = json.loads(path.read_text())
    assert doc["certificate"]["certified"] is True
    o = doc["info"]["optimize"]
    assert set(o) >= {"params", "search", "fresh", "trials", "constraints", "storage", "study"}
    assert o["fresh"]["samples"] >= 10 * o["search"]["samples"]
    # re-checked from the file alone, in float64 (no solver): (8) with its P, T < MASP, A1 Hurwitz
    back = jaxetc.load_design(str(path))
    g = guarantee(back)
    assert g["holds"] and g["certificate"] == "verified"
    assert back.T < back.masp and back.T > 0.99 * back.masp
    w = o["params"]["weights"]
    assert w[0] == 1.0 and doc["lmi"]["weights"] == w and doc["lmi"]["time_scale"] == o["params"]["time_scale"]


@pytest.mark.slow  # 43 s; the default run retries a trial interrupted by Ctrl-C (test_ctrl_c_fails_the_running_trial...)
def test_resumed_after_a_kill_equals_an_uninterrupted_run(tmp_path):
    """SIGKILL in the middle of a trial (the 5th): the 4 finished trials are kept, the running one is failed
    and retried with its parameters, the budget counts finished trials, and with one worker and a seed the
    resumed study's trials are those of an uninterrupted run."""
    budget, stop_at = 9, 5
    killed = tmp_path / "killed.db"
    marker = tmp_path / "in_trial_5"
    script = textwrap.dedent(f"""
        import time
        from jaxetc.studies import optimize as O
        real, calls = O.objective.candidate, [0]
        def candidate(*a, **k):
            calls[0] += 1
            if calls[0] == {stop_at}:
                open({str(marker)!r}, "w").close()
                time.sleep(600)
            return real(*a, **k)
        O.objective.candidate = candidate  # the trial's (studies/optimize/objective.py)
        O.optimize("donkers2012", constraints=["decay_rate<=-0.15"], trials={budget}, seed=5,
                   storage={_url(killed)!r}, samples={SMALL["samples"]}, horizon={SMALL["horizon"]})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        t0 = time.time()
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.time() - t0 < 300, "the study did not reach its 5th trial"
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    st = _study(_url(killed))
    first = _counted(st)
    assert len(first) == stop_at - 1
    assert [t.state.name for t in st.get_trials()].count("RUNNING") == 1
    kept = [(t.number, _signature(t)) for t in first]

    res = O.optimize(
        "donkers2012", constraints=["decay_rate<=-0.15"], trials=budget, seed=5, storage=_url(killed), **SMALL
    )
    st = _study(_url(killed))
    done = _counted(st)
    assert len(done) == budget and res.trials["finished"] == budget
    assert [(t.number, _signature(t)) for t in done[: stop_at - 1]] == kept  # nothing finished lost or redone
    states = [t.state.name for t in st.get_trials()]
    assert states.count("RUNNING") == 0 and states.count("FAIL") == 1  # the killed trial, not counted
    failed = next(t for t in st.get_trials() if t.state.name == "FAIL")
    retry = [t for t in done if t.user_attrs.get("retry_of") == failed.number]
    assert len(retry) == 1 and retry[0].params == failed.params
    assert len({_signature(t)[0] for t in done}) == budget  # no trial repeated

    plain = O.optimize(
        "donkers2012",
        constraints=["decay_rate<=-0.15"],
        trials=budget,
        seed=5,
        storage=_url(tmp_path / "plain.db"),
        **SMALL,
    )
    assert [_signature(t) for t in _counted(_study(plain.storage))] == [_signature(t) for t in done]
    assert res.best.info["optimize"]["params"] == plain.best.info["optimize"]["params"]
    assert res.fresh["tau_avg"] == plain.fresh["tau_avg"]  # the same design's run on the same conditions


@pytest.mark.slow
def test_ctrl_c_fails_the_running_trial_which_is_retried(tmp_path, monkeypatch):
    url = _url(tmp_path / "s.db")
    real, calls = O.objective.candidate, [0]

    def interrupted(*a, **k):
        calls[0] += 1
        if calls[0] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(O.objective, "candidate", interrupted)  # the trial's
    with pytest.raises(KeyboardInterrupt):
        O.optimize("donkers2012", trials=4, seed=2, storage=url, **SMALL)
    st = _study(url)
    assert [t.state.name for t in st.get_trials()][-1] == "FAIL" and len(_counted(st)) == 2
    monkeypatch.setattr(O.objective, "candidate", real)
    res = O.optimize("donkers2012", trials=4, seed=2, storage=url, **SMALL)
    st = _study(url)
    done = _counted(st)
    assert len(done) == 4 and res.trials["retried"] == 1
    failed = next(t for t in st.get_trials() if t.state.name == "FAIL")
    assert done[2].params == failed.params and done[2].user_attrs["retry_of"] == failed.number
    # a rerun of a finished study runs nothing more
    again = O.optimize("donkers2012", trials=4, seed=2, storage=url, **SMALL)
    assert again.trials["run_here"] == 0 and len(_study(url).get_trials()) == len(st.get_trials())


@pytest.mark.slow
def test_a_study_with_other_arguments_is_refused_unless_forced(tmp_path):
    url = _url(tmp_path / "s.db")
    O.optimize("donkers2012", trials=1, seed=0, storage=url, **SMALL)
    with pytest.raises(jaxetc.InputError, match="--study: 'optimize' .* other arguments"):
        O.optimize("donkers2012", trials=1, seed=0, storage=url, constraints=["cost<=1e9"], **SMALL)
    res = O.optimize("donkers2012", trials=1, seed=0, storage=url, constraints=["cost<=1e9"], force=True, **SMALL)
    assert res.trials["finished"] == 1 and res.trials["run_here"] == 1


@pytest.mark.slow
def test_pareto_returns_only_non_dominated_feasible_points(tmp_path):
    res = O.optimize(
        "donkers2012",
        pareto=("tau_avg", "cost"),
        constraints=["decay_rate<=-0.1"],
        trials=24,
        seed=4,
        storage=_url(tmp_path / "p.db"),
        **SMALL,
    )
    rows = res.pareto
    assert rows and res.best is None
    c = O.parse_constraint("decay_rate<=-0.1")
    for r in rows:
        assert r["certified"] and c.holds(r["decay_rate"])
        for q in rows:  # no point of the front dominates another
            assert not (
                q["tau_avg"] >= r["tau_avg"]
                and q["cost"] <= r["cost"]
                and (q["tau_avg"] > r["tau_avg"] or q["cost"] < r["cost"])
            )
    # and every feasible simulated trial is dominated by (or is) a point of the front
    for t in _study(res.storage).get_trials():
        if t.state.name == "COMPLETE" and c.holds(t.user_attrs["figures"]["decay_rate"]):
            ta, co = t.values
            assert any(r["tau_avg"] >= ta and r["cost"] <= co for r in rows)
    O.pareto_csv(rows, tmp_path / "front.csv")
    with open(tmp_path / "front.csv") as f:
        back = list(csv.DictReader(f))
    assert [int(r["trial"]) for r in back] == [r["trial"] for r in rows]
    assert float(back[0]["tau_avg"]) == rows[0]["tau_avg"]
    O.pareto_plot(res, tmp_path / "front.png")
    assert (tmp_path / "front.png").stat().st_size > 10_000
    assert set(res.paper) == {"paper-19", "paper-21a", "paper-21b"}
    # the front as one file of certified design documents, each readable as FILE#TRIAL
    front = tmp_path / "front.json"
    front.write_text(json.dumps(O.front_document(res)))
    for r in rows:
        d = jaxetc.load_design(f"{front}#{r['trial']}")
        assert d.certified and d.T == r["T"] and d.mu == r["mu"] and d.info["optimize"]["trial"] == r["trial"]
        assert guarantee(d)["status"] == "holds"
    with pytest.raises(jaxetc.InputError, match=r"no trial '99999' in the front"):
        jaxetc.load_design(f"{front}#99999")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(jaxetc.InputError, match=r"not a Pareto front"):
        jaxetc.load_design(f"{tmp_path / 'other.json'}#1")


@pytest.mark.slow
def test_cli_writes_design_storage_and_figures(tmp_path):
    out = tmp_path / "best.json"
    cmd = [
            sys.executable,
            "-m",
            "jaxetc",
            "optimize",
            "donkers2012",
            "--trials",
            "12",
            "--samples",
            str(SMALL["samples"]),
            "--horizon",
            str(SMALL["horizon"]),
            "--seed",
            "1",
            "--constraint",
            "decay_rate<=-0.15",
            "--out",
            str(out),
            "--json",
            "--quiet",
    ]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(r.stdout)
    assert d["guarantee"]["holds"] and d["trials"]["finished"] == 12
    assert json.loads(out.read_text())["certificate"]["certified"] is True
    assert (tmp_path / "best.optuna.db").exists() and (tmp_path / "best_history.png").exists()
    assert (tmp_path / "best_importances.png").exists() or any("importances" in n for n in d["notes"])
    # an existing --out is refused before any work
    r = subprocess.run(
        [sys.executable, "-m", "jaxetc", "optimize", "donkers2012", "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "exists already" in r.stderr
    # killed after writing --out but before its plots: the same command finishes the run (its study is complete:
    # nothing is recomputed but the winner's fresh evaluation), and rewrites the same design
    before = out.read_text()
    (tmp_path / "best_history.png").unlink()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (tmp_path / "best_history.png").exists()
    new, old = json.loads(out.read_text()), json.loads(before)
    for k in ("plant", "controller", "trigger", "certificate"):
        assert new[k] == old[k], k
    assert new["info"]["optimize"]["fresh"] == old["info"]["optimize"]["fresh"]
    assert new["info"]["optimize"]["trials"]["run_here"] == 0  # nothing was recomputed
    # a document that is not this study's is still never overwritten
    (tmp_path / "best_history.png").unlink()
    doc = json.loads(before)
    doc["info"]["optimize"]["study"] = "another"
    out.write_text(json.dumps(doc))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "exists already" in r.stderr


# --------------------------------------------------------------------------------------------------
# equivariance: the time scale is relative to the plant's own


def _fast(p, k=100.0):
    return jaxetc.Plant(k * p.A, k * p.B, p.C)


# the two plants' LMIs are the same problem up to rounding; each design's mu is backed off by at most BACKOFF[-1]
# from its solver's optimum (jaxetc/design/trigger.py), solved to a relative gap of at most 1e-6 (the looser of
# jaxetc/design/lmi.py's two settings); T (through the MASP of sqrt(mu)) and eps1 follow within the same
EQUIV_REL = BACKOFF[-1] + LMI_GAP


@pytest.mark.parametrize("time_scale", [1.0, "auto"])
def test_plant_sped_up_100x_gets_the_same_design_in_its_own_time(time_scale):
    p = jaxetc.donkers2012()
    for w in [(1.0, 1.0, 1.0, 0.0), (1.0, 1.0, 1.0, 1.0), (1.0, 0.0, 0.0, 1e4)]:
        a = jaxetc.codesign(p, w, time_scale=time_scale)
        b = jaxetc.codesign(_fast(p), w, time_scale=time_scale)
        assert b.certified
        assert b.T * 100 == pytest.approx(a.T, rel=EQUIV_REL)
        assert b.mu / 1e4 == pytest.approx(a.mu, rel=EQUIV_REL)
        if w[3] > 0:  # in problem (19) eps is not in the objective: its value is whatever the solver returned
            assert b.eps1 / 1e4 == pytest.approx(a.eps1, rel=EQUIV_REL)


def test_search_candidates_are_equivariant_under_a_100x_speed_up():
    p = jaxetc.donkers2012()
    for params in [
        {"l2": 0.26, "l3": 0.13, "l4": 0.0, "time_scale": 0.02, "eps1_rel": 2e-4},
        {"l2": 1e-3, "l3": 3.4, "l4": 120.0, "time_scale": 0.054, "eps1_rel": 0.5},
    ]:
        a = O.candidate(p, params)
        b = O.candidate(_fast(p), params)
        assert a.certified and b.certified
        assert b.T * 100 == pytest.approx(a.T, rel=EQUIV_REL)
        assert b.mu / 1e4 == pytest.approx(a.mu, rel=EQUIV_REL)
        assert b.eps1 / 1e4 == pytest.approx(a.eps1, rel=EQUIV_REL)


# --------------------------------------------------------------------------------------------------
# long runs


@pytest.mark.slow
def test_local_workers_share_one_study(tmp_path):
    res = O.optimize("donkers2012", trials=16, workers=2, seed=0, storage=_url(tmp_path / "w.db"), **SMALL)
    st = _study(res.storage)
    done = _counted(st)
    assert len(done) == 16 and res.trials["abandoned"] <= 1 and res.best.certified
    workers = {t.user_attrs["worker"] for t in done}
    assert len(workers) == 2 and not any(w.endswith(f":{os.getpid()}") for w in workers)


@pytest.mark.slow
def test_cluster_runs_trials_against_the_shared_storage(tmp_path):
    pytest.importorskip("distributed")
    from jaxetc.studies.cluster import connect

    client, owned = connect("local:2")
    try:
        res = O.optimize("donkers2012", trials=12, client=client, seed=0, storage=_url(tmp_path / "c.db"), **SMALL)
    finally:
        owned.close()
    done = _counted(_study(res.storage))
    assert len(done) == 12 and res.best.certified
    assert not any(t.user_attrs["worker"].endswith(f":{os.getpid()}") for t in done)  # all ran on the workers


@pytest.mark.slow
def test_target_study_of_the_issue(tmp_path):
    """`jaxetc optimize donkers2012 --constraint T>=0.07 --constraint cost<=3700 --constraint decay_rate<=-0.2`
    with its default budget, within 10 minutes: a certified design that meets the bounds on fresh conditions
    and transmits at least 4x less often than the paper's best printed design (measured: 4.6x, tau_avg 0.121 s;
    the 0.2 s of the issue is not reached, see the README and experiments/optimize_target.py), or an error
    that names the limit: the largest certified T found."""
    t0 = time.time()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxetc",
            "optimize",
            "donkers2012",
            "--constraint",
            "T>=0.07",
            "--constraint",
            "cost<=3700",
            "--constraint",
            "decay_rate<=-0.2",
            "--out",
            str(tmp_path / "target.json"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    wall = time.time() - t0
    assert wall < 600
    if r.returncode == 0:
        doc = json.loads((tmp_path / "target.json").read_text())
        assert doc["certificate"]["certified"]
        o = doc["info"]["optimize"]
        assert all(o["fresh"]["constraints_met"].values())
        assert o["fresh"]["figures"]["tau_avg"] >= 4 * o["paper_fresh"]["paper-21b"]["tau_avg"]
    else:
        assert r.returncode == 2 and "largest certified T" in r.stderr


@pytest.mark.slow
def test_dynamic_rule_study_searches_lam_and_theta_with_the_design(tmp_path):
    """`optimize(rule="dynamic")`: lam and theta are parameters of every trial, the winner is a dynamic-rule design
    whose guarantee holds (Theorem 1's checks and the rule's own) and whose figures are those of that rule."""
    res = O.optimize(
        "donkers2012", rule="dynamic", constraints=["decay_rate<=-0.15"], trials=12, seed=3,
        storage=_url(tmp_path / "d.db"), **SMALL,
    )  # fmt: skip
    study = _study(res.storage)
    assert all({"lam", "theta"} <= set(t.params) for t in study.get_trials())
    assert res.config["rule"] == "dynamic" and "theta" in res.config["space"]
    best = res.best
    tr = best.trigger_dict()
    assert tr["kind"] == "dynamic" and O.LAM_RANGE[0] <= tr["lam"] <= O.LAM_RANGE[1]
    assert O.THETA_RANGE[0] <= tr["theta"] <= O.THETA_RANGE[1] and tr["eta0"] == 0.0
    g = guarantee(best)
    assert g["status"] == "holds" and any("eta0" in c for c in g["checked"])
    # the fresh figures are the dynamic rule's: a run of that design alone on the same conditions gives them
    r = jaxetc.monte_carlo(best, samples=res.fresh["samples"], seed=res.fresh["seed"], horizon=SMALL["horizon"])
    assert r.system.kind == "dynamic"
    assert r.tau_avg == res.fresh["tau_avg"]
    # the trial's parameters are recorded in the document
    assert best.info["optimize"]["params"]["rule"] == "dynamic"
    with pytest.raises(jaxetc.InputError, match="--rule"):
        O.optimize("donkers2012", rule="petc", trials=1, storage=_url(tmp_path / "e.db"), **SMALL)


@pytest.mark.slow
def test_a_search_with_a_lossy_late_channel(tmp_path):
    """--loss and --delay reach every evaluation of the search and are part of the study's record (a study of
    another channel is refused); the paper's printed designs, whose T is below the delay, are reported as not
    evaluated."""
    url = _url(tmp_path / "s.db")
    res = O.optimize("donkers2012", trials=6, seed=0, storage=url, loss="0.1", delay=0.0115, **SMALL)
    cfg = _study(url).user_attrs["jaxetc"]
    assert all("skipped" in v and "0.0115" in v["skipped"] for v in res.paper.values())
    assert res.best.T > 0.0115
    assert cfg["delay"] == 0.0115 and cfg["loss"] == {"p": 0.1, "m": 0}
    rec = res.best.info["optimize"]  # the design says what it was chosen under
    assert rec["delay"] == cfg["delay"] and rec["loss"] == cfg["loss"] and "environment" not in rec
    with pytest.raises(jaxetc.InputError, match="other arguments"):
        O.optimize("donkers2012", trials=6, seed=0, storage=url, loss="0.1", delay=0.03, **SMALL)


@pytest.mark.slow
def test_a_search_under_a_disturbance(tmp_path):
    """--disturbance and --noise reach every evaluation of the search (the fresh figures are those of the winner under
    the same signals) and are part of the study's record (a study under other signals is refused)."""
    url = _url(tmp_path / "s.db")
    w = "gauss:std=0.1:hold=0.01"
    res = O.optimize("donkers2012", trials=2, seed=0, storage=url, disturbance=w, **SMALL)
    cfg = _study(url).user_attrs["jaxetc"]
    assert cfg["environment"] == {"disturbance": "gauss:hold=0.01:std=0.1"}
    assert res.best.info["optimize"]["environment"] == cfg["environment"]  # the design says what it was chosen under
    r = jaxetc.monte_carlo(
        res.best, samples=res.fresh["samples"], seed=res.fresh["seed"], horizon=SMALL["horizon"], disturbance=w
    )
    assert r.tau_avg == res.fresh["tau_avg"]
    with pytest.raises(jaxetc.InputError, match="other arguments"):
        O.optimize("donkers2012", trials=2, seed=0, storage=url, disturbance="gauss:std=0.2:hold=0.01", **SMALL)
    # a document's environment is the default (the same study: resumed, its trials kept); one given replaces it
    doc = {"plant": jaxetc.load_plant("donkers2012").to_dict(), "environment": {"disturbance": w}}
    again = O.optimize(doc, trials=2, seed=0, storage=url, **SMALL)
    assert again.best.info["optimize"]["environment"] == cfg["environment"] and again.fresh == res.fresh
    with pytest.raises(jaxetc.InputError, match="other arguments"):
        O.optimize(doc, trials=2, seed=0, storage=url, disturbance="gauss:std=0.2:hold=0.01", **SMALL)
    # a bound on the empirical L2 gain: the search's and the fresh figures are the Monte Carlo means of the runs
    assert res.fresh["l2_gain"] == r.summary("l2_gain")["mean"]
    assert res.fresh["ultimate_bound"] == r.summary("ultimate_bound")["mean"]
    bound = 1.5 * res.fresh["l2_gain"]
    g = O.optimize(
        "donkers2012", trials=2, seed=0, storage=_url(tmp_path / "g.db"), disturbance=w,
        constraints=[f"l2_gain<={bound!r}"], **SMALL,
    )  # fmt: skip
    assert g.search["l2_gain"] <= bound and "l2_gain" in g.fresh


def test_a_figure_of_a_signal_needs_its_signal_before_any_work(tmp_path):
    """A bound or a front on the L2 gain or the ultimate bound is refused without the signal that makes them, before
    the study opens: the L2 gain needs a disturbance (noise alone brings no disturbance energy), the bound either."""
    db = tmp_path / "s.db"
    kw = dict(trials=1, storage=_url(db), **SMALL)
    with pytest.raises(jaxetc.InputError, match=r"^--constraint: l2_gain is a figure of a disturbance or noise"):
        O.optimize("donkers2012", constraints=["l2_gain<=1"], **kw)
    with pytest.raises(jaxetc.InputError, match=r"^--constraint: l2_gain is the gain from the disturbance"):
        O.optimize("donkers2012", constraints=["l2_gain<=1"], noise="gauss:std=0.01:hold=0.01", **kw)
    with pytest.raises(jaxetc.InputError, match=r"^--pareto: ultimate_bound .* give --disturbance or --noise$"):
        O.optimize("donkers2012", pareto="tau_avg,ultimate_bound", **kw)
    assert not db.exists()


def test_a_resumed_studys_rows_with_and_without_the_signals_figures(tmp_path):
    """A study under a signal resumed across the change that added its figures holds rows with and without them: the
    front's CSV has every row's columns (empty where a row has none), the text tables a "—" (and for a NaN)."""
    import csv

    from jaxetc.cli.optimize import _row
    from jaxetc.studies.optimize.result import pareto_csv

    base = {"trial": 0, "T": 0.01, "tau_avg": 0.02, "tau_min": 0.01, "cost": 1.0, "cost_ratio": 1.1, "decay_rate": -1}
    rows = [base, {**base, "trial": 1, "l2_gain": 0.5, "ultimate_bound": 2.0}]
    pareto_csv(rows, tmp_path / "p.csv")
    with open(tmp_path / "p.csv") as f:
        got = list(csv.DictReader(f))
    assert list(got[0]) == [*base, "l2_gain", "ultimate_bound"]
    assert got[0]["l2_gain"] == "" and float(got[1]["l2_gain"]) == 0.5
    assert _row("#0", base, True).split()[-2:] == ["—", "—"]
    assert _row("#1", {**rows[1], "l2_gain": float("nan")}, True).split()[-2:] == ["—", "2"]
    assert _row("#0", base) == _row("#0", base, False) and "—" not in _row("#0", base)


@pytest.mark.slow
def test_a_bound_on_a_gain_that_has_no_value_says_why(tmp_path, capsys):
    """A disturbance that brings no energy within the horizon (a step after it): every L2 gain is NaN, no trial can
    meet a bound on it, and the failure says so rather than only asking to relax the bound."""
    from .helpers import cli

    rc, out, err = cli(capsys, "optimize", "donkers2012", "--constraint", "l2_gain<=100", "--disturbance",
                       "step:amp=1:at=5", "--trials", 2, "--samples", 16, "--horizon", 2, "--out",
                       tmp_path / "o.json", "--quiet")  # fmt: skip
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "l2_gain is not a number: the disturbance brought no energy over the horizon" in err
    assert err.strip().endswith("raise --trials")  # the whole message, not clipped


def test_a_search_refuses_a_documents_bad_environment_before_any_work(tmp_path):
    """A document's `environment` is read and checked as `evaluate` reads it, before the study is opened."""
    doc = {
        "plant": jaxetc.load_plant("donkers2012").to_dict(),
        "environment": {"disturbance": "gauss:std=-1:hold=0.01"},
    }
    db = tmp_path / "s.db"
    with pytest.raises(jaxetc.InputError, match=r"environment\.disturbance: gauss std must be >= 0"):
        O.optimize(doc, trials=1, storage=_url(db), **SMALL)
    doc["environment"] = {"disturbanse": "gauss:std=1:hold=0.01"}
    with pytest.raises(jaxetc.InputError, match=r"unexpected field\(s\) 'disturbanse'"):
        O.optimize(doc, trials=1, storage=_url(db), **SMALL)
    assert not db.exists()


def test_ctrl_c_while_another_process_locks_the_storage_stops_at_once(tmp_path):
    """Issue 21: another process holds `BEGIN EXCLUSIVE` on the SQLite storage; optimize waits for it in Python
    (saying so once), and Ctrl-C ends the wait at once (SQLite's busy timeout in C used to ignore it for 120 s)."""
    import signal
    import sqlite3
    import time

    db = tmp_path / "s.db"
    lock = sqlite3.connect(db, isolation_level=None)
    lock.execute("CREATE TABLE other (a)")
    lock.execute("BEGIN EXCLUSIVE")
    cmd = [sys.executable, "-m", "jaxetc", "optimize", "donkers2012", "--trials", "1", "--storage", _url(db), "--quiet"]
    run_dir = tmp_path / "run"  # optimize's default outputs (optimize.json, its plots) are written here
    run_dir.mkdir()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=run_dir)
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 120
        line = ""
        while time.monotonic() < deadline and "waiting for" not in line:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "optimize ended before it waited"
        assert "locked by another process" in line
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 10
        assert proc.returncode != 0 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert not list(run_dir.iterdir())  # nothing written, and the locks on the outputs released
    finally:
        if proc.poll() is None:
            proc.kill()
        lock.execute("ROLLBACK")
        lock.close()


def test_a_round_whose_every_task_failed_is_one_error_naming_the_reason(monkeypatch):
    from jaxetc.executors import Executor
    from jaxetc.progress import Progress
    from jaxetc.studies.optimize import runners

    monkeypatch.setattr(runners, "_n_counted", lambda study: 0)
    rounds = []

    class Failing(Executor):
        workers = 2

        def map_unordered(self, fn, shared, items):
            rounds.append(list(items))
            for _ in rounds[-1]:
                yield {"error": "ValueError: boom"}

    with pytest.raises(jaxetc.InputError, match=r"^--workers: every worker's trials failed \(ValueError: boom\)$"):
        runners.run_on(Failing(), "u", "s", 8, {}, Progress(8, "", enabled=False), None, what="--workers")
    assert rounds == [[1, 1]]  # a batch of a quarter of what is left a worker: 8 / (4 * 2)
