"""Property tests (Hypothesis) of the summaries that merge: chunks merged in any order and grouping give the
summary of one pass. Counts, minima, maxima and histograms are exact; means and centred moments agree to a
rounding bound derived below (not to what one machine printed)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from jaxetc import summaries as S
from jaxetc.sim.accumulators import Transmissions

U = np.finfo(float).eps / 2

values = st.lists(
    st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([math.nan, math.inf, -math.inf, 0.0])),
    min_size=0,
    max_size=60,
)


@st.composite
def chunked(draw, elements=values):
    """Values, cut into chunks, and a random merge tree over the chunks (a permutation, then pairwise merges of
    random neighbours)."""
    v = draw(elements)
    cuts = sorted(draw(st.lists(st.integers(0, len(v)), max_size=6)))
    bounds = [0, *cuts, len(v)]
    chunks = [v[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    order = draw(st.permutations(range(len(chunks))))
    picks = draw(st.lists(st.integers(0, 10**6), min_size=len(chunks), max_size=len(chunks)))
    return v, [chunks[i] for i in order], picks


def merged(parts, merge, picks):
    parts = list(parts)
    k = 0
    while len(parts) > 1:
        i = picks[k % len(picks)] % (len(parts) - 1)
        parts[i : i + 2] = [merge(parts[i], parts[i + 1])]
        k += 1
    return parts[0]


def moment_bound(v, merges):
    """Rounding of the mean and the centred second moment of finite values `v`: NumPy's pairwise sums err by at most
    about log2(n) u sum|v| (we allow n u, coarser and simpler), and each of `merges` Chan updates adds a few
    roundings of terms of the same size; the m2 terms are squares of values, so its bound scales with sum v^2. Below
    the normal range a rounding errs by up to half the subnormal spacing whatever the size (an absolute 2.5e-324: a
    mean of subnormal values differed by 5e-324 between two groupings), so each bound also has that many of it."""
    f = np.asarray([x for x in v if math.isfinite(x)], float)
    n = max(f.size, 1)
    big = float(np.max(np.abs(f))) if f.size else 0.0
    tiny = 8 * (n + merges) * float(np.finfo(float).smallest_subnormal)
    return 8 * (n + merges) * U * big + tiny, 16 * (n + merges) * U * (float(np.sum(f * f)) + n * big * big) + tiny


@settings(max_examples=150, deadline=None)
@given(chunked())
def test_moments_merge_in_any_order_and_grouping(case):
    v, chunks, picks = case
    one = S.moments(v)
    m = merged([S.moments(c) for c in chunks], S.merge_moments, picks)
    assert m["n"] == one["n"] and m["min"] == one["min"] and m["max"] == one["max"]
    tol_mean, tol_m2 = moment_bound(v, len(chunks))
    assert abs(m["mean"] - one["mean"]) <= tol_mean
    assert abs(m["m2"] - one["m2"]) <= tol_m2


@settings(max_examples=150, deadline=None)
@given(chunked())
def test_histograms_and_figure_summaries_merge_exactly(case):
    v, chunks, picks = case
    np.testing.assert_array_equal(merged([S.histogram(c) for c in chunks], S.merge_sum, picks), S.histogram(v))
    f = merged([S.figure_partial(c) for c in chunks], S.figure_merge, picks)
    one = S.figure_final(S.figure_partial(v))
    fin = S.figure_final(f)
    assert fin["n"] == one["n"]
    # quantiles 0 and 1 are the exact minimum and maximum; the others are read from the (exact) histogram
    # and the moments' min and max only, so they agree exactly
    assert fin["quantiles"] == one["quantiles"]


pairs = st.lists(st.tuples(st.floats(0, 1e3), st.integers(0, 50)), max_size=60)


# subnormal values, found by Hypothesis on a clean clone (their means differ by 5e-324 between two groupings)
_SUBNORMAL = (
    [(0.0, 0), (2.225073858507e-311, 0), (5e-324, 0)],
    [[(0.0, 0)], [(2.225073858507e-311, 0), (5e-324, 0)]],
    [0, 0],
)


@settings(max_examples=150, deadline=None)
@given(chunked(pairs))
@example(_SUBNORMAL)
def test_comoments_and_the_pooled_ratio_merge(case):
    v, chunks, picks = case
    arr = lambda c, j: np.array([x[j] for x in c], float)  # noqa: E731
    one = S.comoments(arr(v, 0), arr(v, 1))
    m = merged([S.comoments(arr(c, 0), arr(c, 1)) for c in chunks], S.merge_comoments, picks)
    assert m["n"] == one["n"]
    tol_s, tol_css = moment_bound(list(arr(v, 0)), len(chunks))
    tol_m, tol_cmm = moment_bound(list(arr(v, 1)), len(chunks))
    assert abs(m["ms"] - one["ms"]) <= tol_s and abs(m["mm"] - one["mm"]) <= tol_m
    assert abs(m["css"] - one["css"]) <= tol_css and abs(m["cmm"] - one["cmm"]) <= tol_cmm
    assert abs(m["csm"] - one["csm"]) <= math.sqrt(tol_css * tol_cmm) + tol_css + tol_cmm


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 40), st.floats(0.0, 5.0), st.floats(0.001, 0.5)), min_size=1, max_size=40),
    st.lists(st.integers(0, 40), max_size=5),
    st.randoms(use_true_random=False),
)
def test_the_transmission_summary_merges_in_any_order(conds, cuts, rnd):
    """The accumulator's own partial results (counts, pooled ratio, per-figure summaries) over chunks of
    per-condition rows, merged in a shuffled order, give the one-pass figures: integers exactly."""
    n = np.array([c[0] for c in conds])
    t_first = np.where(n >= 1, [c[1] for c in conds], np.nan)
    t_last = np.where(n >= 1, t_first + np.maximum(n - 1, 0) * [c[2] for c in conds], np.nan)
    two = n >= 2
    rows = {
        "n_events": n,
        "t_first": t_first,
        "t_last": t_last,
        "iet_min": np.where(two, [c[2] for c in conds], np.nan),
        "iet_max": np.where(two, [c[2] for c in conds], np.nan),
        "iet_mean": np.where(two, (t_last - t_first) / np.maximum(n - 1, 1), np.nan),
    }
    acc = Transmissions()
    one = acc.finalize(acc.summarize(rows, {}))
    bounds = sorted({0, len(conds), *[min(c, len(conds)) for c in cuts]})
    parts = [acc.summarize({k: v[a:b] for k, v in rows.items()}, {}) for a, b in zip(bounds[:-1], bounds[1:])]
    rnd.shuffle(parts)
    fin = acc.finalize(merged(parts, acc.merge, [rnd.randrange(10**6) for _ in parts]))
    assert fin["samples"] == one["samples"] and fin["transmissions"] == one["transmissions"]
    assert fin["tau_min"] == one["tau_min"] or (math.isnan(fin["tau_min"]) and math.isnan(one["tau_min"]))
    for k in ("tau_avg", "tau_avg_per_ic"):
        a, b = fin[k], one[k]
        assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 64 * len(conds) * U * max(abs(b), 1.0)


# values whose deviations' squares are normal floats (a nonzero deviation is at least the spacing of 1e-100, whose
# square is 1e-232): scaling them by a power of two scales every sum and square exactly, with no subnormal rounding
normal_values = st.lists(
    st.one_of(st.floats(-1e6, 1e6, allow_nan=False).filter(lambda x: x == 0 or abs(x) >= 1e-100), st.just(0.0)),
    min_size=0,
    max_size=60,
)


@settings(max_examples=150, deadline=None)
@given(chunked(normal_values), st.integers(0, 700))
@example(([1.0, -1.0, 3.0], [[1.0, -1.0], [3.0]], [0, 0]), 600)
def test_the_interval_scales_with_the_values_beyond_the_squares_range(case, e):
    """Values times 2^e give the interval times 2^e, bit for bit, however the chunks merge: up to e = 700 (values to
    5e216, whose squares are beyond float64; the interval was -inf..inf there before the moments kept a scale), and
    the moments below 2^400 are kept as before (k = 0)."""
    v, chunks, picks = case
    parts = [S.figure_partial(c) for c in chunks]
    big = [S.figure_partial(np.ldexp(np.asarray(c, float), e)) for c in chunks]
    f, g = S.figure_final(merged(parts, S.figure_merge, picks)), S.figure_final(merged(big, S.figure_merge, picks))
    for a, b in zip(f["ci"], g["ci"]):
        assert (math.isnan(a) and math.isnan(b)) or math.ldexp(a, e) == b
    assert (math.isnan(f["mean"]) and math.isnan(g["mean"])) or math.ldexp(f["mean"], e) == g["mean"]
    m = S.moments(v)
    assert m["k"] == 0 and S.second_moment(m) == m["m2"]
    if len(v) >= 2 and np.ptp(v) > 0 and e >= 600:
        assert all(math.isfinite(x) for x in g["ci"])
