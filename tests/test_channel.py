"""Lost packets (jaxetc/channel.py): counter-based draws, the kernel against an independent reference, invariance
to chunks and devices, p = 0 bit-identical, and the refusals."""

import numpy as np
import pytest

import jaxetc
from jaxetc.channel import Loss, lost_mask, parse_loss
from jaxetc.errors import InputError

from .helpers import cli, dwell_bound, event_time_bound, refused
from .reference import reference_events
from .test_sim import Z0S

M64 = (1 << 64) - 1


def _mix(x):
    # SplitMix64's finaliser (Steele, Lea, Flood 2014), written here apart from jaxetc's
    x = (x + 0x9E3779B97F4A7C15) % (1 << 64)
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) % (1 << 64)
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) % (1 << 64)
    return x ^ (x >> 31)


def _lost(p, m, seed, gid):
    """The documented rule: transmission k of condition gid is lost when u(seed, gid, k) < p, at most m in a row."""
    key = _mix(_mix(seed) ^ gid)
    run, memo = 0, {}

    def lost(k):
        nonlocal run
        if k not in memo:
            assert k == len(memo)  # asked in order
            u = (_mix(key ^ k) >> 11) / 2.0**53
            lo = u < p and (m == 0 or run < m)
            run = run + 1 if lo else 0
            memo[k] = lo
        return memo[k]

    return lost


@pytest.mark.slow
@pytest.mark.parametrize("p,m", [(0.3, 0), (0.6, 2)])
def test_transmission_times_agree_with_reference(p, m):
    d = jaxetc.load_design("paper-21b")
    for seed, z0 in ((0, Z0S[0]), (5, Z0S[2])):
        ref = reference_events(d, z0, 120, horizon=20, lost=_lost(p, m, seed, 0))
        ours = jaxetc.simulate(d, z0, horizon=20, loss=Loss(p, m), seed=seed).event_times[:120]
        assert ours.size == ref.size == 120
        # the same error bound as rule (14)'s test against this reference (tests/test_sim.py): a localisation error of
        # 1e-12 s per transmission adding up, and the rounding of t_k; twice for the two simulators
        np.testing.assert_array_less(np.abs(ours - ref), 2 * event_time_bound(ref))
        # losses happened, and the kernel's pattern is the documented one: a lost transmission leaves e, so the next
        # one comes at once after the dwell time
        mask = lost_mask(Loss(p, m), seed, 0, 120)
        f = _lost(p, m, seed, 0)
        assert mask.any() and mask.tolist() == [f(k) for k in range(120)]
        iet = np.diff(ours)
        np.testing.assert_array_less(np.abs(iet[mask[:-1]] - d.T), dwell_bound(ours[1:][mask[:-1]], d.T))
        if m:
            edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))  # starts and ends of the runs of losses
            runs = edges[1::2] - edges[::2]
            assert runs.max() == m


@pytest.mark.slow
def test_no_loss_is_bit_identical_and_loss_changes_the_figures():
    d = jaxetc.load_design("paper-21b")
    kw = dict(samples=300, seed=2, horizon=10.0)
    a = jaxetc.monte_carlo(d, **kw)
    b = jaxetc.monte_carlo(d, loss=0.0, **kw)
    for k in ("n_events", "t_first", "t_last", "iet_min", "cost", "decay_rate"):
        np.testing.assert_array_equal(a.rows[k], b.rows[k])
    assert a.tau_avg == b.tau_avg
    c = jaxetc.monte_carlo(d, loss="0.3", **kw)
    assert c.tau_avg < a.tau_avg and abs(c.tau_min - d.T) <= dwell_bound(10.0, d.T)


@pytest.mark.slow
def test_draws_do_not_depend_on_chunks_devices_or_other_conditions():
    d = jaxetc.load_design("paper-21b")
    kw = dict(samples=200, seed=4, horizon=5.0, loss="0.4:3")
    a = jaxetc.monte_carlo(d, **kw)
    b = jaxetc.monte_carlo(d, chunk_size=48, devices=1, **kw)
    for k in ("n_events", "t_first", "t_last", "iet_min", "cost"):
        np.testing.assert_array_equal(a.rows[k], b.rows[k], err_msg=k)
    # the first conditions in a run of their own: the same draws (the same indices and seed), so the same
    # transmissions; their times within the bound of two localisations per transmission (another batch of lanes
    # may round differently)
    z = a.rows["z0"][:3]
    c = jaxetc.monte_carlo(d, z0=z, seed=4, horizon=5.0, loss="0.4:3")
    np.testing.assert_array_equal(c.rows["n_events"], a.rows["n_events"][:3])
    for i in range(3):
        tl = a.rows["t_last"][i]
        assert abs(c.rows["t_last"][i] - tl) <= 2 * event_time_bound(np.full(a.rows["n_events"][i], tl))[-1]
    # another seed: other losses
    e = jaxetc.monte_carlo(d, z0=z, seed=5, horizon=5.0, loss="0.4:3")
    assert not np.array_equal(e.rows["n_events"], c.rows["n_events"])


def test_parse_and_refusals(capsys):
    assert parse_loss("0.25") == Loss(0.25) and parse_loss("0.5:3") == Loss(0.5, 3) and parse_loss(None) is None
    for bad, msg in [("1", r"\[0, 1\)"), ("-0.1", r"\[0, 1\)"), ("0.5:-1", "M"), ("x", "--loss P"), ("0.1:2:3", "P:M")]:
        with pytest.raises(InputError, match=msg):
            parse_loss(bad)
    refused(capsys, "evaluate", "paper-21b", "--samples", "4", "--loss", "1.5", match=r"--loss")
    refused(capsys, "simulate", "paper-21b", "--z0", "1,1,1,1,1,1", "--loss", "0.2:x", match=r"--loss")
    rc, out, err = cli(capsys, "simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--horizon", "2", "--loss", "0.3")
    assert rc == 0, err
    assert "nominal" in out + err  # the guarantee is Theorem 1's for a loop without losses, and says so


@pytest.mark.slow
def test_compare_with_losses_records_them(capsys):
    rc, out, err = cli(
        capsys, "compare", "paper-21b", "--rules", "rule14,periodic", "--samples", "16", "--horizon", "2",
        "--loss", "0.2", "--quiet",
    )  # fmt: skip
    assert rc == 0, err
    assert "lost packets: 0.2" in out and "nominal" in out
    from jaxetc.studies.compare import compare

    res = compare("paper-21b", ["rule14"], samples=16, horizon=2.0, loss="0.2")
    assert res.to_dict()["loss"] == {"p": 0.2, "m": 0}
    alone = jaxetc.monte_carlo("paper-21b", samples=16, horizon=2.0, seed=0, loss="0.2")
    assert res.rows[0]["tau_avg"] == alone.tau_avg
    assert res.rows[0]["lost"] == alone.summary("lost")["mean"] and "lost" in res.columns
    head = next(x for x in out.splitlines() if x.split()[:2] == ["rule", "guarantee"])
    assert head.split()[-1] == "lost"


def test_the_most_consecutive_losses_fit_the_kernels_counter():
    """M of `--loss P:M` is counted in an int32 in the kernel: a larger M is refused in one line (it wrapped around,
    2^31 ran as no limit at all and 2^32 + 1 as M = 1), the largest is taken."""
    assert parse_loss("0.5:2147483647") == Loss(0.5, 2**31 - 1)
    for bad in ("0.5:2147483648", "0.5:1e30"):
        with pytest.raises(jaxetc.InputError, match=r"--loss M: expected an integer of at most 2,147,483,647"):
            parse_loss(bad)
    with pytest.raises(jaxetc.InputError, match=r"loss M \(most consecutive losses\): expected an integer of at most"):
        Loss(0.5, 2**32 + 1)


def test_a_refused_compare_leaves_no_staging_folder(capsys, tmp_path):
    """compare --out DIR refused after its folder was set up (a delay not below a rule's T) leaves nothing behind: no
    `.DIR.jaxetc-partial`, which would have blocked the corrected command."""
    from .helpers import refused

    out = tmp_path / "c"
    refused(capsys, "compare", "paper-21b", "--rules", "rule14", "--samples", 4, "--horizon", 0.5, "--delay", 0.05,
            "--out", out, match="--delay: d = 0.05 s is not below the dwell time")  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "rule,env",
    [
        ("rule14", None),
        ("periodic", None),
        ("rule14", "gauss:std=0.5:hold=0.01"),
        ("periodic", "gauss:std=0.5:hold=0.01"),
    ],
)
def test_the_lost_count_is_the_documented_draws(rule, env):
    """`lost`, per condition, counts the transmissions within the horizon that the documented draws (written apart
    here, `_lost`) lose, in each of the kernel's four bodies (continuous and sampled, nominal and under a signal)."""
    res = jaxetc.monte_carlo("paper-21b", samples=24, horizon=1.0, seed=7, mode=rule, loss="0.4:2", disturbance=env)
    n, lost = res.rows["n_events"], res.rows["lost"]
    draws = [_lost(0.4, 2, 7, i) for i in range(n.size)]
    ref = [sum(f(k) for k in range(int(n_i))) for f, n_i in zip(draws, n)]
    assert lost.tolist() == ref and 0 < lost.sum() < n.sum()
    # the summary's mean of 24 integers: exact sums, one rounding in each step of the merge
    assert abs(res.summary("lost")["mean"] - np.mean(ref)) <= 24 * np.finfo(float).eps * np.mean(ref)


def test_no_loss_has_no_lost_figure():
    res = jaxetc.monte_carlo("paper-21b", samples=8, horizon=0.5, seed=7)
    assert "lost" not in res.rows and "lost" not in res.to_dict().get("figures", {})


def test_simulate_counts_and_marks_its_lost_packets_for_its_seed(capsys, tmp_path):
    """`simulate --loss` prints and records the lost packets, its `--seed` picks the draws (those of condition 0 of
    that seed), and the trajectory's `lost` column marks exactly the lost transmissions."""
    import csv
    import json

    seen = []
    for seed in (0, 3):
        path = tmp_path / f"t{seed}.csv"
        rc, out, err = cli(capsys, "simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--horizon", "1", "--loss",
                           "0.3:2", "--seed", seed, "--json", "--csv", path)  # fmt: skip
        assert rc == 0, err
        rec = json.loads(out)
        f = _lost(0.3, 2, seed, 0)
        mask = [f(k) for k in range(rec["n_events"])]
        assert rec["lost"] == sum(mask) > 0 and rec["seed"] == seed  # the JSON alone says which draws
        with open(path) as fh:
            rows = list(csv.DictReader(fh))
        ev = [r for r in rows if float(r["transmission"]) == 1]
        assert [float(r["lost"]) == 1 for r in ev] == mask
        assert all(float(r["lost"]) == 0 for r in rows if float(r["transmission"]) == 0)
        seen.append(mask)
        rc, out, err = cli(capsys, "simulate", "paper-21b", "--z0", "10,-10,0,0,0,0", "--horizon", "1", "--loss",
                           "0.3:2", "--seed", seed)  # fmt: skip
        assert f"lost packets: {sum(mask)} of the {len(mask)} transmissions" in out
    assert seen[0] != seen[1]
