"""Scale out: Monte Carlo and sweeps on a real Dask LocalCluster (2 worker processes), a worker killed in the
middle of a run, and a killed and resumed `evaluate --out`."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxetc

from .helpers import CONT_RTOL, COST_RTOL, DECAY_ATOL, LOC_TOL, U, sum_bound

distributed = pytest.importorskip("distributed")

CHUNK = 500
HORIZON = 3.0


@pytest.fixture(scope="module")
def client():
    from jaxetc.studies.cluster import connect

    c, owned = connect("local:2")
    yield c
    owned.close()


@pytest.fixture(scope="module")
def local():
    # the same run in this process, on one device per chunk as the workers
    return jaxetc.monte_carlo("paper-21b", samples=4 * CHUNK, horizon=HORIZON, chunk_size=CHUNK, devices=1)


def _same(a, b):
    """Integer figures identical; floating ones within the bounds of two runs of the same per-lane arithmetic, which
    XLA may order otherwise on other processes (in practice they agree to the last bit: the chunks merge in the
    same order): transmission times within event_time_bound (a localisation may end on another iterate), the cost
    and the decay rate each within their contract against the reference (twice: one for each run), and the means
    over the conditions adding the rounding of their sums."""
    np.testing.assert_array_equal(a.n_events, b.n_events)
    np.testing.assert_array_equal(a.status, b.status)
    tb = 2 * b.n_events * (LOC_TOL + U * np.abs(b.t_last)) + 1e-300  # event_time_bound's last term, per condition
    for k in ("t_first", "t_last", "iet_min"):
        np.testing.assert_array_less(np.abs(a.row(k) - b.row(k)), tb, err_msg=k)
    np.testing.assert_array_less(np.abs(a.row("cost") - b.row("cost")), 2 * COST_RTOL * np.abs(b.row("cost")) + 1e-300)
    np.testing.assert_array_less(np.abs(a.row("decay_rate") - b.row("decay_rate")), 2 * DECAY_ATOL)
    n = b.n_events.size
    spans = b.t_last - b.t_first
    rel = sum_bound(n) + 2 * tb.max() / spans[spans > 0].min()  # tau_avg: the intervals' sum over their count
    assert a.events_per_ic == b.events_per_ic
    assert a.tau_min == pytest.approx(b.tau_min, abs=tb.max())
    for x, y in ((a.tau_avg, b.tau_avg), *zip(a.tau_avg_ci, b.tau_avg_ci)):
        assert x == pytest.approx(y, rel=rel)
    for k, rtol in (("cost", 2 * COST_RTOL), ("cost_ratio", 2 * (COST_RTOL + CONT_RTOL))):
        assert a.summary(k)["mean"] == pytest.approx(b.summary(k)["mean"], rel=rtol + sum_bound(n))
        for q, v in b.summary(k)["quantiles"].items():
            assert a.summary(k)["quantiles"][q] == pytest.approx(v, rel=rtol)
    assert a.summary("decay_rate")["mean"] == pytest.approx(b.summary("decay_rate")["mean"], abs=2 * DECAY_ATOL)
    for q, v in b.summary("decay_rate")["quantiles"].items():
        assert a.summary("decay_rate")["quantiles"][q] == pytest.approx(v, abs=2 * DECAY_ATOL)


@pytest.mark.slow
def test_monte_carlo_on_a_cluster_equals_one_machine(client, local):
    r = jaxetc.monte_carlo("paper-21b", samples=4 * CHUNK, horizon=HORIZON, client=client, chunk_size=CHUNK)
    assert r.meta["chunks"] == 4
    _same(r, local)
    # and a different chunking on one machine: the same figures (chunks merge exactly)
    other = jaxetc.monte_carlo("paper-21b", samples=4 * CHUNK, horizon=HORIZON)
    _same(other, local)


@pytest.mark.slow
def test_a_worker_killed_mid_run_loses_nothing(client, local):
    pids = client.run(os.getpid)
    killed = []

    def kill_one(res):
        if not killed:  # after the first chunk has come back, one worker dies
            victim = sorted(pids.values())[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    r = jaxetc.monte_carlo(
        "paper-21b", samples=4 * CHUNK, horizon=HORIZON, client=client, chunk_size=CHUNK, rows_sink=kill_one
    )
    assert killed
    _same(r, local)
    client.wait_for_workers(2, timeout=60)  # the nanny restarts the worker


def _worker_state():
    import jax

    jax.devices()  # XLA's threads exist from here on
    tasks = os.listdir("/proc/self/task")
    return sorted(os.sched_getaffinity(0)), len(jax.devices()), [sorted(os.sched_getaffinity(int(t))) for t in tasks]


def test_local_workers_have_cores_and_devices_of_their_own(client):
    """Each worker of `local:N` sees cores // N XLA devices and keeps all its threads (XLA's, started after the
    pinning, too) on cores of its own; after the previous test, one of them is a worker the nanny restarted."""
    from jaxetc.sim.jaxconf import worker_cores

    client.wait_for_workers(2, timeout=60)
    info = client.run(_worker_state)
    names = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
    cores = sorted(os.sched_getaffinity(0))
    for addr, (mine, ndev, threads) in info.items():
        assert ndev == max(1, len(os.sched_getaffinity(0)) // 2)
        want = worker_cores(int(names[addr]), 2)
        assert mine == (sorted(want) if want else cores)
        assert all(t == mine for t in threads)
    if len(cores) >= 2:
        a, b = (set(v[0]) for v in info.values())
        assert not a & b and len(a) == len(b) == len(cores) // 2


def test_worker_cores_split_evenly(monkeypatch):
    from jaxetc.sim import jaxconf

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5, 6, 7})
    monkeypatch.delenv("JAXETC_NO_PIN", raising=False)
    got = [jaxconf.worker_cores(i, 3) for i in range(3)]
    assert got == [{0, 1}, {2, 3}, {4, 5}]
    assert jaxconf.worker_cores(0, 9) is None  # more workers than cores: not pinned
    assert jaxconf.worker_cores(0, 0) is None
    monkeypatch.setenv("JAXETC_NO_PIN", "1")
    assert jaxconf.worker_cores(0, 2) is None


def test_optimize_worker_pins_itself(monkeypatch):
    from jaxetc.sim.jaxconf import worker_cores

    monkeypatch.delenv("JAXETC_NO_PIN", raising=False)
    code = (
        "import os, threading; from jaxetc.studies.optimize.runners import _worker_env; _worker_env(1, 2); "
        "t = threading.Thread(target=lambda: print(sorted(os.sched_getaffinity(0)))); t.start(); t.join(); "
        "print(os.environ['XLA_FLAGS'])"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("JAXETC_NO_PIN",)}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, check=True)
    thread, flags = out.stdout.splitlines()
    want = worker_cores(1, 2)
    assert thread == str(sorted(want) if want else sorted(os.sched_getaffinity(0)))
    assert "device_count" not in flags


@pytest.mark.slow
def test_sweep_on_a_cluster_equals_serial(client):
    from jaxetc.studies.sweep import parse_weights, sweep

    w = parse_weights(weights="1,1,1,0;1,0,0,1e4")
    kw = dict(samples=20, horizon=1.0, seed=3)
    serial = sweep("donkers2012", w, workers=1, **kw)
    remote = sweep("donkers2012", w, executor=client.get_executor(), **kw)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(remote) == strip(serial)


@pytest.mark.slow  # 35 s; the default run checks monte_carlo and sweep on a cluster against one machine
def test_small_optimize_on_a_cluster_equals_one_machine(client, tmp_path):
    """Trials run as Dask tasks against the shared storage; every trial the workers finished has the
    design and the figures that this process computes for its parameters (the sampler's draws depend on
    the order in which the workers finish, so the studies themselves are compared trial by trial)."""
    pytest.importorskip("optuna")
    from jaxetc.studies import optimize as O

    res = O.optimize(
        "donkers2012",
        trials=6,
        client=client,
        seed=0,
        samples=20,
        horizon=HORIZON,
        storage=f"sqlite:///{tmp_path / 'c.db'}",
    )
    import optuna

    done = [
        t for t in optuna.load_study(study_name="optimize", storage=res.storage).get_trials() if O.storage._counted(t)
    ]
    assert len(done) == 6 and res.best is not None and res.best.certified
    assert not any(t.user_attrs["worker"].endswith(f":{os.getpid()}") for t in done)  # all ran on the workers
    plant = jaxetc.donkers2012()
    complete = [t for t in done if t.state.name == "COMPLETE"]
    assert complete
    # the same parameters give the same design here (one deterministic solve and certificate), and its figures
    # those of two runs of one program: the times within event_time_bound over the run's transmissions (20 s, at
    # most 20 / T of them a condition), the cost within its contract twice (and its baseline's), the decay rate
    tol = {"cost": lambda v: 2 * COST_RTOL * abs(v), "cost_ratio": lambda v: 2 * (COST_RTOL + CONT_RTOL) * abs(v)}
    tol["decay_rate"] = lambda v: 2 * DECAY_ATOL
    for t in complete:
        d = O.candidate(plant, t.params)
        assert d.T == t.user_attrs["design"]["T"]
        tb = 2 * (20.0 / d.T) * (LOC_TOL + U * 20.0)  # any transmission time's (event_time_bound's last term)
        times = lambda v, tb=tb: 2 * tb  # noqa: E731 (tau_min, tau_avg: differences of two times, over counts >= 1)
        here = O.objective._evaluate(d, res.config, 0, 20, devices=1)
        for k in (k for k in O.FIGURES if k in t.user_attrs["figures"]):  # a nominal study: no signal's figures
            want = t.user_attrs["figures"][k]
            assert abs(here[k] - want) <= tol.get(k, times)(want), k


def _evaluate(out, samples=4 * CHUNK, extra=(), chunks=True):
    planned = ["--chunk-size", str(CHUNK), "--devices", "1"] if chunks else []
    return [
        sys.executable,
        "-m",
        "jaxetc",
        "evaluate",
        "paper-21b",
        "--samples",
        str(samples),
        "--horizon",
        str(HORIZON),
        *planned,
        "--out",
        str(out),
        "--quiet",
        "--json",
        *extra,
    ]


@pytest.mark.slow  # 54 s; the default run resumes a killed evaluate in one process (test_outputs) and runs clusters
def test_evaluate_killed_and_resumed(tmp_path):
    out = tmp_path / "ev"
    staging = tmp_path / ".ev.jaxetc-partial" / "chunks"
    p = subprocess.Popen(_evaluate(out, samples=8 * CHUNK), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 240:
        if staging.exists() and len(list(staging.glob("chunk_*.npz"))) >= 2:
            break
        if p.poll() is not None:
            break
        time.sleep(0.1)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = sorted(staging.glob("chunk_*.npz"))
    assert 2 <= len(done) < 8, "the run was not killed in the middle"
    assert not out.exists()  # nothing but the staging folder: the old set (none) is intact
    # other arguments do not mix with the unfinished run
    for cmd in (
        _evaluate(out, samples=6 * CHUNK),
        _evaluate(out, samples=6 * CHUNK, chunks=False),
        _evaluate(out, samples=8 * CHUNK, chunks=False, extra=("--chunk-size", str(2 * CHUNK))),
    ):
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 2 and "other arguments" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # --force with another chunk size discards the unfinished run's chunks (on a copy of it)
    import shutil

    shutil.copytree(tmp_path / ".ev.jaxetc-partial", tmp_path / ".ev2.jaxetc-partial")
    r = subprocess.run(
        _evaluate(tmp_path / "ev2", samples=8 * CHUNK, chunks=False, extra=("--chunk-size", str(2 * CHUNK), "--force")),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["resumed_chunks"] == 0
    # the same arguments: only the missing chunks are computed, also where the default chunk size differs
    # from the interrupted run's (here: no --chunk-size, whose default on one device is one chunk of all
    # the conditions; on a cluster: another number of workers): the resumed run keeps the store's chunks.
    # One device, as the interrupted run and the uninterrupted one: the same arithmetic, so per_ic.csv
    # compares as text (another batch width may change the last bits, see the API test below)
    r = subprocess.run(
        _evaluate(out, samples=8 * CHUNK, chunks=False, extra=("--devices", "1")), capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    resumed = json.loads(r.stdout)
    assert resumed["resumed_chunks"] == len(done)
    assert not (tmp_path / ".ev.jaxetc-partial").exists() and sorted(os.listdir(out)) == sorted(
        [".jaxetc.json", "summary.json", "per_ic.csv", "histogram.png"]
    )
    r = subprocess.run(_evaluate(tmp_path / "whole", samples=8 * CHUNK), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    whole = json.loads(r.stdout)
    for k in (
        "tau_avg",
        "tau_min",
        "tau_avg_ci",
        "events_per_ic",
        "transmissions",
        "quantiles",
        "status_counts",
        "cost",
        "decay_rate",
    ):
        assert resumed[k] == whole[k], k
    assert (out / "per_ic.csv").read_text() == (tmp_path / "whole" / "per_ic.csv").read_text()


@pytest.mark.slow
def test_ctrl_c_on_a_local_cluster_run(tmp_path):
    """Ctrl-C in a terminal goes to the whole process group, workers included: one line, exit 130 within
    seconds, no worker or nanny process left (they printed their tracebacks beside ours)."""
    out = tmp_path / "ev"
    cmd = _evaluate(out, samples=40 * CHUNK, chunks=False, extra=("--chunk-size", str(CHUNK), "--cluster", "local:2"))
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    staging = tmp_path / ".ev.jaxetc-partial" / "chunks"
    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None and not list(staging.glob("chunk_*.npz")):
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it was interrupted"
    t1 = time.time()
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    took = time.time() - t1
    assert p.returncode == 130 and took < 5.0, (p.returncode, took, err[-2000:])
    # one line besides the note that so small a run is faster in one process
    lines = [ln for ln in err.decode().strip().splitlines() if not ln.startswith("jaxetc: note: ")]
    assert len(lines) == 1 and lines[0].startswith("jaxetc: interrupted; the finished chunks are kept in"), (
        err.decode()[-3000:]
    )
    t2 = time.time()
    while time.time() - t2 < 15:  # multiprocessing's resource tracker takes a moment to notice
        left = subprocess.run(["ps", "-o", "pid=,args=", "-g", str(p.pid)], capture_output=True, text=True).stdout
        if not left.strip():
            break
        time.sleep(0.2)
    assert not left.strip(), left


def test_ctrl_c_while_a_local_cluster_starts(tmp_path):
    """Issue 21: Ctrl-C to the process group while the workers of `--cluster local:2` are still starting (their
    processes exist, importing): one line and exit 130, no worker traceback, no "leaked semaphore" warning, and no
    process left (the workers start with SIGINT ignored, studies.cluster._IgnoringSigint)."""
    cmd = _evaluate(tmp_path / "ev", samples=40 * CHUNK, chunks=False, extra=("--cluster", "local:2"))
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)

    def group():  # -ww: the whole command line whatever the terminal's width
        return subprocess.run(
            ["ps", "-ww", "-o", "pid=,args=", "-g", str(p.pid)], capture_output=True, text=True
        ).stdout

    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None and "spawn_main" not in group():
        time.sleep(0.02)
    assert p.poll() is None, "the run ended before its workers started"
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    text = err.decode()
    lines = [ln for ln in text.strip().splitlines() if not ln.startswith("jaxetc: note: ")]
    assert p.returncode == 130 and len(lines) == 1 and lines[0].startswith("jaxetc: interrupted"), text[-3000:]
    t2 = time.time()
    while time.time() - t2 < 15 and group().strip():  # the resource tracker takes a moment to notice
        time.sleep(0.2)
    time.sleep(0.5)  # what a process left behind would print as it ends
    assert not group().strip()
    assert not list(tmp_path.glob(".*.jaxetc-lock"))  # the output's lock went with the process


@pytest.mark.slow
def test_a_resumed_run_keeps_its_stores_chunks(tmp_path):
    """A run killed after its first chunk, in chunks of an odd size on one device, resumed without a chunk
    size: it keeps the store's chunks, computes only the missing ones and equals an uninterrupted run (on
    one device: the same arithmetic); resumed on all devices, the chunks are not rounded up to a multiple of
    the devices; another chunk size is refused, or discarded with force_store."""
    odd = CHUNK + 1
    kw = dict(samples=4 * odd, horizon=HORIZON)

    def die(res):
        raise KeyboardInterrupt

    def killed(store):
        with pytest.raises(KeyboardInterrupt):
            jaxetc.monte_carlo("paper-21b", chunk_size=odd, devices=1, store=store, rows_sink=die, **kw)
        assert len(list(store.glob("chunk_*.npz"))) == 1
        return store

    whole = jaxetc.monte_carlo("paper-21b", chunk_size=odd, devices=1, **kw)
    store = killed(tmp_path / "one")
    r = jaxetc.monte_carlo("paper-21b", store=store, devices=1, **kw)  # its default: one chunk of 4 * odd
    assert r.meta["resumed_chunks"] == 1 and r.meta["chunk_size"] == odd and r.meta["chunks"] == 4
    _same(r, whole)
    a = jaxetc.monte_carlo("paper-21b", store=killed(tmp_path / "all"), **kw)
    assert a.meta["resumed_chunks"] == 1 and a.meta["chunk_size"] == odd and a.meta["chunks"] == 4
    # other batch widths: the same arithmetic per lane up to the order XLA picks (the same bounds)
    _same(a, whole)
    with pytest.raises(jaxetc.InputError, match="other arguments"):
        jaxetc.monte_carlo("paper-21b", store=store, chunk_size=2 * CHUNK, **kw)
    f = jaxetc.monte_carlo("paper-21b", store=store, chunk_size=2 * CHUNK, force_store=True, **kw)
    assert f.meta["resumed_chunks"] == 0 and f.meta["chunk_size"] == 2 * CHUNK
    np.testing.assert_array_equal(f.n_events, whole.n_events)
    assert len(list(store.glob("chunk_*.npz"))) == f.meta["chunks"]


@pytest.mark.parametrize(
    "address",
    [
        "tcp://",
        "tcp://localhost",
        "tcp://host:0",
        "tcp://host:99999",
        "ftp://h:1",
        "local:0",
        "local:-1",
        "local:x",
        "local:",
        "local:9999",
        "",
        "head:8786",
    ],
)
def test_cluster_addresses_are_checked_before_anything_starts(address, tmp_path):
    from jaxetc.cli import main

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxetc",
            "evaluate",
            "paper-21b",
            "--samples",
            "10",
            "--cluster",
            address,
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--cluster" in r.stderr, r.stderr
    assert os.listdir(tmp_path) == []  # no output folder, no staging folder
    assert main(["bench", "--quick", "--cluster", address]) == 2  # refused before the bench runs


def test_a_peer_that_is_not_a_scheduler_is_refused_in_time(monkeypatch):
    """A server that accepts the connection and never answers as a Dask scheduler (Dask's own timeout does
    not cover it: the handshake waited for ever)."""
    import socket

    from jaxetc.studies import cluster as C

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    monkeypatch.setattr(C, "CONNECT_S", 1.0)
    t0 = time.time()
    try:
        with pytest.raises(jaxetc.InputError, match="no Dask scheduler answered|cannot reach a Dask scheduler"):
            C.connect(f"tcp://127.0.0.1:{srv.getsockname()[1]}")
    finally:
        srv.close()
    assert time.time() - t0 < 10


def test_cluster_chunk_default():
    from jaxetc.stats.driver import CLUSTER_CHUNK, CLUSTER_CHUNK_MAX, cluster_chunk

    assert cluster_chunk(100_000, 2) == 25_000  # two chunks a worker
    assert cluster_chunk(20_000, 2) == CLUSTER_CHUNK  # not below, where every worker still gets a chunk
    assert cluster_chunk(10_000, 2) == 5000 and cluster_chunk(1000, 2) == 500  # else split across the workers
    assert cluster_chunk(1, 4) == 1
    assert cluster_chunk(10**8, 20) == CLUSTER_CHUNK_MAX  # nor above


@pytest.mark.slow  # 25 s; test_bench_keeps_its_figures_when_the_cluster_part_fails runs the bench's cluster part
def test_bench_cluster_measures_both_sides():
    from jaxetc.studies.bench import bench_cluster

    r = bench_cluster("local:2", jaxetc.load_design("paper-21b"), quick=True, say=lambda *a: None)
    assert r["workers"] == 2 and r["rounds"] == 1 and len(r["pairs_s"]) == 1 and r["same_tau_avg"]
    assert r["wall_s"] > 0 and r["local_wall_s"] > 0 and r["ratio"] == r["wall_s"] / r["local_wall_s"]  # one pair
    assert bench_cluster("local:0", None)["error"].startswith("--cluster local:N")


@pytest.mark.slow
def test_bench_keeps_its_figures_when_the_cluster_part_fails(monkeypatch):
    from jaxetc.studies import bench as _bench

    def broken(*a, **k):
        raise RuntimeError("scheduler went away\nsecond line")

    monkeypatch.setattr(_bench, "bench_cluster", broken)
    res = _bench.bench(quick=True, peers=(), progress=False, startup=False, cluster="local:2")
    assert res["cluster"] == {"error": "RuntimeError: scheduler went away"}
    assert res["jaxetc"] and res["design_sweep"]["points"] > 0
    assert "cluster: failed (RuntimeError: scheduler went away)" in _bench.table(res)
    # the row under a disturbance (issue 20): both runs on the same conditions, the ratio of their throughputs
    dist = res["disturbance"]
    assert dist["spec"] == _bench.DISTURBANCE and dist["ic_s_per_s"] > 0 and dist["ic_s_per_s_nominal"] > 0
    assert 0 < dist["ratio_paired_median"] < 10 and "under a disturbance (gauss:std=1" in _bench.table(res)


@pytest.mark.slow
def test_a_small_run_uses_every_worker_and_says_a_cluster_is_slow_for_it(capsys):
    from jaxetc.cli import main

    rc = main(["evaluate", "paper-21b", "--samples", "400", "--horizon", "0.5", "--quiet", "--cluster", "local:2"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "2 of 2 worker(s)" in out  # 400 conditions: one chunk a worker, not one chunk for both
    assert "jaxetc: note: 400 conditions on a cluster" in err


@pytest.mark.slow
def test_a_users_rule_and_lost_packets_run_on_the_cluster(client):
    """A rule defined and registered only here (a local class: Dask pickles it by value) runs on workers that never
    imported it, and lost packets are drawn there as here (counter-based keys): the same figures as one machine."""
    import dataclasses

    from jaxetc import rules
    from jaxetc.rules import Rule

    @dataclasses.dataclass(frozen=True)
    class Relative(Rule):
        kind = "cluster_relative"
        sigma: float = 0.5

        @classmethod
        def from_trigger(cls, trigger, where, options):
            return cls(sigma=float(trigger.get("sigma", 0.5)))

        def fields(self):
            return {"sigma": self.sigma}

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

    rules.register(Relative)
    try:
        d = jaxetc.load_design("paper-21b").with_trigger(kind="cluster_relative", sigma=0.5)
        kw = dict(samples=2 * CHUNK, horizon=HORIZON, chunk_size=CHUNK, loss="0.2:2")
        here = jaxetc.monte_carlo(d, devices=1, **kw)
        there = jaxetc.monte_carlo(d, client=client, **kw)
        assert there.system.kind == "cluster_relative" and there.meta["chunks"] == 2
        _same(there, here)
    finally:
        rules.unregister("cluster_relative")


@pytest.mark.slow
def test_a_disturbance_and_noise_on_the_cluster(client):
    """The environment's draws (counter-based keys per condition and stream, jaxetc/environment.py) are made on the
    workers as here: the same figures as one machine, the L2 gain included."""
    kw = dict(
        samples=2 * CHUNK,
        horizon=1.0,
        chunk_size=CHUNK,
        disturbance="gauss:std=0.5:hold=0.01",
        noise="uniform:std=0.01:hold=0.02",
        radius=2.0,
    )
    here = jaxetc.monte_carlo("paper-21b", devices=1, **kw)
    there = jaxetc.monte_carlo("paper-21b", client=client, **kw)
    assert there.meta["chunks"] == 2 and there.system.env is not None
    np.testing.assert_array_equal(there.n_events, here.n_events)
    np.testing.assert_array_equal(there.status, here.status)
    # the same program on the same shapes (one device a chunk here as on the workers, the same chunks): bit for bit
    for k in ("t_last", "iet_min", "cost", "l2_x", "l2_w", "l2_gain", "ultimate_bound"):  # cost_ratio: NaN here
        np.testing.assert_array_equal(there.row(k), here.row(k), err_msg=k)
    assert there.tau_avg == here.tau_avg
