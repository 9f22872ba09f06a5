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

import numpy as np

from ..errors import InputError
from . import figures

__all__ = ["MonteCarloResult"]


@dataclasses.dataclass
class MonteCarloResult:
    rows: dict | None
    partial: dict
    figures: dict
    horizon: float
    mode: str
    T: float
    h: float
    wall_s: float
    compile_s: float
    devices: int
    hist: np.ndarray | None = None  # the pooled histogram of every inter-transmission time (histogram=True)
    meta: dict = dataclasses.field(default_factory=dict)
    system: object | None = dataclasses.field(default=None, repr=False)

    # --- per condition
    def row(self, name: str) -> np.ndarray:
        if self.rows is None:
            raise InputError(f"{name}: this result keeps no per-condition rows (they were streamed to disk); "
                             "read per_ic.csv, or run with keep_rows=True")
        if name not in self.rows:
            raise InputError(f"{name}: not computed in this run (available: {', '.join(sorted(self.rows))})")
        return self.rows[name]

    n_events = property(lambda self: self.row("n_events"))
    t_first = property(lambda self: self.row("t_first"))
    t_last = property(lambda self: self.row("t_last"))
    iet_min = property(lambda self: self.row("iet_min"))
    iet_max = property(lambda self: self.row("iet_max"))
    iet_mean = property(lambda self: self.row("iet_mean"))
    status = property(lambda self: self.row("status"))
    unresolved = property(lambda self: self.row("unresolved_scans"))
    cost = property(lambda self: self.row("cost"))
    cost_continuous = property(lambda self: self.row("cost_continuous"))
    cost_ratio = property(lambda self: self.row("cost_ratio"))
    decay_rate = property(lambda self: self.row("decay_rate"))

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

    tau_min = property(lambda self: self.figures["tau_min"])
    tau_max = property(lambda self: self.figures["tau_max"])
    tau_avg = property(lambda self: self.figures["tau_avg"])
    tau_avg_ci = property(lambda self: tuple(self.figures["tau_avg_ci"]))
    tau_avg_per_ic = property(lambda self: self.figures["tau_avg_per_ic"])
    tau_avg_per_ic_ci = property(lambda self: tuple(self.figures["tau_avg_per_ic_ci"]))
    events_per_ic = property(lambda self: self.figures["events_per_ic"])
    status_counts = property(lambda self: dict(self.figures["status_counts"]))

    def summary(self, name: str) -> dict:
        """`{"mean", "ci", "quantiles", "n"}` of a per-condition figure (`cost`, `cost_ratio`, `decay_rate`, ...)."""
        if name not in self.figures:
            raise InputError(f"{name}: not computed in this run (cost=False?)")
        return self.figures[name]

    def quantiles(self) -> dict:
        """`{figure: {q: value}}` for the per-condition figures `iet_mean`, `iet_min`, `events`, `t_first`, with
        `q` a float (0.5 is the median; the JSON output writes the keys as strings)."""
        return {k: {float(q): v for q, v in d.items()} for k, d in self.figures["quantiles"].items()}

    @property
    def ic_seconds_per_s(self) -> float:
        return self.samples * self.horizon / self.wall_s if self.wall_s > 0 else float("nan")

    def to_dict(self) -> dict:
        f = self.figures
        d = {
            "samples": self.samples, "horizon": self.horizon, "mode": self.mode, "T": self.T, "h": self.h,
            "tau_min": f["tau_min"], "tau_max": f["tau_max"], "tau_avg": f["tau_avg"], "tau_avg_ci": f["tau_avg_ci"],
            "tau_avg_per_ic": f["tau_avg_per_ic"], "tau_avg_per_ic_ci": f["tau_avg_per_ic_ci"],
            "events_per_ic": f["events_per_ic"], "transmissions": f["transmissions"], "quantiles": f["quantiles"],
            "status_counts": f["status_counts"], "unresolved_scans": f["unresolved_scans"],
            "loc_err_max": f["loc_err_max"], "wall_s": self.wall_s, "compile_s": self.compile_s, "devices": self.devices,
            "ic_seconds_per_s": self.ic_seconds_per_s,
        }
        for k in figures.summarised():
            if k in f:
                d[k] = {x: f[k][x] for x in ("mean", "ci", "quantiles")}
        if self.hist is not None:
            from ..summaries import HIST_BINS, HIST_HI, HIST_LO

            d["histogram"] = {"edges": f"10**linspace({HIST_LO:g}, {HIST_HI:g}, {HIST_BINS + 1})",
                              "counts_nonzero": {str(i): int(c) for i, c in enumerate(self.hist) if c}}
        d.update(self.meta)
        return d

    def to_csv(self, path) -> None:
        from .export import write_rows_csv

        write_rows_csv(path, [self.rows] if self.rows is not None else [], start=0)

    def plot_histogram(self, path=None, title=None):
        from ..plots import montecarlo_histograms

        return montecarlo_histograms(self, path, title)
