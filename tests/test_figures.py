"""The figure registry: a figure defined here, in a test file, with no library file touched, appears in the
result, its JSON summary and per_ic.csv; jaxetc's own columns are those of the previous releases."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import jaxetc
from jaxetc.stats import figures as F
from jaxetc.status import Status

from .helpers import U, cli, sum_bound

RATE = F.Figure(
    "transmission_rate",
    "transmissions per second of horizon",
    summary=True,
    compute=lambda rows, info: rows["n_events"] / info["horizon"],
)
SPAN = F.Figure(
    "event_span", "t_last - t_first (s)", horizon=True, compute=lambda rows, info: rows["t_last"] - rows["t_first"]
)


@pytest.fixture
def extra_figures():
    for f in (RATE, SPAN):
        F.register(f)
    yield
    for f in (RATE, SPAN):
        F.unregister(f.name)


def test_the_builtin_columns_are_unchanged():
    """The nominal columns, in their order, then that of lost packets and those of a disturbance or noise (issue 20),
    which only a run with them writes (per_ic.csv writes the figures its rows have)."""
    env = ["lost", "bursts", "l2_x", "l2_w", "l2_gain", "l2_gain_cost", "ultimate_bound"]
    assert F.csv_columns()[-len(env) :] == env
    assert F.csv_columns()[: -len(env)] == [
        "ic",
        "n_events",
        "t_first",
        "iet_min",
        "iet_mean",
        "iet_max",
        "status",
        "unresolved_scans",
        "cost",
        "cost_continuous",
        "cost_ratio",
        "decay_rate",
    ]
    assert F.summarised() == (
        "cost",
        "cost_continuous",
        "cost_ratio",
        "decay_rate",
        "lost",
        "bursts",
        "l2_gain",
        "l2_gain_cost",
        "ultimate_bound",
    )
    assert F.row_bytes() == 19 * 8


def test_a_registered_figure_is_in_the_result_the_json_and_the_csv(extra_figures, tmp_path, capsys):
    H = 2.0
    r = jaxetc.monte_carlo("paper-21b", samples=40, horizon=H, seed=1, chunk_size=16)
    np.testing.assert_array_equal(r.row("transmission_rate"), r.n_events / H)
    s = r.summary("transmission_rate")
    # two sums of the same 40 terms in other orders (chunks of 16 merged, numpy's pairwise), and the quotients
    assert s["n"] == 40 and s["mean"] == pytest.approx(np.mean(r.n_events) / H, rel=sum_bound(40) + 4 * U)
    assert r.to_dict()["transmission_rate"]["mean"] == s["mean"]
    np.testing.assert_array_equal(r.row("event_span"), r.t_last - r.t_first)
    out = tmp_path / "ev"
    rc, _, err = cli(
        capsys, "evaluate", "paper-21b", "--samples", "40", "--horizon", H, "--seed", "1", "--quiet", "--out", out
    )
    assert rc == 0, err
    with open(out / "per_ic.csv") as f:
        table = list(csv.DictReader(f))
    assert [float(x["transmission_rate"]) for x in table] == list(r.row("transmission_rate"))
    assert "event_span" in table[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transmission_rate"]["mean"] == s["mean"]  # JSON writes a float exactly (repr)


def test_a_horizon_figure_is_nan_where_the_trajectory_was_cut(extra_figures):
    r = jaxetc.monte_carlo("paper-21b", samples=8, horizon=5.0, max_steps=3)  # every condition hits the step limit
    assert np.all(r.status == int(Status.MAX_STEPS))
    assert np.all(np.isnan(r.row("event_span"))) and np.all(np.isfinite(r.row("transmission_rate")))


def test_registration_is_checked():
    with pytest.raises(jaxetc.InputError, match="registered already"):
        F.register(F.Figure("cost", "another cost"))
    with pytest.raises(jaxetc.InputError, match="jaxetc's own"):
        F.unregister("cost")
    with pytest.raises(jaxetc.InputError, match="Figure.fmt"):
        F.Figure("x", fmt="text")
