"""The per-condition figures: one `Figure` each, the one list every output is derived from.

A `Figure` says what a column of the per-condition rows is and how every output treats it: its format in
`per_ic.csv` (and whether it is written there), whether it is summarised over conditions (mean, 95% t
interval, quantiles, count, merged exactly across chunks; in `MonteCarloResult.summary(name)` and the JSON
summary), whether it is NaN for a condition not simulated to the horizon (`Status.reached_horizon`), whether
it needs the control figures (`cost=True`), its bytes per condition (the memory bound of kept rows).

The kernel's figures come from the simulator's accumulators (`sim.accumulators`, their `rows`); a figure
computed from other figures has a `compute(rows, info)` here and no accumulator: registering it is all it
takes (`register(Figure("name", compute=...))`) to see it in the result, the JSON and per_ic.csv. It is
computed on the host that merges the chunks (not on the workers), so a figure registered in this process
also applies to chunks that ran elsewhere or were read back from a chunk store.

`info` holds `horizon` (s), `mode` and `control` (whether the control figures were computed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from .. import summaries as S
from ..errors import InputError
from ..status import Status

__all__ = [
    "Figure",
    "register",
    "register_figure",
    "unregister",
    "registered",
    "csv_columns",
    "summarised",
    "row_bytes",
    "complete_rows",
    "summarize",
    "merge",
    "finalize",
]

FORMATS = ("float", "int", "status")


@dataclasses.dataclass(frozen=True)
class Figure:
    """One per-condition figure.

    Arguments:
        name: its column name (rows, per_ic.csv, the JSON summary).
        doc: what it is, in one line.
        fmt: how per_ic.csv writes it: "float" (repr, empty for NaN), "int", "status" (the status's message).
        csv: written to per_ic.csv.
        summary: summarised over conditions (`{"mean", "ci", "quantiles", "n"}`, merged exactly).
        horizon: NaN where the condition was not simulated to the horizon.
        control: computed only with the control figures (`cost=True`).
        compute: `(rows, info) -> array` for a figure derived on the host from the others; None for the
            kernel's own (its accumulator writes the column).
        nbytes: memory per condition of a kept row.
    """

    name: str
    doc: str = ""
    fmt: str = "float"
    csv: bool = True
    summary: bool = False
    horizon: bool = False
    control: bool = False
    compute: Callable[[dict, dict], np.ndarray] | None = None
    nbytes: int = 8

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise InputError(f"Figure.name: expected an identifier, got {self.name!r}")
        if self.fmt not in FORMATS:
            raise InputError(f"Figure.fmt: expected one of {', '.join(FORMATS)}, got {self.fmt!r}")


_REGISTRY: dict[str, Figure] = {}


def register(fig: Figure) -> Figure:
    """Add a figure (after those registered before it, in the order of the CSV's columns)."""
    if not isinstance(fig, Figure):
        raise InputError(f"register: expected a Figure, got {type(fig).__name__}")
    old = _REGISTRY.get(fig.name)
    if old is not None and old != fig:
        raise InputError(f"register: a figure named {fig.name!r} is registered already")
    _REGISTRY[fig.name] = fig
    return fig


register_figure = register  # as jaxetc exports it


def unregister(name: str) -> None:
    """Remove a figure that was registered (a test's, a session's)."""
    if name in BUILTIN:
        raise InputError(f"unregister: {name!r} is one of jaxetc's own figures")
    _REGISTRY.pop(name, None)


def registered() -> tuple[Figure, ...]:
    return tuple(_REGISTRY.values())


def csv_columns() -> list[str]:
    """The columns of per_ic.csv: the condition's index, then every figure written there."""
    return ["ic"] + [f.name for f in registered() if f.csv]


def summarised() -> tuple[str, ...]:
    """The figures summarised over conditions (`MonteCarloResult.summary`)."""
    return tuple(f.name for f in registered() if f.summary)


def row_bytes() -> int:
    return sum(f.nbytes for f in registered())


def complete_rows(rows: dict, info: dict) -> dict:
    """The chunk's rows with the derived figures computed and the figures of conditions not simulated to the
    horizon set to NaN (their last piece would be the open-loop flow to H: a cost of 1e37 on the paper's plant).
    In place; returns `rows`."""
    control = bool(info.get("control", True))
    for f in registered():
        if f.compute is not None and (control or not f.control):
            v = np.asarray(f.compute(rows, info), dtype=np.int64 if f.fmt != "float" else np.float64)
            if v.shape != rows["status"].shape:
                raise InputError(f"figure {f.name}: compute returned shape {v.shape}, expected {rows['status'].shape}")
            rows[f.name] = v
    cut = ~np.isin(rows["status"], [int(s) for s in Status if s.reached_horizon])
    if cut.any():
        for f in registered():
            if f.horizon and f.name in rows:
                rows[f.name] = np.where(cut, np.nan, rows[f.name])
    return rows


def summarize(rows: dict) -> dict:
    """The partial summary of one chunk: one per summarised figure it has."""
    return {k: S.figure_partial(rows[k]) for k in summarised() if k in rows}


def merge(a: dict, b: dict) -> dict:
    return {k: S.figure_merge(a[k], b[k]) for k in a}


def finalize(p: dict) -> dict:
    return {k: S.figure_final(v) for k, v in p.items()}


# jaxetc's own figures, in the order of per_ic.csv's columns (sim.accumulators write them)
BUILTIN = tuple(
    register(f).name
    for f in (
        Figure("n_events", "transmissions within (0, horizon]", fmt="int"),
        Figure("t_first", "time of the first transmission (s; NaN: none)"),
        Figure("t_last", "time of the last transmission (s; NaN: none)", csv=False),
        Figure("iet_min", "smallest inter-transmission time (s; NaN: fewer than two transmissions)"),
        Figure("iet_mean", "average inter-transmission time, (t_last - t_first) / (n - 1) (s)"),
        Figure("iet_max", "largest inter-transmission time (s)"),
        Figure("status", "how the simulation ended (jaxetc.status.Status)", fmt="status"),
        Figure("unresolved_scans", "slow-path sub-intervals the engine could not settle", fmt="int"),
        Figure("cost", "int xp' Q xp + uhat' R uhat dt over the horizon", summary=True, horizon=True, control=True),
        Figure("cost_continuous", "the same cost under continuous feedback (e = 0)", summary=True, control=True),
        Figure("cost_ratio", "cost / cost_continuous, formed scale free", summary=True, horizon=True, control=True),
        Figure(
            "decay_rate",
            "(ln|x(H)| - ln|x(H/2)|) / (H/2), the second half's decay rate (1/s)",
            summary=True,
            horizon=True,
            control=True,
        ),
        # with lost packets only (sim.accumulators.Losses writes it)
        Figure("lost", "transmissions within the horizon whose packet was lost (--loss)", fmt="int", summary=True),
        # with a disturbance or noise only (sim.accumulators.Bursts and Energy write them)
        Figure(
            "bursts",
            "inter-transmission times below burst_below (default 1 ms; disturbance or noise)",
            fmt="int",
            summary=True,
        ),
        Figure("l2_x", "int |xp|^2 dt over the horizon (disturbance or noise)", horizon=True, control=True),
        Figure("l2_w", "int |w|^2 dt over the horizon (disturbance)", horizon=True, control=True),
        Figure(
            "l2_gain", "sqrt(l2_x / l2_w), the empirical L2 gain from w to xp", summary=True, horizon=True, control=True
        ),
        Figure(
            "l2_gain_cost",
            "sqrt(cost / l2_w), the empirical L2 gain to the cost output",
            summary=True,
            horizon=True,
            control=True,
        ),
        Figure(
            "ultimate_bound",
            "the largest |xp| over [H/2, H] (at the simulator's pieces, at most h apart)",
            summary=True,
            horizon=True,
            control=True,
        ),
    )
)
