"""`MonteCarloResult`: the figures of a Monte Carlo run, as data (NumPy arrays and floats).

Definitions (per initial condition `i`, transmissions `t_1 < t_2 < ... < t_n` in `(0, horizon]`):
- inter-transmission times are `t_k - t_(k-1)`, `k >= 2`; the time to the first transmission `t_1` is
  reported apart (`t_first`), since it depends on `e(0)` rather than on the trigger;
- `tau_min`: the smallest inter-transmission time over all conditions;
- `tau_avg` (pooled): all intervals pooled, `sum_i (t_n - t_1) / sum_i (n_i - 1)`, with a 95% confidence
  interval for this ratio estimator (delta method over i.i.d. initial conditions);
- `tau_avg_per_ic`: the mean over conditions of each condition's own average, with a 95% t interval;
- `cost`, `cost_continuous`, `cost_ratio`, `decay_rate` (`sim.accumulators.Cost`, `Decay`): per condition,
  summarised as `{"mean", "ci", "quantiles"}`.
The pooled figures come from the merged partial results (`partial`), so they do not depend on the
chunking; quantiles are read from fixed log-binned histograms (`stats.summaries`, within 2.3%).
Per-condition rows (`rows`) are kept unless the run streamed them to disk. Export: `stats.export`;
plots: `jaxetc.plots`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from ..errors import InputError
from ..summaries import HIST_BINS, HIST_HI, HIST_LO
from . import figures

# why a figure is not in a run's summaries, where it is not the control figures' cost=False
_WHY_MISSING = {
    "lost": "a figure of lost packets: give loss=",
    "bursts": "a figure of a disturbance or noise",
    **{
        k: "a figure of a disturbance or noise, with the control figures (not cost=False)"
        for k in ("l2_x", "l2_w", "l2_gain", "l2_gain_cost", "ultimate_bound")
    },
}

__all__ = ["MonteCarloResult"]


def _freeze(o):
    """Read-only views: dicts as mappings that cannot be assigned to, lists as tuples, arrays not writeable."""
    if isinstance(o, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in o.items()})
    if isinstance(o, list | tuple):
        return tuple(_freeze(v) for v in o)
    if isinstance(o, np.ndarray):
        a = o.view()
        a.flags.writeable = False
        return a
    return o


def _thaw(o):
    """Plain data again (dicts and lists), for JSON and for callers that edit what they get."""
    if isinstance(o, Mapping):
        return {k: _thaw(v) for k, v in o.items()}
    if isinstance(o, tuple):
        return [_thaw(v) for v in o]
    return o


def _same(a, b) -> bool:
    """Equal data, NaN equal to NaN (two runs that agree bit for bit compare equal)."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(
            np.array_equal(a, b, equal_nan=a.dtype.kind in "fc" and b.dtype.kind in "fc")
        )
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def _row_property(name: str):
    doc = next((f.doc for f in figures.registered() if f.name == name), "")
    return property(lambda self: self.row(name), doc=f"`{name}` per condition (array): {doc}")


def _figure_property(name: str, doc: str):
    return property(lambda self: self.figures[name], doc=doc)


@dataclasses.dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """The figures of a Monte Carlo run (immutable: its mappings are read-only, its arrays not writeable).

    Two results are equal (`==`) when their data are: the mode, horizon, `T`, `h`, the per-condition rows, the
    figures and the pooled histogram (NaN equal to NaN); how the run was executed (timings, devices, chunks,
    `meta`) is not compared.
    """

    rows: Mapping | None  #: per-condition figures (name -> array), None when streamed to disk
    partial: Mapping  #: the merged partial results (exact summaries; merging another run's gives the union)
    figures: Mapping  #: the reported figures (tau_min, tau_avg, ..., the summarised per-condition figures)
    horizon: float  #: simulated time (s)
    mode: str  #: the triggering scheme
    T: float  #: the dwell time of rule (14) (0 for the other schemes)
    h: float  #: the period of the sampled schemes (or the continuous schemes' step)
    wall_s: float  #: wall time of the simulation, compilation excluded (s)
    compile_s: float  #: compilation time (s)
    devices: int  #: XLA devices used per chunk
    hist: np.ndarray | None = None  #: pooled histogram of every inter-transmission time (histogram=True)
    meta: Mapping = dataclasses.field(default_factory=dict)  #: how the run was made (seed, radius, chunks, ...)
    system: object | None = dataclasses.field(default=None, repr=False)  #: the simulated HybridSystem

    def __post_init__(self):
        for k in ("rows", "partial", "figures", "hist", "meta"):
            object.__setattr__(self, k, _freeze(getattr(self, k)))

    def __eq__(self, other):
        if not isinstance(other, MonteCarloResult):
            return NotImplemented
        return (
            (self.mode, self.horizon, self.T, self.h) == (other.mode, other.horizon, other.T, other.h)
            and _same(self.rows, other.rows)
            and _same(self.figures, other.figures)
            and _same(self.hist, other.hist)
        )

    __hash__ = None  # type: ignore[assignment]  # equal results need not have equal timings: not hashable

    # --- per condition
    def row(self, name: str) -> np.ndarray:
        if self.rows is None:
            raise InputError(
                f"{name}: this result keeps no per-condition rows (they were streamed to disk); "
                "read per_ic.csv, or run with keep_rows=True"
            )
        if name not in self.rows:
            raise InputError(f"{name}: not computed in this run (available: {', '.join(sorted(self.rows))})")
        return self.rows[name]

    n_events = _row_property("n_events")
    t_first = _row_property("t_first")
    t_last = _row_property("t_last")
    iet_min = _row_property("iet_min")
    iet_max = _row_property("iet_max")
    iet_mean = _row_property("iet_mean")
    status = _row_property("status")
    unresolved = _row_property("unresolved_scans")
    cost = _row_property("cost")
    cost_continuous = _row_property("cost_continuous")
    cost_ratio = _row_property("cost_ratio")
    decay_rate = _row_property("decay_rate")

    @property
    def z0(self):
        return None if self.rows is None else self.rows.get("z0")

    @property
    def first_events(self):
        return None if self.rows is None else self.rows.get("first_events")

    # --- pooled
    @property
    def samples(self) -> int:
        return int(self.figures["samples"])

    tau_min = _figure_property("tau_min", "the smallest inter-transmission time over all conditions (s)")
    tau_max = _figure_property("tau_max", "the largest inter-transmission time over all conditions (s)")
    tau_avg = _figure_property("tau_avg", "all intervals pooled: sum (t_n - t_1) / sum (n - 1) (s)")
    tau_avg_ci = _figure_property("tau_avg_ci", "95% delta-method interval of tau_avg (a pair)")
    tau_avg_per_ic = _figure_property("tau_avg_per_ic", "the mean over conditions of each one's average (s)")
    tau_avg_per_ic_ci = _figure_property("tau_avg_per_ic_ci", "95% t interval of tau_avg_per_ic (a pair)")
    events_per_ic = _figure_property("events_per_ic", "transmissions per condition, on average")

    @property
    def status_counts(self) -> dict:
        """`{status message: conditions}` for the statuses that occurred."""
        return dict(self.figures["status_counts"])

    def summary(self, name: str) -> dict:
        """`{"mean", "ci", "quantiles", "n"}` of a per-condition figure (`cost`, `cost_ratio`, `decay_rate`, ...)."""
        if name not in self.figures:
            raise InputError(f"{name}: not computed in this run ({_WHY_MISSING.get(name, 'cost=False?')})")
        return _thaw(self.figures[name])

    def quantiles(self) -> dict:
        """`{figure: {q: value}}` for the per-condition figures `iet_mean`, `iet_min`, `events`, `t_first`, with
        `q` a float (0.5 is the median; the JSON output writes the keys as strings)."""
        return {k: {float(q): v for q, v in d.items()} for k, d in self.figures["quantiles"].items()}

    @property
    def ic_seconds_per_s(self) -> float:
        """Simulated condition-seconds per second of wall time, over the conditions this run computed (a resumed
        run's kept chunks took no time here)."""
        n = self.meta.get("computed_samples", self.samples)
        return n * self.horizon / self.wall_s if self.wall_s > 0 and n else float("nan")

    def to_dict(self) -> dict:
        f = self.figures
        d = {
            "samples": self.samples,
            "horizon": self.horizon,
            "mode": self.mode,
            "T": self.T,
            "h": self.h,
            "tau_min": f["tau_min"],
            "tau_max": f["tau_max"],
            "tau_avg": f["tau_avg"],
            "tau_avg_ci": f["tau_avg_ci"],
            "tau_avg_per_ic": f["tau_avg_per_ic"],
            "tau_avg_per_ic_ci": f["tau_avg_per_ic_ci"],
            "events_per_ic": f["events_per_ic"],
            "transmissions": f["transmissions"],
            "quantiles": f["quantiles"],
            "status_counts": f["status_counts"],
            "unresolved_scans": f["unresolved_scans"],
            "loc_err_max": f["loc_err_max"],
            "wall_s": self.wall_s,
            "compile_s": self.compile_s,
            "devices": self.devices,
            "ic_seconds_per_s": self.ic_seconds_per_s,
        }
        for k in figures.summarised():
            if k in f:
                d[k] = {x: f[k][x] for x in ("mean", "ci", "quantiles")}
        if self.hist is not None:
            d["histogram"] = {
                "edges": f"10**linspace({HIST_LO:g}, {HIST_HI:g}, {HIST_BINS + 1})",
                "counts_nonzero": {str(i): int(c) for i, c in enumerate(self.hist) if c},
            }
        for k, v in self.meta.items():  # how the run was made: never in place of a figure
            d.setdefault(k, v)
        return _thaw(d)

    def to_csv(self, path) -> None:
        from .export import write_rows_csv

        write_rows_csv(path, [self.rows] if self.rows is not None else [], start=0)

    def plot_histogram(self, path=None, title=None):
        from ..plots import montecarlo_histograms

        return montecarlo_histograms(self, path, title)
