"""Summaries that merge exactly (NumPy): what a chunk of initial conditions returns, and how two combine.

- `moments`: count, mean and centred second moment (Welford; scaled by a power of two where the values' squares
  would leave float64, `second_moment`), minimum and maximum; `merge_moments` is Chan's pairwise formula (exact for
  counts, minima and maxima; to rounding for the mean and variance);
- `comoments`: the same for a pair `(S, M)`, with the centred cross moment (the pooled ratio estimator
  `sum S / sum M` and its delta-method interval);
- `histogram`: a fixed signed log-binned histogram (`PER_DECADE` bins per decade over
  `10^LO..10^HI` on either side of 0); merging adds counts; `quantile` reads a quantile from it
  (within one bin, `10^(1/PER_DECADE) - 1` = 2.3% relative; exact at 0 and 1 from the minimum and maximum);
- the bins of the pooled histogram of inter-transmission times that the kernel fills (`HIST_*`, `hist_edges`).

The bottom of the statistics: NumPy only, imported by the simulator's accumulators, the driver and the plots.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "moments",
    "merge_moments",
    "second_moment",
    "t_interval",
    "comoments",
    "merge_comoments",
    "histogram",
    "quantile",
    "merge_sum",
    "Z95",
    "HIST_LO",
    "HIST_HI",
    "HIST_PER_DECADE",
    "HIST_BINS",
    "hist_edges",
    "QUANTILES",
    "figure_partial",
    "figure_merge",
    "figure_final",
]

QUANTILES = (0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 1.0)  # reported for every summarised figure

# the pooled histogram of every inter-transmission time (kernel side: a scatter per step)
HIST_LO, HIST_HI, HIST_PER_DECADE = -8.0, 3.0, 20
HIST_BINS = int((HIST_HI - HIST_LO) * HIST_PER_DECADE)


def hist_edges() -> np.ndarray:
    return 10.0 ** np.linspace(HIST_LO, HIST_HI, HIST_BINS + 1)


Z95 = 1.959963984540054
LO, HI, PER_DECADE = -15.0, 15.0, 100
NB = int((HI - LO) * PER_DECADE)  # bins on each side of 0


# the centred second moment is kept as `m2 * 4^k`: `k` = 0 while the deviations are at most 2^M2_SAFE (their squares
# and sums stay in float64: the figures exactly as before), else a power of two that brings the largest to 2^M2_SAFE,
# so values beyond 1e154 (a cost under a disturbance of std 1e100 is about 1e200) keep a finite interval
M2_SAFE = 400


def _scale_exp(x: float) -> int:
    """The exponent `k` of `moments`' scale for deviations up to `x`: 0 unless `x > 2^M2_SAFE` (or not finite)."""
    if not (math.isfinite(x) and x > 2.0**M2_SAFE):
        return 0
    return math.frexp(x)[1] - M2_SAFE


def _ldexp(x: float, k: int) -> float:
    try:
        return math.ldexp(x, k)
    except OverflowError:
        return math.copysign(math.inf, x)


def second_moment(m: dict) -> float:
    """The centred second moment `sum (v - mean)^2` of `moments` (inf where it is beyond float64)."""
    return _ldexp(m["m2"], 2 * m.get("k", 0))


def moments(v) -> dict:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"n": 0, "mean": 0.0, "m2": 0.0, "k": 0, "min": math.inf, "max": -math.inf}
    mean = float(v.mean())
    dev = v - mean
    k = _scale_exp(float(np.max(np.abs(dev))))
    m2 = float(np.sum((dev if k == 0 else np.ldexp(dev, -k)) ** 2))
    return {"n": n, "mean": mean, "m2": m2, "k": k, "min": float(v.min()), "max": float(v.max())}


def merge_moments(a: dict, b: dict) -> dict:
    if a["n"] == 0:
        return dict(b)
    if b["n"] == 0:
        return dict(a)
    n = a["n"] + b["n"]
    d = b["mean"] - a["mean"]
    ka, kb = a.get("k", 0), b.get("k", 0)  # partials written before the scale have none: 0
    k = max(ka, kb, _scale_exp(abs(d)))
    dk = math.ldexp(d, -k) if math.isfinite(d) else d
    return {
        "n": n,
        "mean": a["mean"] + d * b["n"] / n,
        "m2": math.ldexp(a["m2"], 2 * (ka - k)) + math.ldexp(b["m2"], 2 * (kb - k)) + dk * dk * a["n"] * b["n"] / n,
        "k": k,
        "min": min(a["min"], b["min"]),
        "max": max(a["max"], b["max"]),
    }


def t_interval(m: dict, level: float = 0.95) -> tuple:
    """Student-t interval of the mean (NaN with fewer than two values)."""
    n = m["n"]
    if n < 2:
        return (math.nan, math.nan)
    from scipy.special import stdtrit  # scipy.special, not scipy.stats: a tenth of the import time

    q = float(stdtrit(n - 1, 0.5 + level / 2))
    se = _ldexp(math.sqrt(max(m["m2"], 0.0) / (n - 1)), m.get("k", 0)) / math.sqrt(n)
    return (m["mean"] - q * se, m["mean"] + q * se)


def comoments(S, M) -> dict:
    S = np.asarray(S, float)
    M = np.asarray(M, float)
    n = int(S.size)
    if n == 0:
        return {"n": 0, "ms": 0.0, "mm": 0.0, "css": 0.0, "cmm": 0.0, "csm": 0.0}
    ms, mm = float(S.mean()), float(M.mean())
    dS, dM = S - ms, M - mm
    return {"n": n, "ms": ms, "mm": mm, "css": float(dS @ dS), "cmm": float(dM @ dM), "csm": float(dS @ dM)}


def merge_comoments(a: dict, b: dict) -> dict:
    if a["n"] == 0:
        return dict(b)
    if b["n"] == 0:
        return dict(a)
    n = a["n"] + b["n"]
    f = a["n"] * b["n"] / n
    dS = b["ms"] - a["ms"]
    dM = b["mm"] - a["mm"]
    return {
        "n": n,
        "ms": a["ms"] + dS * b["n"] / n,
        "mm": a["mm"] + dM * b["n"] / n,
        "css": a["css"] + b["css"] + dS * dS * f,
        "cmm": a["cmm"] + b["cmm"] + dM * dM * f,
        "csm": a["csm"] + b["csm"] + dS * dM * f,
    }


def ratio_interval(c: dict) -> tuple:
    """The pooled ratio `r = sum S / sum M` and its 95% delta-method interval (i.i.d. conditions):
    `se^2 = sum (S - r M)^2 / (n (n - 1)) / mean(M)^2`, from the centred moments."""
    n = c["n"]
    if n == 0 or c["mm"] <= 0:
        return math.nan, (math.nan, math.nan)
    r = c["ms"] / c["mm"]
    if n < 2:
        return r, (math.nan, math.nan)
    d2 = max(c["css"] - 2 * r * c["csm"] + r * r * c["cmm"], 0.0)
    se = math.sqrt(d2 / (n * (n - 1))) / c["mm"]
    return r, (r - Z95 * se, r + Z95 * se)


def histogram(v) -> np.ndarray:
    """Counts of `v` in the signed log bins: index NB - 1 - b for v < 0, NB for 0, NB + 1 + b for v > 0,
    `b` the bin of log10|v| (clipped to the range); the last entry counts NaN and infinities."""
    v = np.asarray(v, float).ravel()
    out = np.zeros(2 * NB + 2, np.int64)
    fin = np.isfinite(v)
    out[-1] = int(np.sum(~fin))
    v = v[fin]
    with np.errstate(divide="ignore"):
        b = np.clip(np.floor((np.log10(np.abs(v)) - LO) * PER_DECADE), 0, NB - 1)
    b = np.where(np.isfinite(b), b, 0).astype(np.int64)
    idx = np.where(v > 0, NB + 1 + b, np.where(v < 0, NB - 1 - b, NB))
    np.add.at(out, idx, 1)
    return out


def merge_sum(a, b):
    return np.asarray(a) + np.asarray(b)


def _edges(i: int) -> tuple:
    if i == NB:
        return 0.0, 0.0
    if i > NB:
        b = i - NB - 1
        return 10.0 ** (LO + b / PER_DECADE), 10.0 ** (LO + (b + 1) / PER_DECADE)
    b = NB - 1 - i
    return -(10.0 ** (LO + (b + 1) / PER_DECADE)), -(10.0 ** (LO + b / PER_DECADE))


def quantile(hist: np.ndarray, m: dict, q: float):
    """The q-quantile of the values counted in `hist` (finite ones), with the exact minimum and maximum of
    their `moments` at q = 0 and 1; linear in the value inside a bin (`np.quantile`'s rank q (n - 1))."""
    n = m["n"]
    if n == 0:
        return None
    if q <= 0:
        return m["min"]
    if q >= 1:
        return m["max"]
    counts = np.asarray(hist[:-1])
    rank = q * (n - 1)
    cum = np.cumsum(counts)
    i = int(np.searchsorted(cum, rank, side="right"))
    i = min(i, counts.size - 1)
    below = cum[i] - counts[i]
    lo, hi = _edges(i)
    frac = (rank - below + 0.5) / counts[i] if counts[i] else 0.5
    v = lo + (hi - lo) * min(max(frac, 0.0), 1.0)
    return float(min(max(v, m["min"]), m["max"]))


# one per-condition figure summarised over conditions: its moments and its histogram, merged exactly


def figure_partial(v) -> dict:
    """The partial summary of one chunk's values of a figure (non-finite values are left out)."""
    return {"m": moments(v), "hist": histogram(v)}


def figure_merge(a: dict, b: dict) -> dict:
    return {"m": merge_moments(a["m"], b["m"]), "hist": a["hist"] + b["hist"]}


def figure_final(p: dict, ci: bool = True) -> dict:
    """`{"mean", "n", "quantiles"[, "ci"]}` of a merged summary (`quantiles` keyed by `f"{q:g}"`)."""
    m = p["m"]
    out = {
        "mean": m["mean"] if m["n"] else math.nan,
        "n": m["n"],
        "quantiles": {f"{q:g}": quantile(p["hist"], m, q) for q in QUANTILES},
    }
    if ci:
        out["ci"] = list(t_interval(m))
    return out
