"""The Monte Carlo driver as plan, run and merge (`stats.driver`): a run is described by a frozen `RunSpec`
(`stats.spec`) whose key holds what determines the results and nothing of how they are executed, and
`monte_carlo` is the composition of `plan_run`, `run_chunks` and `merge_chunks`, so that its parts give the same
result used one by one, the chunks merged in any order."""

from __future__ import annotations

import dataclasses
import pickle
import time

import numpy as np
import pytest

import jaxetc
from jaxetc.progress import Progress
from jaxetc.stats import driver

KW = dict(
    samples=40,
    radius=25.0,
    horizon=0.5,
    seed=3,
    z0=None,
    chunk=None,
    devices=None,
    dtype="float64",
    first_events=0,
    max_steps=None,
    capacity_fraction=1 / 32,
    histogram=False,
    cost=True,
    keep_rows=True,
    chunk_size=16,
    store=None,
)


def _spec(system=None, **over):
    system = system or driver.run_system("paper-21b", None, None, None, None, None, None, None, None, None, None, None)
    return driver.plan_run(system, None, **{**KW, **over})


def test_the_run_spec_is_frozen_and_travels():
    spec, _ = _spec()
    for group, field in ((spec, "model"), (spec.sampling, "n"), (spec.recording, "control"), (spec.execution, "chunk")):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(group, field, None)
    back = pickle.loads(pickle.dumps(spec))
    assert back.key == spec.key and back.sampling.n == 40 and back.execution.chunk == 16


def test_the_key_holds_what_determines_the_results_and_not_how_they_run():
    base = _spec()[0].key
    # lanes per device and devices do not change a condition's result (tests/test_sim.py, test_environment.py)
    assert _spec(chunk=8)[0].key == base
    assert _spec(devices=1)[0].key == base
    # every argument that changes the results changes the key
    changed = [
        dict(seed=4),
        dict(samples=41),
        dict(radius=20.0),
        dict(horizon=0.6),
        dict(first_events=3),
        dict(histogram=True),
        dict(cost=False),
        dict(chunk_size=8),
        dict(max_steps=10_000),
        dict(capacity_fraction=0.5),
        dict(dtype="float32"),
        dict(z0=np.ones((3, 6))),
    ]
    keys = [_spec(**c)[0].key for c in changed]
    assert base not in keys and len(set(keys)) == len(keys)
    other = driver.run_system("paper-21a", None, None, None, None, None, None, "0.1", None, None, None, None)
    assert _spec(other)[0].key not in keys + [base]


def test_the_parts_of_monte_carlo_give_its_result_merged_in_any_order():
    whole = jaxetc.monte_carlo("paper-21b", **{k: v for k, v in KW.items() if k not in ("z0", "store")})
    system = driver.run_system("paper-21b", None, None, None, None, None, None, None, None, None, None, None)
    spec, pl = driver.plan_run(system, None, **KW)
    assert pl.chunks == 3
    results = [driver.run_chunk(spec, i) for i in range(pl.chunks)]
    # run_chunks hands them on in chunk order whatever the order in which they finish
    order = []

    class Reversed:
        workers, devices_per_worker = 1, None

        def map_unordered(self, fn, shared, items):
            for i in reversed(list(items)):
                order.append(i)
                yield results[i]

    clock = driver._Clock(start=time.perf_counter(), computed=[])
    came = list(driver.run_chunks(spec, pl, None, Reversed(), Progress(40, "", enabled=False), clock))
    assert order == [2, 1, 0] and [r["index"] for r in came] == [0, 1, 2] and clock.computed == [0, 1, 2]
    merged = driver.merge_chunks(spec, came, keep_rows=True)
    figs = driver.finalize(spec, merged.partial)
    assert figs.keys() == whole.figures.keys()
    for k in ("tau_min", "tau_avg", "samples", "transmissions"):
        assert figs[k] == whole.figures[k], k  # the same chunks, merged in the same order: the same bits
    rows = np.concatenate([c["n_events"] for c in merged.rows])
    assert np.array_equal(rows, whole.row("n_events"))
