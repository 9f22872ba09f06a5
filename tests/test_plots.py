"""Every kind of figure jaxetc draws, checked from the figure objects as a reader would look at them: no offset
notation on an axis ("1e-15+1.14e-2" over ticks 0.999 .. 0.500), no tick labels running into each other, no
point labels on top of each other."""

from __future__ import annotations

import types

import numpy as np
import pytest

import jaxetc
from jaxetc import plots


def _overlaps(boxes):
    return [(i, j) for i in range(len(boxes)) for j in range(i + 1, len(boxes)) if boxes[i].overlaps(boxes[j])]


def assert_readable(fig):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    for k, ax in enumerate(fig.axes):
        for name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            off = axis.get_offset_text().get_text()
            assert off == "", f"axes {k} {name}: offset/multiplier text {off!r}"
            lo, hi = sorted(ax.get_xlim() if name == "x" else ax.get_ylim())
            labels = [
                t
                for t, v in zip(axis.get_majorticklabels(), axis.get_majorticklocs())
                # a tick on the axis' limit, up to the rounding of matplotlib's tick steps (a tick is lo + k step,
                # k < 100 here: 2 k u of |hi|, which 1e-12 exceeds tenfold for any k)
                if t.get_visible() and t.get_text() and lo - 1e-12 * abs(hi) <= v <= hi + 1e-12 * abs(hi)
            ]
            labels += [t for t in axis.get_minorticklabels() if t.get_visible() and t.get_text()]
            bad = _overlaps([t.get_window_extent(r) for t in labels])
            assert not bad, (
                f"axes {k} {name}: tick labels overlap: {[(labels[i].get_text(), labels[j].get_text()) for i, j in bad]}"
            )
        texts = [t for t in ax.texts if t.get_visible() and t.get_text()]
        bad = _overlaps([t.get_window_extent(r) for t in texts])
        assert not bad, f"axes {k}: labels overlap: {[(texts[i].get_text(), texts[j].get_text()) for i, j in bad]}"


def test_figure_two_with_every_interval_equal_to_T():
    # paper-19's intervals all equal T (rounding noise only): the axis is plain seconds, padded around T
    traj = jaxetc.simulate(jaxetc.load_design("paper-19"), [10, -10, 0, 0, 0, 0], horizon=2.0, dt=0.01)
    fig = plots.trajectory(traj)
    assert_readable(fig)
    lo, hi = fig.axes[-1].get_ylim()
    assert lo < traj.T < hi and hi - lo > 0.1 * traj.T


@pytest.mark.slow
@pytest.mark.parametrize("design, mode", [("paper-21b", None), ("paper-19", None), ("paper-21b", "decentralized")])
def test_histograms(design, mode):
    r = jaxetc.monte_carlo(design, samples=64, horizon=5.0, histogram=True, mode=mode)
    assert_readable(plots.montecarlo_histograms(r))


CLUSTER = [
    ("ours_19", 0.0114, 8.1e4),
    ("ours_19_polish", 0.0436, 6.2e4),
    ("ours_19_tuned", 0.0433, 6.3e4),
    ("ours_21a", 0.0115, 8.0e4),
    ("ours_21a_polish", 0.0431, 6.3e4),
    ("ours_21a_tuned", 0.0439, 6.2e4),
    ("ours_21b", 0.0266, 8.2e4),
    ("time_triggered", 0.0113, 6.6e4),
    ("petc_1e-4", 0.0079, 8.3e4),
    ("donkers_heemels", 0.0121, 4.3e4),
    ("ours_21b_auto", 0.108, 5.2e3),
    ("emulation_lqg", 0.057, 250.0),
]


def test_tradeoff_labels_do_not_overlap():
    ref = [("paper_19", 0.0114, 4.7e4), ("paper_21a", 0.0116, 4.6e4), ("paper_21b", 0.0264, 5.9e4)]
    assert_readable(plots.tradeoff(CLUSTER, reference=ref))
    # a pile of labels on one spot: those that cannot be placed become numbers, listed under the axes
    pile = [(f"design_{i}", 0.02 + 1e-6 * i, 1e3 * (1 + 1e-6 * i)) for i in range(30)]
    assert_readable(plots.tradeoff(pile))


def test_sweep_with_one_time_scale_has_no_colorbar():
    rows = [
        {
            "certified": "True",
            "tau_avg": 0.02 + 0.001 * i,
            "T": 0.01 + 0.0005 * i,
            "cost": 1e4 / (i + 1),
            "time_scale": 1.0,
            "eps_mu": 10.0**i,
        }
        for i in range(6)
    ]
    fig = plots.sweep_front(rows, None)
    assert len(fig.axes) == 3  # no colour bar of a single value
    assert_readable(fig)
    rows[0]["time_scale"] = 0.1
    assert len(plots.sweep_front(rows, None).axes) == 4


def test_tune_band_never_below_the_guaranteed_T():
    rows = [
        {
            "certified": True,
            "eps1": e,
            "T": 0.01,
            "tau_avg": 0.0102,
            "tau_avg_ci": [0.0095, 0.0109],
            "cost_ratio": 1.1,
            "decay_rate": -0.3,
        }
        for e in (0.1, 1.0, 10.0)
    ]
    res = types.SimpleNamespace(rows=rows, best=types.SimpleNamespace(eps1=1.0), samples=10, horizon=1.0)
    fig = plots.tune_family(res)
    assert_readable(fig)
    band = [c for c in fig.axes[0].collections if c.get_label().startswith("95% CI")][0]
    ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert ys.min() >= 0.01


def test_large_counts_need_no_multiplier():
    # the pooled histogram of many conditions counts millions of intervals: plain tick labels, no "1e6" above
    fig, ax = plots.figure()
    ax.bar([1, 2, 3], [3.5e6, 1e5, 2e6])
    ax.plot([0, 1], [1e-5, 2e-5])
    plots._finish(fig, None)
    assert_readable(fig)
