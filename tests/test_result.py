"""MonteCarloResult is immutable and comparable: equal data compare equal (timings aside), nothing of it can be
changed in place, and its JSON never lets the run's settings replace a figure; its quantiles have float keys."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import jaxetc


@pytest.fixture(scope="module")
def runs():
    run = lambda seed: jaxetc.monte_carlo("paper-21b", samples=24, horizon=1.0, seed=seed)  # noqa: E731
    return run(0), run(0), run(1)


def test_equal_runs_are_equal_and_others_are_not(runs):
    a, b, c = runs
    assert a == b and not (a != b)  # the same data, other timings
    assert a != c
    assert a != 3 and a.__eq__(3) is NotImplemented
    with pytest.raises(TypeError):
        hash(a)


def test_nothing_changes_in_place(runs):
    a = runs[0]
    tau = a.tau_avg
    with pytest.raises(TypeError):
        a.figures["tau_avg"] = 99  # type: ignore[index]
    with pytest.raises(TypeError):
        a.figures["cost"]["mean"] = 0.0  # type: ignore[index]
    with pytest.raises(ValueError):
        a.n_events[0] = 7
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.horizon = 2.0  # type: ignore[misc]
    assert a.tau_avg == tau
    s = a.summary("cost")  # what a caller gets is its own copy
    s["mean"] = 0.0
    assert a.summary("cost")["mean"] != 0.0


def test_the_json_is_plain_and_meta_never_replaces_a_figure(runs):
    a = runs[0]
    fake = dataclasses.replace(a, meta={**a.meta, "tau_avg": -1.0})
    d = fake.to_dict()
    assert d["tau_avg"] == a.tau_avg
    json.dumps(d, allow_nan=True)  # plain dicts and lists
    assert isinstance(d["tau_avg_ci"], list) and isinstance(d["cost"], dict)
    assert np.isfinite(d["cost"]["mean"])


def test_quantiles_have_float_keys():
    import jaxetc

    r = jaxetc.monte_carlo(jaxetc.load_design("paper-21b"), samples=16, horizon=0.5, seed=0)
    q = r.quantiles()
    assert set(q) == {"iet_mean", "iet_min", "events", "t_first"}
    assert all(isinstance(k, float) for d in q.values() for k in d) and 0.5 in q["iet_mean"]
    assert q["iet_mean"][0.5] == r.figures["quantiles"]["iet_mean"]["0.5"]
