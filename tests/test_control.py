"""Control performance beside the transmissions (issue: cost, continuous baseline, decay rate, trajectories).

The kernel's figures against an independent reference (`reference_cost.py`: fresh `expm` between the
reference's own transmission times, Van Loan per interval, adaptive quadrature), against closed forms, and
against themselves under chunking, devices and the lane queue.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import jaxetc
from jaxetc import monte_carlo, simulate
from jaxetc.examples import paper_design
from jaxetc.model import closed_loop
from jaxetc.sim.system import HybridSystem

from .conftest import random_plant
from .helpers import CONT_RTOL, COST_RTOL, DECAY_ATOL, F32_COST_RTOL, F32_DECAY_ATOL, U, event_time_bound, sum_bound
from .reference import reference_events
from .reference_cost import QUAD_RTOL, continuous_cost, dense_cost, replay

Z0S = [[10, -10, 0, 0, 0, 0], [3, 1, -2, 5, 0.5, -1], [-7, 2, 4, -1, 0, 3]]


def design(name):
    return jaxetc.load_design(paper_design(name))


@pytest.mark.slow
@pytest.mark.parametrize("name,R", [("paper-21b", 0.0), ("paper-21a", 0.5)])
def test_cost_and_decay_against_the_reference(name, R):
    d = design(name)
    for z0 in Z0S[:2]:
        ev = reference_events(d, z0, 100_000, horizon=20.0)
        cost, decay = replay(d, z0, ev, 20.0, R=R)
        r = simulate(d, z0, horizon=20.0, cost_r=R)
        assert r.n_events == ev.size
        assert abs(r.cost - cost) <= COST_RTOL * cost
        assert abs(r.decay_rate - decay) <= DECAY_ATOL
        assert abs(r.cost_continuous - continuous_cost(d, z0, 20.0, R=R)) <= CONT_RTOL * r.cost_continuous


def test_the_reference_itself_by_quadrature():
    d = design("paper-21b")
    z0 = Z0S[2]
    ev = reference_events(d, z0, 40, horizon=1.0)
    a, _ = replay(d, z0, ev, 1.0)
    b = dense_cost(d, z0, ev, 1.0)
    # the quadrature's relative tolerance on each of the 41 intervals, and the two sums of 41 positive terms; the
    # factor 100 allows for quad's error estimate being an estimate (Van Loan's expm is accurate to a few u)
    assert abs(a - b) <= 100 * (QUAD_RTOL + sum_bound(ev.size + 1)) * b


def test_mimo_plant_with_input_weight():
    rng = np.random.default_rng(7)
    for _ in range(4):
        p = random_plant(rng, 2, 2, 2)
        try:
            d = jaxetc.codesign(p, (1, 1, 1, 1))
        except jaxetc.InfeasibleError:
            continue
        Q = np.array([[2.0, 0.3], [0.3, 1.0]])
        R = np.array([[0.5, 0.1], [0.1, 0.7]])
        doc = d.to_dict()
        doc["cost"] = {"Q": Q.tolist(), "R": R.tolist()}
        dd = jaxetc.load_design(doc)
        z0 = np.array([1.0, -2.0, 0.5, 0.3, 0.0, 0.0, 0.0, 0.0])
        horizon = 3.0
        ev = reference_events(dd, z0, 100_000, horizon=horizon)
        cost, decay = replay(dd, z0, ev, horizon, Q=Q, R=R)
        r = simulate(dd, z0, horizon=horizon)
        assert r.n_events == ev.size
        assert abs(r.cost - cost) <= COST_RTOL * cost
        assert abs(r.decay_rate - decay) <= DECAY_ATOL
        assert abs(r.cost_continuous - continuous_cost(dd, z0, horizon, Q=Q, R=R)) <= CONT_RTOL * r.cost_continuous
        return
    pytest.fail("no random MIMO plant gave a certified design")


def test_closed_form_integrator_loop_cost_and_decay():
    # xp' = u, y = xp; xc' = 0, u = xc = 1: uhat = 1 throughout, so xp(t) = 1 + t whatever the
    # transmissions: J = int_0^H (1 + t)^2 + r dt = ((1 + H)^3 - 1) / 3 + r H, the same with continuous
    # feedback, and |x(t)| = sqrt((1 + t)^2 + 1)
    doc = {
        "plant": {"A": [[0.0]], "B": [[1.0]], "C": [[1.0]]},
        "controller": {"A": [[0.0]], "B": [[0.0]], "C": [[1.0]]},
        "trigger": {"gamma": 2.0, "eps1": 1.0, "T": 0.01},
    }
    H, rr = 40.0, 0.25
    r = simulate(doc, [1.0, 1.0, 0.0, 0.0], horizon=H, cost_r=rr)
    exact = np.array([1.0, 3, 7, 15, 31])
    np.testing.assert_array_less(np.abs(r.event_times - exact), event_time_bound(exact))
    # the cost is a sum of one exact polynomial piece per step: the sum's rounding over the steps, and each
    # piece's own (its Horner evaluation, degree + 1 roundings); the state after n steps carries n roundings
    # per component, which the logarithms of the decay rate take over H / 2
    sysm = HybridSystem.from_design(jaxetc.load_design(doc))
    n = sysm.steps_for(H)
    rel = sum_bound(n) + 2 * (sysm.degree + 1) * U
    J = ((1 + H) ** 3 - 1) / 3 + rr * H
    assert abs(r.cost - J) <= rel * J
    assert abs(r.cost_continuous - J) <= rel * J
    x = lambda t: math.sqrt((1 + t) ** 2 + 1)  # noqa: E731
    assert abs(r.decay_rate - (math.log(x(H)) - math.log(x(H / 2))) / (H / 2)) <= 2 * n * 4 * U / (H / 2)


@pytest.mark.parametrize("mode,h", [("periodic", 0.01), ("petc", 2e-3)])
def test_sampled_schemes_against_the_reference(mode, h):
    d = design("paper-21b")
    z0 = Z0S[1]
    horizon = 2.003  # not a multiple of h: the last piece is a part of a period
    r = simulate(d, z0, horizon=horizon, mode=mode, h=h)
    cost, decay = replay(d, z0, r.event_times, horizon)
    assert abs(r.cost - cost) <= COST_RTOL * cost
    assert abs(r.decay_rate - decay) <= DECAY_ATOL


@pytest.mark.slow
def test_decentralized_against_the_reference():
    from .reference import reference_decentralized

    d = design("paper-19")
    z0 = [1, -1, 0.5, 0.2, 0, 0]
    ev = reference_decentralized(d, z0, n_events=30)
    horizon = float(ev[-1]) + 1e-6
    r = simulate(d, z0, horizon=horizon, mode="decentralized")
    sysm = HybridSystem.from_design(d, mode="decentralized")
    rows = monte_carlo(sysm, z0=np.array([z0]), horizon=horizon, first_events=100).rows
    nodes = rows["first_nodes"][0, : r.n_events]
    np.testing.assert_array_less(np.abs(r.event_times[:30] - ev), event_time_bound(ev))
    cost, decay = replay(d, z0, r.event_times, horizon, nodes=nodes)
    assert abs(r.cost - cost) <= COST_RTOL * cost
    # a short horizon (18 ms): a transmission moved by dt moves log |x| by up to |F| dt, which the decay rate
    # divides by H / 2, for each of the 30 transmissions
    F = np.linalg.norm(closed_loop(d.plant, d.controller).flow_matrix, 2)
    assert abs(r.decay_rate - decay) <= DECAY_ATOL + 2 * F * event_time_bound(ev)[-1] / (horizon / 2)


@pytest.mark.slow
def test_chunks_devices_and_the_queue_change_no_figure():
    d = design("paper-21b")
    z = jaxetc.sample_ball(37, 6, 25.0, seed=4)
    a = monte_carlo(d, z0=z, horizon=3.0, chunk=3, devices=1)  # 3 lanes, a queue of 37
    b = monte_carlo(d, z0=z, horizon=3.0, chunk=64, devices=1)  # one lane per condition
    c = monte_carlo(d, z0=z, horizon=3.0, chunk_size=8)  # chunks of 8 on all devices
    assert a.meta["queue"] > a.meta["chunk"] and c.meta["chunks"] == 5
    # the same arithmetic per lane, up to the order XLA picks for a batch of another width, which may end a
    # localisation on another iterate: each run within the contracts against the reference (COST_RTOL,
    # CONT_RTOL, DECAY_ATOL), so the two within twice them; the mean over 37 conditions adds its sum's rounding
    for x in (a, c):
        np.testing.assert_array_less(np.abs(x.row("cost") - b.row("cost")), 2 * COST_RTOL * b.row("cost"))
        np.testing.assert_array_less(
            np.abs(x.row("cost_continuous") - b.row("cost_continuous")), 2 * CONT_RTOL * b.row("cost_continuous")
        )
        np.testing.assert_array_less(np.abs(x.row("decay_rate") - b.row("decay_rate")), 2 * DECAY_ATOL)
    assert a.summary("cost")["mean"] == pytest.approx(b.summary("cost")["mean"], rel=2 * COST_RTOL + sum_bound(37))


@pytest.mark.slow
def test_float32_accuracy():
    # float32 localises transmissions to ~64 u h (u = 6e-8) and accumulates ~700 of them; the contract is
    # the README's ("Guarantees and their limits": float32's cost within 1e-3 relative of float64, the decay rate within 1e-2)
    d = design("paper-21b")
    for z0 in Z0S:
        a = simulate(d, z0, horizon=5.0)
        b = simulate(d, z0, horizon=5.0, dtype="float32")
        assert abs(b.cost - a.cost) <= F32_COST_RTOL * a.cost
        assert abs(b.decay_rate - a.decay_rate) <= F32_DECAY_ATOL


@pytest.mark.parametrize(
    "cost,match",
    [
        ({"Q": [[1.0]], "R": [[0.0]]}, "2 x 2"),
        ({"Q": [[1.0, 2.0], [0.0, 1.0]]}, "symmetric"),
        ({"Q": [[-1.0, 0.0], [0.0, 1.0]]}, "semidefinite"),
        ({"Q": [[float("nan"), 0.0], [0.0, 1.0]]}, "finite"),
        ({"R": [[-0.5]]}, "semidefinite"),
        ({"S": [[1.0]]}, "unexpected"),
        ([1, 2], "object"),
    ],
)
def test_bad_cost_weights_are_one_line_errors(cost, match, tmp_path):
    doc = paper_design("paper-21b")
    doc["cost"] = cost
    with pytest.raises(jaxetc.InputError, match=match):
        jaxetc.load_design(doc)
    f = tmp_path / "d.json"
    f.write_text(json.dumps(doc).replace("NaN", "NaN"))
    r = subprocess.run(
        [sys.executable, "-m", "jaxetc", "evaluate", str(f), "--samples", "5"], capture_output=True, text=True
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    with pytest.raises(jaxetc.InputError, match="cost Q"):
        monte_carlo("paper-21b", samples=4, horizon=0.1, cost_q=-1.0)


@pytest.mark.slow
def test_cli_figures_and_trajectory(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "jaxetc", *a], capture_output=True, text=True, cwd=tmp_path)  # noqa: E731
    r = run(
        "simulate",
        "paper-21b",
        "--z0",
        "10,-10,0,0,0,0",
        "--horizon",
        "2",
        "--dt",
        "0.05",
        "--json",
        "--csv",
        "traj.csv",
        "--plot",
        "traj.png",
        "--cost-r",
        "0.1",
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("cost", "cost_continuous", "cost_ratio", "decay_rate", "trajectory", "guarantee"):
        assert k in d
    tr = d["trajectory"]
    grid = int(round(2 / 0.05)) + 1
    assert len(tr["t"]) == grid + len(d["event_times"])  # the grid and every transmission
    assert sum(tr["transmission"]) == len(d["event_times"])
    # at a transmission the error is reset and the held input is the controller's output
    i = tr["transmission"].index(1)
    Cc, xc = jaxetc.load_design("paper-21b").controller.C[0], np.asarray(tr["xc"][i])
    # a dot product of 2 terms here and in the kernel: each within 2 u of the sum of the terms' sizes
    assert tr["e"][i] == [0.0, 0.0] and abs(tr["uhat"][i][0] - float(Cc @ xc)) <= 4 * U * float(np.abs(Cc) @ np.abs(xc))
    lines = (tmp_path / "traj.csv").read_text().splitlines()
    assert (
        lines[0].startswith("t,transmission,xp_0,xp_1,xc_0,xc_1,y_0,uhat_0,e_0,e_1,norm_z")
        and len(lines) == len(tr["t"]) + 1
    )
    assert (tmp_path / "traj.png").stat().st_size > 20_000
    r = run("evaluate", "paper-21b", "--samples", "40", "--horizon", "2", "--json", "--out", "ev", "--quiet")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for k in ("cost", "cost_ratio", "decay_rate"):
        assert set(s[k]) >= {"mean", "ci", "quantiles"}
        lo, hi = s[k]["ci"]
        assert lo <= s[k]["mean"] <= hi
    head = (tmp_path / "ev" / "per_ic.csv").read_text().splitlines()[0].split(",")
    for k in ("cost", "cost_continuous", "cost_ratio", "decay_rate"):
        assert k in head
