"""`compare`: one design under several triggering rules, on common random numbers.

Every rule runs the same initial conditions (the same seed and radius: point `i` depends on `(seed, i)`
alone), so the differences between rows are the rules', not the samples'. A row has the rule's transmissions
(`tau_min`, `tau_avg` with its 95% interval, transmissions per condition), its control figures (cost, its
ratio to continuous feedback, decay rate) and its guarantee (`jaxetc.guarantee`: holds, fails, not covered or
uncertified, with the margin of `T < MASP` where it applies).

A rule is given as `kind[:key=value...]`: `rule14`, `periodic`, `periodic:h=0.01`, `petc:h=0.01`,
`decentralized:sigma=1e-3:eps=1e-3`, or a registered rule's kind with its parameters (written into the
design's `trigger`, where the rule reads them).
"""

from __future__ import annotations

import dataclasses
import math

from .. import checks, rules
from ..design.guarantee import guarantee
from ..document import load_design
from ..errors import InputError

__all__ = ["compare", "parse_rule", "CompareResult", "COLUMNS", "LOSS_COLUMNS", "ENV_COLUMNS"]

COLUMNS = [
    "rule",
    "kind",
    "guarantee",
    "T_margin",
    "T",
    "tau_min",
    "tau_avg",
    "tau_avg_lo",
    "tau_avg_hi",
    "events_per_ic",
    "cost",
    "cost_ratio",
    "decay_rate",
    "samples",
]
LOSS_COLUMNS = ["lost"]  # after COLUMNS, with lost packets (jaxetc.channel): the mean count a condition
ENV_COLUMNS = [
    "l2_gain",
    "ultimate_bound",
    "bursts",
]  # last, under a disturbance or noise (jaxetc.environment)


parse_rule = rules.parse_spec  # `kind[:key=value...]` -> `(kind, {key: number})`


@dataclasses.dataclass(frozen=True)
class CompareResult:
    rows: list  # one dict a rule, COLUMNS; T is the smallest time between transmissions by construction
    samples: int
    horizon: float
    seed: int
    radius: float
    loss: dict | None = None  # lost packets (jaxetc.channel), the same draws for every rule; None: none
    delay: float | None = None  # a constant delay (s) of the held values' updates (jaxetc.channel); None: none
    environment: dict | None = None  # the disturbance and noise (jaxetc.environment), the same draws; None: none

    @property
    def columns(self) -> list:
        """The rows' columns: COLUMNS, LOSS_COLUMNS with lost packets, and ENV_COLUMNS under a disturbance or noise."""
        return (
            COLUMNS
            + (LOSS_COLUMNS if self.loss is not None else [])
            + (ENV_COLUMNS if self.environment is not None else [])
        )

    def to_dict(self) -> dict:
        out = {
            "rows": self.rows,
            "samples": self.samples,
            "horizon": self.horizon,
            "seed": self.seed,
            "radius": self.radius,
            "loss": self.loss,
            "delay": self.delay,
        }
        if self.environment is not None:  # a nominal comparison keeps the record it always had
            out["environment"] = self.environment
        return out

    def plot(self, path=None):
        from ..plots import tradeoff

        pts = [
            (f"{r['rule']} (T = {r['T']:.3g} s)" if r["T"] else r["rule"], r["tau_avg"], r["cost"]) for r in self.rows
        ]
        return tradeoff(
            pts,
            path,
            title=f"rules compared on common random numbers: {self.samples} initial conditions, {self.horizon:g} s",
        )


def compare(
    design,
    rule_specs,
    samples: int = 1000,
    radius: float = 25.0,
    horizon: float = 20.0,
    seed: int = 0,
    cost_q=None,
    cost_r=None,
    executor=None,
    progress: bool = False,
    loss=None,
    delay=None,
    disturbance=None,
    noise=None,
    burst_below=None,
) -> CompareResult:
    """The design under each rule of `rule_specs` (strings `kind[:key=value...]`), on the same initial conditions.

    Arguments:
        design: a design (or what `load_design` reads).
        rule_specs: the rules, e.g. `["rule14", "petc:h=0.01", "periodic", "decentralized"]`.
        samples, radius, horizon, seed: the initial conditions and the simulated time, common to every rule.
        cost_q, cost_r: the cost's weights, as in `monte_carlo`.
        executor: where the chunks run (`jaxetc.executors`).
        loss: lost packets (`jaxetc.channel`), drawn per condition and transmission index: the same for every rule.
        delay: a constant delay (s) between a transmission and the update of the held values, for every rule (each
            must have a dwell time above it).
        disturbance, noise: the signals of `jaxetc.environment`, the same draws for every rule (common random
            numbers); the rows then also hold the mean `l2_gain`, `ultimate_bound` and `bursts` (inter-transmission
            times below `burst_below` s, default 1 ms, per condition).

    Returns:
        A `CompareResult`, one row a rule in the order given.
    """
    from ..stats.driver import monte_carlo

    design = load_design(design)
    if isinstance(rule_specs, str):
        rule_specs = [s for s in rule_specs.split(",") if s.strip()]
    if not rule_specs:
        raise InputError("--rules: expected at least one rule")
    parsed = [(s.strip(), *parse_rule(s)) for s in rule_specs]
    for spec, kind, _params in parsed:
        if design.lacks_gain_for(kind):
            raise InputError(
                f"--rules: {spec} reads rule (14)'s gamma and eps1 from the design, which its trigger ({design.kind}) "
                "does not have; give --rules with rules of their own (e.g. tabuada:sigma=0.1,tabuada:sigma=0.1:h=0.05)"
            )
    for spec, kind, params in parsed:  # every rule's parameters checked before any work
        rule = rules.rule_class(kind).from_trigger(design.for_rule(kind, params).trigger_dict(), "trigger", {})
        if (disturbance is not None or noise is not None) and rule.sampled and rule.uses_dwell:
            raise InputError(
                f"--rules: {spec} has both a sampling period and a dwell time, which a disturbance or noise does not "
                "take yet; leave it out"
            )
    samples = checks.positive_int(samples, "--samples")
    rows = []
    env = None
    for spec, kind, params in parsed:
        d = design.for_rule(kind, params)  # the rule reads its parameters from the trigger
        g = guarantee(d, kind, params.get("h"))
        r = monte_carlo(
            d,
            samples=samples,
            radius=radius,
            horizon=horizon,
            seed=seed,
            cost_q=cost_q,
            cost_r=cost_r,
            keep_rows=False,
            executor=executor,
            progress=progress,
            loss=loss,
            delay=delay,
            disturbance=disturbance,
            noise=noise,
            burst_below=burst_below,
        )
        rule = r.system.rule  # the smallest time between transmissions by construction: the dwell time, the period
        T = r.T if rule.uses_dwell else (r.h if rule.sampled else 0.0)
        lo, hi = r.tau_avg_ci
        rows.append(
            {
                "rule": spec,
                "kind": kind,
                "guarantee": g["status"],
                "T_margin": g["margins"].get("T", math.nan),
                "T": float(T),
                "tau_min": r.tau_min,
                "tau_avg": r.tau_avg,
                "tau_avg_lo": lo,
                "tau_avg_hi": hi,
                "events_per_ic": r.events_per_ic,
                "cost": r.summary("cost")["mean"],
                "cost_ratio": r.summary("cost_ratio")["mean"],
                "decay_rate": r.summary("decay_rate")["mean"],
                "samples": r.samples,
            }
        )
        if r.system.loss is not None:
            rows[-1].update({k: r.summary(k)["mean"] for k in LOSS_COLUMNS})
        if r.system.env is not None:
            env = {**r.system.env.to_dict(), "burst_below": r.system.burst_below}
            rows[-1].update({k: r.summary(k)["mean"] for k in ENV_COLUMNS})
    from ..channel import parse_delay, parse_loss

    lo = parse_loss(loss, "loss")
    dl = parse_delay(delay, "delay")
    return CompareResult(
        rows=rows,
        samples=samples,
        horizon=float(horizon),
        seed=int(seed),
        radius=float(radius),
        loss=lo.to_dict() if lo is not None and lo.active else None,
        delay=dl,
        environment=env,
    )
