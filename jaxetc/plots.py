"""Every plot jaxetc draws, in one style: units on every axis, log axes where values span decades, files
written whole (`outputs.save_figure`). Results hold data; this module draws them. matplotlib is imported
lazily, with the non-interactive Agg back end where a file is written.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "figure",
    "montecarlo_histograms",
    "trajectory",
    "tune_family",
    "sweep_front",
    "tradeoff",
    "bench",
    "pareto_mask",
]


def _plt():
    import os
    import sys

    if not os.environ.get("MPLCONFIGDIR") and "matplotlib" not in sys.modules:
        # a read-only home: matplotlib would warn on every run that it made a temporary folder; give it one quietly
        home = os.path.join(os.path.expanduser("~"), ".config")
        if not os.access(home if os.path.isdir(home) else os.path.expanduser("~"), os.W_OK):
            import tempfile

            os.environ["MPLCONFIGDIR"] = tempfile.mkdtemp(prefix="jaxetc-mpl-")
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "ps", "cairo"):
        try:
            matplotlib.use("Agg", force=False)
        except Exception:  # an interactive session keeps its own back end
            pass
    import matplotlib.pyplot as plt

    return plt


def figure(*args, **kw):
    plt = _plt()
    fig, axes = plt.subplots(*args, **kw)
    return fig, axes


def _plain_axes(fig) -> None:
    """No offset notation on linear axes ("1e-15+1.14e-2" over ticks 0.999 .. 0.500 when the values are all T):
    plain numbers, and a flat series given a padded range around its value."""
    from matplotlib.ticker import FuncFormatter, ScalarFormatter

    for ax in fig.axes:
        if not ax.has_data():
            continue
        for axis, scale, lim in (
            (ax.xaxis, ax.get_xscale(), ax.dataLim.intervalx),
            (ax.yaxis, ax.get_yscale(), ax.dataLim.intervaly),
        ):
            if scale != "linear" or not isinstance(axis.get_major_formatter(), ScalarFormatter):
                continue
            # each tick its own number (6 significant digits: 0.0114, 3.5e+06), no offset or multiplier above the axis
            axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:.6g}" if v else "0"))
            lo, hi = (float(v) for v in lim)
            if math.isfinite(lo) and math.isfinite(hi) and hi - lo <= 1e-6 * max(abs(lo), abs(hi)) and hi != 0:
                pad = 0.1 * abs(hi)
                (ax.set_xlim if axis is ax.xaxis else ax.set_ylim)(lo - pad, hi + pad)


def _finish(fig, path):
    _plain_axes(fig)
    fig.tight_layout()
    if path is not None:
        from .outputs import save_figure

        save_figure(fig, path)
    return fig


def pareto_mask(x, y, maximize=(True, False)) -> np.ndarray:
    """Points not dominated in (x, y): each coordinate maximised or minimised as `maximize` says; NaN points
    are never on the front."""
    x = np.asarray(x, float) * (1 if maximize[0] else -1)
    y = np.asarray(y, float) * (1 if maximize[1] else -1)
    ok = np.isfinite(x) & np.isfinite(y)
    front = np.zeros(x.size, bool)
    for i in np.nonzero(ok)[0]:
        dom = ok & (x >= x[i]) & (y >= y[i]) & ((x > x[i]) | (y > y[i]))
        front[i] = not dom.any()
    return front


def montecarlo_histograms(res, path=None, title=None):
    """Histograms of a Monte Carlo result: the pooled inter-transmission times (when computed), the
    per-condition average inter-transmission times, and the cost ratio and decay rate (when computed),
    from the merged histograms (no per-condition rows needed)."""
    from .summaries import hist_edges

    panels = [
        ("iet_mean", "average inter-transmission time per condition (s)", res.partial["transmissions"]["iet_mean"])
    ]
    if "cost_ratio" in res.partial["figures"]:
        panels.append(("cost_ratio", "cost / continuous-feedback cost", res.partial["figures"]["cost_ratio"]))
        panels.append(("decay_rate", "decay rate, second half (1/s)", res.partial["figures"]["decay_rate"]))
    fig, axes = figure(1, 1 + len(panels), figsize=(4.6 * (1 + len(panels)), 3.6), squeeze=False)
    axes = axes[0]
    ax = axes[0]
    if res.hist is not None and np.any(res.hist):
        edges = hist_edges()
        nz = np.nonzero(res.hist)[0]
        lo, hi = max(nz[0] - 2, 0), min(nz[-1] + 3, res.hist.size)
        ax.stairs(res.hist[lo:hi], edges[lo : hi + 1], fill=True, alpha=0.7)
        _log_axis(ax.xaxis, ax.set_xscale, edges[lo], edges[hi])
    else:
        ax.text(
            0.5,
            0.5,
            "pooled histogram not computed\n(monte_carlo(..., histogram=True))",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
    if res.T > 0:
        ax.axvline(res.T, color="C3", ls="--", lw=1, label=f"T = {res.T:.4g} s")
    if math.isfinite(res.tau_avg):
        ax.axvline(res.tau_avg, color="k", lw=1, label=f"tau_avg = {res.tau_avg:.4g} s")
    ax.set_xlabel("inter-transmission time (s)")
    ax.set_ylabel("intervals (all conditions pooled)")
    ax.legend(fontsize=8)
    for ax, (_name, label, part) in zip(axes[1:], panels):
        _summary_histogram(ax, part)
        ax.set_xlabel(label)
        ax.set_ylabel("initial conditions")
    fig.suptitle(title or f"{res.mode}: {res.samples} initial conditions, {res.horizon:g} s", fontsize=10)
    return _finish(fig, path)


def _log_axis(axis, set_scale, lo: float, hi: float) -> None:
    """A log axis with labels at decades only (minor labels of a short log range ran into each other), or a
    linear one where the range is under a decade."""
    from matplotlib.ticker import LogLocator, NullFormatter

    if hi / lo < 10:
        return
    set_scale("log")
    axis.set_major_locator(LogLocator(base=10, numticks=8))
    axis.set_minor_formatter(NullFormatter())


def _summary_histogram(ax, part, bins: int = 20) -> None:
    """A per-condition figure's distribution from its merged summary (`summaries.histogram`: signed log bins of
    2.3%): on a log axis where the values are positive and span more than a decade, else re-binned on a linear
    axis (a signed figure, the decay rate, or a narrow one, the cost ratio) with plain ticks."""
    from . import summaries as S

    h = np.asarray(part["hist"][:-1])
    nzb = np.nonzero(h)[0]
    if not nzb.size:
        ax.text(0.5, 0.5, "no finite value", ha="center", va="center", transform=ax.transAxes)
        return
    from matplotlib.ticker import MaxNLocator

    m = part["m"]
    vmin, vmax = float(m["min"]), float(m["max"])
    if vmin > 0 and vmax / vmin > 10:  # positive bins are in value order: every bin between the extremes, zeros too
        idx = np.arange(nzb[0], nzb[-1] + 1)
        e = np.array([S._edges(int(i))[0] for i in idx] + [S._edges(int(idx[-1]))[1]])
        ax.stairs(h[idx], e, fill=True, color="C1", alpha=0.7)
        _log_axis(ax.xaxis, ax.set_xscale, e[0], e[-1])
        return
    centers = np.array([np.mean(S._edges(int(i))) for i in nzb])
    span = vmax - vmin
    if not span > 1e-3 * max(abs(vmin), abs(vmax)):  # one value, or nearly: a range around it
        pad = 0.01 * max(abs(vmin), abs(vmax)) or 1.0
        vmin, vmax = vmin - pad, vmax + pad
    grid = np.linspace(vmin, vmax, bins + 1)
    counts = np.bincount(
        np.clip(np.searchsorted(grid, centers, side="right") - 1, 0, bins - 1), weights=h[nzb], minlength=bins
    )
    ax.stairs(counts, grid, fill=True, color="C1", alpha=0.7)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4))


def trajectory(res, path=None, title=None):
    """One trajectory: plant state and held input (staircase) with the transmission instants, and the
    inter-transmission times against time (the paper's Figure 2)."""
    ev = res.event_times
    if res.trajectory is not None:
        tr = res.trajectory
        signals = [k for k in ("w", "v") if k in tr]  # a disturbance, a noise (jaxetc.environment)
        fig, axes = figure(3 + bool(signals), 1, figsize=(8, 8.2 + 2.4 * bool(signals)), sharex=True)
        t = np.asarray(tr["t"])
        ax = axes[0]
        xp = np.asarray(tr["xp"])
        for j in range(xp.shape[1]):
            ax.plot(t, xp[:, j], lw=1, label=f"x_p,{j + 1}")
        ax.set_ylabel("plant state x_p")
        ax.legend(fontsize=7, loc="upper right")
        ax = axes[1]
        u = np.asarray(tr["uhat"])
        for j in range(u.shape[1]):
            ax.step(t, u[:, j], where="post", lw=1, label=f"held input u_hat,{j + 1}")
        if ev.size:
            lo, hi = ax.get_ylim()
            # with lost packets (jaxetc.channel), the lost ones apart: the channel was used, no held value changed
            lost = np.asarray(tr["t"])[np.asarray(tr["lost"]) == 1] if "lost" in tr else np.zeros(0)
            kept = ev[~np.isin(ev, lost)] if lost.size else ev
            ax.vlines(kept, lo, lo + 0.04 * (hi - lo), color="k", lw=0.4, label="transmissions")
            if lost.size:
                ax.vlines(lost, lo, lo + 0.08 * (hi - lo), color="C3", lw=0.6, label=f"lost ({lost.size})")
        ax.set_ylabel("input to the plant")
        ax.legend(fontsize=7, loc="upper right")
        if signals:
            ax = axes[2]
            for k in signals:
                sv = np.asarray(tr[k])
                for j in range(sv.shape[1]):
                    ax.plot(t, sv[:, j], lw=0.8, label=f"{'disturbance w' if k == 'w' else 'noise v'},{j + 1}")
            ax.set_ylabel("disturbance, noise")
            ax.legend(fontsize=7, loc="upper right")
        ax_iet = axes[2 + bool(signals)]
    else:
        fig, ax_iet = figure(figsize=(7, 3.5))
    ax = ax_iet
    ax.plot(ev[1:], np.diff(ev), ".", ms=3, label="inter-transmission time")
    if res.T > 0:
        ax.axhline(res.T, color="C3", lw=1, ls="--", label=f"T = {res.T:.4g} s")
    ax.set_xlabel("time t of the transmission (s)")
    ax.set_ylabel("t_i - t_(i-1) (s)")
    ax.legend(loc="upper right", fontsize=8)
    for a in np.atleast_1d(fig.axes):
        a.grid(alpha=0.3)
    if title is None:
        # no "nan x continuous" where the baseline's cost is 0 (the ratio is NaN then)
        ratio = f" ({res.cost_ratio:.3g} x continuous)" if np.isfinite(res.cost_ratio) else ""
        rob = getattr(res, "robustness", None) or {}
        gain = f", L2 gain {rob['l2_gain']:.3g}" if np.isfinite(rob.get("l2_gain", np.nan)) else ""
        title = (
            f"{res.mode}: {res.n_events} transmissions"
            + (f" ({res.n_lost} lost)" if getattr(res, "n_lost", None) is not None else "")
            + f" in {res.horizon:g} s; "
            f"cost {res.cost:.4g}{ratio}, decay rate {res.decay_rate:.3g} /s{gain}"
        )
    fig.suptitle(title, fontsize=9)
    return _finish(fig, path)


def _num(v) -> float:
    return math.nan if v is None else float(v)


def tune_family(res, path=None):
    """`tune`: the guaranteed T and the measured tau_avg along the certified family of (8), against eps1."""
    ok = [r for r in res.rows if r["certified"]]
    if any("lam" in r for r in ok):  # the dynamic rule: the best (lam, theta) of each eps1
        best: dict = {}
        for r in ok:
            k = r["eps1"]
            if k not in best or _num(r["tau_avg"]) > _num(best[k]["tau_avg"]):
                best[k] = r
        ok = [best[k] for k in sorted(best)]
    e = np.array([r["eps1"] for r in ok])
    fig, axes = figure(1, 2 if any(r.get("cost_ratio") is not None for r in ok) else 1, figsize=(11, 4), squeeze=False)
    ax = axes[0][0]
    ax.plot(e, [r["T"] for r in ok], "o-", color="C3", label="guaranteed T (certified)")
    dyn = " (dynamic rule, best lam, theta)" if any("lam" in r for r in ok) else ""
    ax.plot(e, [r["tau_avg"] for r in ok], "s-", color="C0", label="measured tau_avg" + dyn)
    # tau_avg >= tau_min >= T is guaranteed: the delta-method interval is intersected with [T, inf) (the true
    # value lies there, so the coverage is kept), never drawn below the guarantee
    lo = [max(_num(r["tau_avg_ci"][0]), r["T"]) for r in ok]
    hi = [max(_num(r["tau_avg_ci"][1]), r["T"]) for r in ok]
    ax.fill_between(e, lo, hi, color="C0", alpha=0.2, label="95% CI of tau_avg (within tau_avg >= T)")
    ax.axvline(res.best.eps1, color="k", ls=":", label=f"chosen eps1 = {res.best.eps1:.3g}")
    ax.set_xscale("log")
    ax.set_xlabel("eps1 (trigger parameter of (14))")
    ax.set_ylabel("time (s)")
    ax.legend(fontsize=8)
    if axes.shape[1] > 1:
        ax = axes[0][1]
        ax.plot(e, [r.get("cost_ratio") for r in ok], "o-", color="C2", label="cost / continuous cost")
        ax.set_xscale("log")
        ax.set_xlabel("eps1")
        ax.set_ylabel("cost ratio (-)")
        ax2 = ax.twinx()
        ax2.plot(e, [r.get("decay_rate") for r in ok], "s--", color="C4", label="decay rate")
        ax2.set_ylabel("decay rate, second half (1/s)")
        ax.legend(fontsize=8, loc="upper left")
        ax2.legend(fontsize=8, loc="upper right")
    for a in fig.axes:
        a.grid(alpha=0.3)
    fig.suptitle(f"certified trigger family of (8): {res.samples} initial conditions, {res.horizon:g} s", fontsize=10)
    return _finish(fig, path)


def tradeoff(
    points,
    path=None,
    title=None,
    reference=None,
    xlabel="measured tau_avg (s)",
    ylabel="mean cost J",
    maximize=(True, False),
):
    """tau_avg against cost for labelled points (`[(label, tau_avg, cost)]`), the non-dominated ones
    (by default largest tau_avg, smallest cost; `maximize` per axis) marked; `reference` points (the
    paper's rows) drawn apart."""
    fig, ax = figure(figsize=(7.5, 5))
    lab = [p[0] for p in points]
    x = np.array([p[1] for p in points], float)
    y = np.array([p[2] for p in points], float)
    front = pareto_mask(x, y, maximize=maximize)
    ax.scatter(x[~front], y[~front], s=22, color="C0", alpha=0.6, label="designs")
    ax.scatter(x[front], y[front], s=46, facecolors="none", edgecolors="C3", label="non-dominated")
    o = np.argsort(x[front])
    ax.plot(x[front][o], y[front][o], "-", color="C3", lw=0.8)
    texts = [(name, x[i], y[i]) for i, name in enumerate(lab) if name and (front[i] or len(points) <= 24)]
    if reference:
        rx = [r[1] for r in reference]
        ry = [r[2] for r in reference]
        ax.scatter(rx, ry, marker="s", s=40, color="k", label="the paper's printed designs")
        texts += [(r[0], r[1], r[2]) for r in reference]
    # log axes where the values (the reference points included) span more than a factor 20
    ax_x = np.r_[x, [r[1] for r in reference or ()]].astype(float)
    ax_y = np.r_[y, [r[2] for r in reference or ()]].astype(float)
    for vals, setter in ((ax_x, ax.set_xscale), (ax_y, ax.set_yscale)):
        pos = vals[np.isfinite(vals) & (vals > 0)]
        if pos.size and np.all(vals[np.isfinite(vals)] > 0) and pos.max() / pos.min() > 20:
            setter("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title or "transmissions against control performance", fontsize=10)
    _labels(fig, ax, [t for t in texts if math.isfinite(t[1]) and math.isfinite(t[2])])
    return _finish(fig, path)


def _labels(fig, ax, texts) -> None:
    """Point labels laid out without overlaps (adjustText moves them apart and draws a leader to each point);
    a label it cannot place clear of the others is replaced by a number, listed under the axes."""
    if not texts:
        return
    from adjustText import adjust_text

    _plain_axes(fig)
    fig.tight_layout()
    arts = [ax.text(px, py, name, fontsize=6) for name, px, py in texts]
    adjust_text(
        arts,
        ax=ax,
        arrowprops=dict(arrowstyle="-", color="0.5", lw=0.5),
        expand=(1.2, 1.4),
        max_move=None,
        ensure_inside_axes=True,
    )
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [a.get_window_extent(r) for a in arts]
    listed: list[str] = []
    for i, a in enumerate(arts):
        if any(boxes[i].overlaps(boxes[j]) for j in range(len(arts)) if j != i and arts[j].get_visible()):
            listed.append(f"{len(listed) + 1}: {texts[i][0]}")
            a.set_text(str(len(listed)))
            boxes[i] = a.get_window_extent(r)
    if listed:
        ax.annotate(
            "   ".join(listed),
            (0, 0),
            xycoords="axes fraction",
            xytext=(0, -42),
            textcoords="offset points",
            fontsize=6,
            va="top",
            wrap=True,
        )


def sweep_front(rows, path):
    """`sweep`: tau_avg against the guaranteed T and against the cost (non-dominated points marked),
    coloured by the time scale; and tau_avg against eps*mu and L (the paper's proxies)."""

    def f(r, k):
        try:
            return float(r[k])
        except (TypeError, ValueError, KeyError):
            return math.nan

    ok = [r for r in rows if str(r["certified"]) == "True" and math.isfinite(f(r, "tau_avg"))]
    fig, axes = figure(1, 3, figsize=(15, 4.2), squeeze=False)
    axes = axes[0]
    if ok:
        T = np.array([f(r, "T") for r in ok])
        tau = np.array([f(r, "tau_avg") for r in ok])
        cost = np.array([f(r, "cost") for r in ok])
        s = np.log10(np.array([f(r, "time_scale") for r in ok]))
        ax = axes[0]
        sc = ax.scatter(T, tau, c=s, cmap="viridis", s=25)
        pf = pareto_mask(T, tau, (True, True))
        o = np.argsort(T[pf])
        ax.plot(T[pf][o], tau[pf][o], "r-o", mfc="none", ms=9, label="non-dominated (T, tau_avg)")
        ax.set_xlabel("guaranteed T (s)")
        ax.set_ylabel("measured tau_avg (s)")
        ax.legend(fontsize=8)
        if np.unique(s).size > 1:  # one time scale has nothing to colour
            fig.colorbar(sc, ax=ax, label="log10 time scale")
        ax = axes[1]
        if np.any(np.isfinite(cost)):
            ax.scatter(tau, cost, c=s, cmap="viridis", s=25)
            pf = pareto_mask(tau, cost)
            o = np.argsort(tau[pf])
            ax.plot(tau[pf][o], cost[pf][o], "r-o", mfc="none", ms=9, label="non-dominated (tau_avg, cost)")
            if np.nanmax(cost) / max(np.nanmin(cost[cost > 0]) if np.any(cost > 0) else 1, 1e-300) > 20:
                ax.set_yscale("log")
            ax.legend(fontsize=8)
        ax.set_xlabel("measured tau_avg (s)")
        ax.set_ylabel("mean cost J")
        ax = axes[2]
        v = np.array([f(r, "eps_mu") for r in ok])
        ax.scatter(v, tau, c=s, cmap="viridis", s=25)
        ax.set_xscale("log")
        ax.set_xlabel("eps * mu (the paper's proxy)")
        ax.set_ylabel("measured tau_avg (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    scales = sorted({f(r, "time_scale") for r in ok})
    one = f", time scale {scales[0]:g}" if len(scales) == 1 else ""
    fig.suptitle(f"weight sweep: {len(ok)} certified points of {len(rows)}{one}", fontsize=10)
    return _finish(fig, path)


def bench(res, path):
    fig, axes = figure(1, 2, figsize=(11, 4))
    ax = axes[0]
    x = [r["samples"] for r in res["jaxetc"]]
    y = [r["ic_s_per_s"] for r in res["jaxetc"]]
    ax.loglog(x, y, "o-", label="jaxetc")
    for k, r in res["peers"].items():
        ax.loglog([r["samples"]], [r["ic_s_per_s"]], "s", label=k)
    if "million" in res and "ic_s_per_s" in res["million"]:
        ax.loglog(
            [1e6],
            [res["million"]["ic_s_per_s"]],
            "o",
            color="C0",
            mfc="none",
            label=f"jaxetc 1e6 ({res['million']['horizon']:g} s horizon)",
        )
    ax.axhline(res["target_ic_s_per_s"], color="k", ls=":", label="target 1e5")
    ax.set_xlabel("initial conditions")
    ax.set_ylabel("IC-seconds simulated per wall second")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax = axes[1]
    if "cores" in res:
        c = res["cores"]
        ax.bar(["1 device", f"{c['devices']} devices"], [c["one_device_ic_s_per_s"], c["all_devices_ic_s_per_s"]])
        ax.set_ylabel("IC-seconds per second")
        ax.set_title(f"{c['samples']} initial conditions")
    fig.suptitle(res["device"], fontsize=9)
    return _finish(fig, path)
