"""The design document's round trip (Hypothesis): any document jaxetc writes reads back to the same design, and
writing that again gives the same JSON; rule kinds and their parameters included."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxetc.document import Design, design_from_dict
from jaxetc.model import Controller, Plant

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def designs(draw):
    n = draw(st.integers(1, 3))
    nu = draw(st.integers(1, 2))
    ny = draw(st.integers(1, 2))
    mat = lambda r, c: np.array(draw(st.lists(finite, min_size=r * c, max_size=r * c)), float).reshape(r, c)  # noqa: E731
    plant = Plant(mat(n, n), mat(n, nu), mat(ny, n))
    ctrl = Controller(mat(n, n), mat(n, ny), mat(nu, n))
    gamma = draw(st.floats(1e-3, 1e6))
    eps1 = draw(st.floats(1e-6, 1e6))
    T = draw(st.floats(1e-6, 10.0))
    kind = draw(st.sampled_from(["rule14", "periodic", "petc", "decentralized", "quadratic", None]))
    extra = {}
    if kind is not None:
        extra["kind"] = kind
    if kind in ("periodic", "petc") or draw(st.booleans()):
        extra["h"] = draw(st.floats(1e-4, 1.0))
    if kind == "decentralized":
        extra["sigma"] = [draw(st.floats(0, 1)), draw(st.floats(0, 1))]
        extra["eps"] = [draw(st.floats(0, 1)), draw(st.floats(0, 1))]
    if kind == "quadratic":
        nz = 2 * n + ny + nu
        Q = mat(nz, nz)
        extra["Q"] = (0.5 * (Q + Q.T)).tolist()
        extra["offset"] = draw(st.floats(0, 10))
        extra.pop("h", None)
    return Design(
        plant=plant,
        controller=ctrl,
        gamma=gamma,
        eps1=eps1,
        T=T,
        trigger_extra=extra,
        info={"note": draw(st.text(max_size=8))},
    )


@settings(max_examples=120, deadline=None)
@given(designs())
def test_a_written_document_reads_back_to_the_same_design(d):
    doc = json.loads(d.to_json())
    back = design_from_dict(doc)
    for k in ("A", "B", "C"):
        np.testing.assert_array_equal(getattr(back.plant, k), getattr(d.plant, k))
        np.testing.assert_array_equal(getattr(back.controller, k), getattr(d.controller, k))
    assert (back.gamma, back.eps1, back.T) == (d.gamma, d.eps1, d.T)
    assert back.trigger_extra == json.loads(json.dumps(d.trigger_extra))
    assert back.info == d.info
    assert json.loads(back.to_json()) == doc  # written again: the same document
