"""reproduce, tune, sweep, bench, experiments (issues: reproduction and sweeps; performance); sweep and optimize
have the same workers default."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxetc
from jaxetc.examples import paper_design
from jaxetc.studies import sweep as _sweep
from jaxetc.studies.tune import parse_grid, tune

from .helpers import PAPER_REL, U, dwell_bound, printed, sum_bound

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    r = subprocess.run(
        [sys.executable, "-m", "jaxetc", "reproduce", "--quick", "--out", str(out), "--force", "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return out, r.stdout


def _rows(out):
    with open(out / "table1.csv") as f:
        return {r["row"]: r for r in csv.DictReader(f)}


@pytest.mark.slow
def test_reproduce_quick_writes_its_report_with_the_papers_values(quick_report):
    out, stdout = quick_report
    report = (out / "report.md").read_text()
    assert "Table I" in report and "paper" in report
    rows = _rows(out)
    assert len(rows) == 20
    for slug in rows:
        for kind in ("fig2", "hist"):
            png = out / f"{kind}_{slug}.png"
            assert png.stat().st_size > 15_000, png  # a real plot, not a placeholder
    assert "Table I" in stdout
    _values_against_the_paper(out)


def _values_against_the_paper(out):
    """The reduced reproduce's values against the paper's (one test with the report's files: a module fixture used by
    two tests ran once on each of the two test processes, 94 and 138 s)."""
    rows = _rows(out)
    f = lambda r, k: float(rows[r][k])  # noqa: E731
    for k in ("19", "21a", "21b"):
        for slug in (f"ours_{k}", f"ours_{k}_polish", f"ours_{k}_tuned", f"ours_{k}_auto"):
            assert rows[slug]["certified"] == "True"
            # tau_min = T: the dwell time is attained (Lemma 1); table1.csv writes floats exactly (repr)
            assert abs(f(slug, "tau_min_100") - f(slug, "T")) <= dwell_bound(20.0, f(slug, "T"))
        assert f(f"ours_{k}", "T") == pytest.approx(f(f"ours_{k}", "paper_T"), rel=PAPER_REL)
        assert f(f"ours_{k}", "mu") == pytest.approx(f(f"ours_{k}", "paper_mu"), rel=PAPER_REL)
    t = [f(f"ours_{k}", "tau_avg_100") for k in ("19", "21a", "21b")]
    assert t[0] <= t[1] < t[2]
    assert t[2] >= 2 * t[0]
    # the paper's printed third design, evaluated by the same engine: Table I's 0.0261, from 100 other conditions:
    # two estimates of one mean, whose difference has about sqrt(2) times our standard error (our 95% interval's
    # half width), plus half a unit of the 4th decimal the paper prints (as tests/test_sim.py's Table I test)
    lo, hi = f("paper_21b", "tau_avg_100_lo"), f("paper_21b", "tau_avg_100_hi")
    assert abs(f("paper_21b", "tau_avg_100") - 0.0261) <= math.sqrt(2) * (hi - lo) / 2 + printed(4)
    # the knobs the paper leaves unused buy transmissions with the same guarantee
    assert f("ours_21b_auto", "tau_avg_100") > 2.5 * f("paper_21b", "tau_avg_100")
    # the alternatives the paper compares with
    # every interval is T (dwell_bound), and the mean of the 100 * 20 / T of them adds its sum's rounding
    T_tt = f("time_triggered", "T")
    assert abs(f("time_triggered", "tau_avg_100") - T_tt) <= dwell_bound(20.0, T_tt) + sum_bound(100 * 20 / T_tt) * T_tt
    assert f("petc_1e-4", "tau_min_100") >= 1e-4 - 4 * U * 20.0  # sampled times k h, each one rounding
    assert f("donkers_heemels", "tau_min_100") < f("ours_21b", "T")
    # the dynamic rule on ours (21b): the same certificate and T, fewer transmissions than rule (14) on that design
    assert rows["dynamic"]["certified"] == "True" and rows["dynamic"]["guarantee"] == "holds"
    assert f("dynamic", "T") == f("ours_21b", "T")
    assert f("dynamic", "tau_min_100") >= f("dynamic", "T") - dwell_bound(20.0, f("dynamic", "T"))
    assert f("dynamic", "tau_avg_100") > f("ours_21b", "tau_avg_100")
    # the decay rate over a window long against the slowest closed-loop mode (issue 21): 3 time constants and one
    # period, 10 to 300 s; a row whose guarantee holds decays over it; a row needing more than 10 s has its own run
    longer = 0
    for slug, r in rows.items():
        period = f(slug, "slowest_period_s")
        want = min(max(10.0, 3 * f(slug, "slowest_mode_s"), period if math.isfinite(period) else 0.0), 300.0)
        assert f(slug, "decay_window_s") == want, slug  # the same operations as reproduce.decay_window, in repr
        if r["guarantee"] == "holds":
            assert f(slug, "decay_rate_window") < 0, slug
        if want > 10.0:
            longer += 1
            assert f(slug, "decay_rate_window") != f(slug, "decay_rate"), slug
        else:
            assert f(slug, "decay_rate_window") == f(slug, "decay_rate"), slug
    assert longer >= 1  # the rows the report marks with a dagger (a slow oscillating mode)


def test_tune_on_paper_third_controller():
    res = tune(paper_design("paper-21b"), eps1_grid="rel:1e-2:1e0:9", samples=100, horizon=20.0)
    cert = [r for r in res.rows if r["certified"]]
    assert cert
    assert res.best.certified
    for r in cert:  # every returned trigger certifies and keeps T below the MASP
        assert r["T"] < r["masp"]
    assert res.best.info["tune"]["tau_avg"] >= 0.08
    # the paper's own eps1 point of the family: mu near 4.8e3, T near 0.0217 (issue text)
    d = jaxetc.emulate(jaxetc.donkers2012(), jaxetc.load_controller(paper_design("paper-21b")), eps1=2.467)
    assert 4.2e3 < d.mu < 5.5e3 and 0.020 < d.T < 0.023


@pytest.mark.slow
def test_tune_dynamic_rule_searches_lam_and_theta(tmp_path, capsys):
    """`tune --rule dynamic`: every certified point of the eps1 family under each (lam, theta); the chosen design is
    a dynamic-rule design whose figures are those of a run of it alone, and whose guarantee holds."""
    res = tune(
        paper_design("paper-21b"), eps1_grid="1,2.467", samples=30, horizon=10.0, rule="dynamic",
        lam_grid="0.1,1", theta_grid="1,10",
    )  # fmt: skip
    assert len(res.rows) == 8 and {(r["lam"], r["theta"]) for r in res.rows} == {(0.1, 1), (0.1, 10), (1, 1), (1, 10)}
    tr = res.best.trigger_dict()
    assert tr["kind"] == "dynamic"
    row = next(r for r in res.rows if (r["eps1"], r["lam"], r["theta"]) == (res.best.eps1, tr["lam"], tr["theta"]))
    assert row["tau_avg"] == max(r["tau_avg"] for r in res.rows if r["certified"] and r["feasible"])
    alone = jaxetc.monte_carlo(res.best, samples=30, horizon=10.0, seed=0)
    assert alone.system.kind == "dynamic" and alone.tau_avg == row["tau_avg"]
    assert jaxetc.guarantee(res.best)["status"] == "holds"
    assert res.to_dict()["best"]["lam"] == tr["lam"]
    from jaxetc.cli import main

    assert main(["tune", "paper-21b", "--lam-grid", "0.1", "--samples", "2"]) == 2
    assert "--lam-grid: only with --rule dynamic" in capsys.readouterr().err


@pytest.mark.slow
def test_tune_cli_writes_a_design_that_evaluate_reads(tmp_path):
    out = tmp_path / "t.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxetc",
            "tune",
            "paper-21b",
            "--eps1-grid",
            "0.1,0.2,2.467",
            "--samples",
            "20",
            "--horizon",
            "5",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["certificate"]["certified"] and doc["method"] == "tuned"
    assert (tmp_path / "t_tune.png").stat().st_size > 15_000
    r = subprocess.run(
        [sys.executable, "-m", "jaxetc", "evaluate", str(out), "--samples", "10", "--horizon", "2", "--json"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr


def test_parse_grid():
    np.testing.assert_allclose(parse_grid("log:1e-2:1e2:5"), [1e-2, 1e-1, 1, 10, 100])
    np.testing.assert_allclose(parse_grid("rel:0.1:10:3", center=2.0), [0.2, 2.0, 20.0])
    for bad in ("log:0:1:3", "a,b", "-1,2"):
        with pytest.raises(jaxetc.InputError, match="eps1-grid"):
            parse_grid(bad, center=1.0)


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


SWEEP_ARGS = dict(time_scales=(1.0, 0.3), samples=15, horizon=2.0, seed=3)


@pytest.mark.slow
def test_sweep_resume_after_interruption_gives_the_same_csv(tmp_path, monkeypatch):
    w = _sweep.parse_weights(weights="1,1,1,0;1,0,0,1e4")
    full = _sweep.sweep("donkers2012", w, out=tmp_path / "full", **SWEEP_ARGS)
    assert len(full) == 4 and all(r["certified"] == "True" for r in full)
    # interrupted after two points (as Ctrl-C would), with a half-written line at the end (as a kill would)
    real = _sweep._point
    calls = {"n": 0}

    def flaky(a):
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real(a)

    monkeypatch.setattr(_sweep, "_point", flaky)
    with pytest.raises(KeyboardInterrupt):
        _sweep.sweep("donkers2012", w, out=tmp_path / "part", **SWEEP_ARGS)
    done = _sweep.read_rows(tmp_path / "part" / "sweep.csv")
    assert len(done) == 2
    with open(tmp_path / "part" / "sweep.csv", "a") as f:
        f.write("3,1.0,0.0,0.0,100")  # partial last line
    monkeypatch.setattr(_sweep, "_point", real)
    resumed = _sweep.sweep("donkers2012", w, out=tmp_path / "part", **SWEEP_ARGS)
    assert _strip(resumed) == _strip(full)
    a = (tmp_path / "full" / "sweep.csv").read_text().splitlines()
    b = (tmp_path / "part" / "sweep.csv").read_text().splitlines()
    drop = _sweep.COLUMNS.index("wall_s")
    assert [ln.split(",")[:drop] for ln in a] == [ln.split(",")[:drop] for ln in b]
    assert (tmp_path / "full" / "sweep.png").stat().st_size > 15_000
    # a rerun skips everything that is done
    calls["n"] = 0
    monkeypatch.setattr(_sweep, "_point", flaky)
    again = _sweep.sweep("donkers2012", w, out=tmp_path / "full", **SWEEP_ARGS)
    assert calls["n"] == 0 and _strip(again) == _strip(full)


@pytest.mark.slow
def test_sweep_parallel_equals_serial(tmp_path):
    w = _sweep.parse_weights(grid="1,0,0,{1e-1..1e3:3}")
    serial = _sweep.sweep("donkers2012", w, workers=1, **SWEEP_ARGS)
    parallel = _sweep.sweep("donkers2012", w, workers=2, out=tmp_path / "par", **SWEEP_ARGS)
    assert _strip(parallel) == _strip(serial)


def test_sweep_failing_design_is_a_row_with_its_reason(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text(json.dumps({"A": [[1, 0], [0, -1]], "B": [[0], [1]], "C": [[1, 1]]}))
    rows = _sweep.sweep(str(bad), [(1.0, 1.0, 1.0, 1.0)], samples=5, horizon=1.0, out=tmp_path / "s")
    assert rows[0]["certified"] == "False" and "stabilisable" in rows[0]["reason"]


def test_sweep_refuses_other_arguments_in_the_same_dir(tmp_path):
    w = [(1.0, 1.0, 1.0, 1.0)]
    _sweep.sweep("donkers2012", w, samples=5, horizon=1.0, out=tmp_path / "s")
    with pytest.raises(jaxetc.InputError, match="other arguments"):
        _sweep.sweep("donkers2012", w, samples=6, horizon=1.0, out=tmp_path / "s")


def test_sweep_and_optimize_have_the_same_workers_default():
    from jaxetc.cli import build_parser

    p = build_parser()
    sweep = p.parse_args(["sweep", "donkers2012", "--grid", "1,0,0,{1e-2..1e4:3}"])
    opt = p.parse_args(["optimize", "donkers2012"])
    assert sweep.workers == opt.workers == 1


def test_bench_check_fails_below_the_floor(monkeypatch, capsys):
    from jaxetc.cli import studies as _cli
    from jaxetc.studies import bench as _bench

    fake = {
        "quick": True,
        "workload": "w",
        "horizon": 5.0,
        "device": "cpu",
        "jaxetc": [{"samples": 1, "wall_s": 1, "compile_s": 1, "ic_s_per_s": 10.0}],
        "peers": {"numpy": {"samples": 1, "wall_s": 1, "ic_s_per_s": 10.0}},
        "skipped": {},
        "design_sweep": {"points": 1, "certified": 1, "wall_s": 1, "solves_per_s": 1},
        "ratio_vs_numpy": 1.0,
        "target_ic_s_per_s": 1e5,
    }
    monkeypatch.setattr(_bench, "bench", lambda **kw: fake)
    monkeypatch.setattr(_bench, "table", lambda res: "table")

    class A:
        quick, peers, quiet, out, json, check, no_startup, cluster, force = (
            True,
            "numpy",
            True,
            None,
            False,
            True,
            True,
            None,
            False,
        )

    assert _cli.cmd_bench(A()) == 1
    assert "performance regression" in capsys.readouterr().err
    fake["ratio_vs_numpy"] = 100.0
    assert _cli.cmd_bench(A()) == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "script", ["table1.py", "figure2.py", "lambda_sweep.py", "bench_design.py", "bench_sim.py", "profile_sim.py"]
)
def test_experiments_run_in_reduced_size(script, tmp_path):
    r = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), "--smoke"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip()


@pytest.mark.slow
def test_the_kernel_profile_under_a_signal_names_its_lines(tmp_path):
    """`experiments/profile_sim.py --disturbance SPEC --trace --lines`: the kernel under the signal beside the nominal
    one, and the profile's time by line of jaxetc (the compiled step's stack frames resolved to the kernel's files)."""
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "experiments" / "profile_sim.py"),
            "--smoke",
            "--disturbance",
            "gauss:std=1:hold=0.01",
            "--trace",
            "--lines",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "under gauss:std=1:hold=0.01" in r.stdout and "that piece costs about" in r.stdout
    lines = [ln for ln in r.stdout.splitlines() if " us/it " in ln]
    assert lines and any("sim/loop.py:" in ln for ln in lines) and any("sim/parts.py:" in ln for ln in lines)


@pytest.mark.slow
def test_bench_sees_one_device_per_core():
    # the bench names its devices before it runs anything: JAX must not be loaded before jaxetc configures
    # one XLA host device per core (it ran on one device when it was)
    import os

    code = "from jaxetc.studies.bench import _device_kind; print(_device_kind())"
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "XLA_FLAGS": ""}
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(f"{len(os.sched_getaffinity(0))} x"), r.stdout
    # cvxpy imports JAX: the commands that design before they simulate (bench, reproduce, tune, sweep, optimize)
    # import it first, and had run every simulation on one device
    code = (
        "import cvxpy, jaxetc; r = jaxetc.monte_carlo('paper-21b', samples=8, horizon=0.2, cost=False); "
        "print(r.devices)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "XLA_FLAGS": ""}
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(len(os.sched_getaffinity(0))), r.stdout
    # a process restricted to one core (taskset, a container's cpuset) gets one device, not one per core of
    # the machine
    one = min(os.sched_getaffinity(0))
    pinned = f"import os, sys; os.sched_setaffinity(0, {{{one}}}); os.execv(sys.executable, [sys.executable, '-c', {code!r}])"
    r = subprocess.run(
        [sys.executable, "-c", pinned], capture_output=True, text=True, env={**os.environ, "XLA_FLAGS": ""}
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "1", r.stdout
