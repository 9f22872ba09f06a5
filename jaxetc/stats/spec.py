"""`RunSpec`: everything a Monte Carlo run's chunks need, as frozen plain data that travels to other processes.

A run is described in four groups, each a frozen dataclass:
- `Model`: what is simulated (the design document with its rule's trigger, the rule's kind, the step, the cost's
  weights, the channel's losses and delay, the disturbance and the noise);
- `Sampling`: which conditions (their number, the ball's radius and seed, or the given `z0`) over which horizon;
- `Recording`: what each condition records (the first transmission times, the pooled histogram, the control
  figures, its initial condition);
- `Execution`: how the chunks run (conditions per chunk, lanes per device, devices, float type, the kernel's
  event capacity and its iteration limit).

`RunSpec.key` hashes every field that determines the results (not the lanes nor the devices, which do not): the
chunk store of a run (`stats.driver.ChunkStore`) is keyed by it, so an interrupted run resumes only with the same
arguments. The key's fields and their encoding are those of the run keys before this module, so that stores
written then resume.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import numpy as np

from ..environment import BURST_BELOW
from ..outputs import dumps

__all__ = ["Model", "Sampling", "Recording", "Execution", "RunSpec"]


@dataclasses.dataclass(frozen=True)
class Model:
    """What is simulated. `design` is the design document (a dict) with the rule's parameters as its trigger and
    without its environment (the run's is `environment`); `rule_class` is a user's rule class, pickled by value
    where it can be, for processes that never registered it. `loss_seed` keys the draws of the losses and the
    signals (the run's seed)."""

    design: dict
    mode: str
    h: float
    cost_q: list
    cost_r: list
    loss: dict | None = None
    loss_seed: int | None = None
    delay: float | None = None
    environment: dict | None = None
    burst_below: float | None = None
    rule_class: bytes | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Sampling:
    """The conditions: `n` of them, uniform in the ball of `radius` by `seed` (Table I's protocol), or the rows of
    `z0`; each simulated over `horizon` seconds."""

    n: int
    horizon: float
    seed: int | None = None
    radius: float | None = None
    z0: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Recording:
    """What each condition records beyond its figures: its first `first_events` transmission times, the pooled
    histogram of its intervals, the control figures (cost, baseline, decay rate), its initial condition."""

    first_events: int = 0
    histogram: bool = False
    control: bool = True
    keep_z0: bool = True


@dataclasses.dataclass(frozen=True)
class Execution:
    """How the chunks run: `chunk` conditions each (the last one padded), as asked (`chunk_size`, None for the
    default); `lanes` per device (None: the driver's default), over `devices` (None: all of the process that runs a
    chunk); the float type; the kernel's event capacity as a fraction of its lanes and its iteration limit."""

    chunk: int
    chunk_size: int | None = None
    lanes: int | None = None
    devices: int | None = None
    dtype: str = "float64"
    capacity_fraction: float = 1 / 32
    max_steps: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class RunSpec:
    """A run: its model, sampling, recording and execution (frozen; picklable, so a worker rebuilds the same run)."""

    model: Model
    sampling: Sampling
    recording: Recording
    execution: Execution

    @functools.cached_property
    def key(self) -> str:
        """A hash of everything that determines a run's results (not how it is executed)."""
        m, s, r, x = self.model, self.sampling, self.recording, self.execution
        blob: dict = {
            "design": m.design,
            "mode": m.mode,
            "h": m.h,
            "sigma": None,  # fields of the former run keys, kept so that their stores resume
            "eps": None,
            "cost_q": m.cost_q,
            "cost_r": m.cost_r,
            "horizon": s.horizon,
            "seed": s.seed,
            "radius": s.radius,
            "dtype": x.dtype,
            "first_events": r.first_events,
            "histogram": r.histogram,
            "control": r.control,
            "n": s.n,
            "chunk_size_eff": x.chunk,
            "capacity_fraction": x.capacity_fraction,
            "max_steps": x.max_steps,
        }
        if m.loss is not None:
            blob["loss"], blob["loss_seed"] = m.loss, m.loss_seed
            blob["lost"] = True  # the figure lost: chunks written before it (without it) are another run's
        if m.delay is not None:
            blob["delay"] = m.delay
        if m.environment:
            blob["environment"], blob["loss_seed"] = m.environment, m.loss_seed
            if (m.burst_below if m.burst_below is not None else BURST_BELOW) != BURST_BELOW:
                blob["burst_below"] = m.burst_below  # the default keeps the keys it had
        if s.z0 is not None:
            blob["z0"] = hashlib.sha256(np.ascontiguousarray(s.z0, float).tobytes()).hexdigest()
        return hashlib.sha256(dumps(blob).encode()).hexdigest()[:20]
