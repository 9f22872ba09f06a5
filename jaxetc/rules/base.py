"""The base class of a triggering rule (see `jaxetc.rules`)."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

__all__ = ["Rule", "Memory", "param_name"]


def param_name(where: str, key: str) -> str:
    """A rule's parameter as its messages name it: `trigger.lam` in a document, `--mode dynamic:lam` on the command
    line (`where` ends with the rule's `kind:` there)."""
    return where + key if where.endswith(":") else f"{where}.{key}"


@dataclasses.dataclass(frozen=True, eq=False)
class Memory:
    """A rule's internal variable, one per node (a dynamic rule): `eta' = -lam eta + z' S_q z` once the dwell time
    is over (`eta' = -lam eta` within it), `eta(0) = eta0`, unchanged by a transmission; node `q` transmits when
    `theta phi_q(z) - eta_q >= 0`, `phi_q` its form of `forms` (minus its offset). The kernel follows `eta`
    exactly along the flow (`sim.tables.memory_polynomials`, Van Loan over a step) and scales it with the
    square of a renormalisation (the rule is homogeneous of degree 2 in `(z, sqrt(eta))`)."""

    lam: float
    theta: float
    S: tuple  # one (nz, nz) symmetric form per node: the integrand of eta
    eta0: float = 0.0


@dataclasses.dataclass(frozen=True)
class Rule:
    """A triggering rule: its parameters (dataclass fields) and everything that depends on them.

    Subclasses set `kind` (and optionally `aliases`, `doc`), implement `forms` and `default_step`, and override
    what differs from the defaults below. Instances are immutable and compare by their parameters.
    """

    kind: ClassVar[str] = ""
    aliases: ClassVar[tuple[str, ...]] = ()
    doc: ClassVar[str] = ""
    #: what the guarantee rests on: "theorem1" (A1 Hurwitz, (8) with a P certified in float64, and
    #: `guarantee_time` < MASP (15)), "none" (a scheme the paper compares with: nothing is claimed) or
    #: "uncertified" (the default, a user's rule: evaluated only with --allow-uncertified, and said so), or
    #: "relative" (Tabuada's S-procedure certificate, `jaxetc.design.relative`, where the rule's `covered` says so)
    guarantee: ClassVar[str] = "uncertified"
    #: whether the document's `gamma`, `eps1` are this rule's parameters (rule (14)'s family)
    uses_gain: ClassVar[bool] = False
    #: whether the trigger's `T` is this rule's own optional dwell time (0: none), not rule (14)'s: a design of another
    #: rule put under this one (`Design.for_rule`) does not pass its `T` on
    own_dwell: ClassVar[bool] = False
    #: the parameters `kind:key=value` may give on the command line (None: not checked there)
    spec_keys: ClassVar[tuple[str, ...] | None] = None

    # --- what the simulator needs (properties, so that a rule's parameters may decide them)
    @property
    def sampled(self) -> bool:
        """Checked only at multiples of `h` (else continuously, the crossing localised inside each step)."""
        return False

    @property
    def homogeneous(self) -> bool:
        """Trigger of degree 2 in `z` (no absolute threshold): a renormalised state changes no event time."""
        return True

    @property
    def uses_dwell(self) -> bool:
        """No transmission within `T` of the last one (the dwell time of (14)); at `tau = T` one at once if
        the trigger holds then."""
        return False

    @property
    def forced_after(self) -> int:
        """A sampled rule's forced transmission: `k` periods after the last one whatever the trigger (0: none)."""
        return int(getattr(self, "kmax", 0) or 0)

    @property
    def always(self) -> bool:
        """A sampled rule that transmits at every sample (time-triggered): its forms are not evaluated."""
        return False

    @classmethod
    def from_trigger(cls, trigger: dict, where: str, options: dict) -> Rule:
        """The rule from a document's `trigger` section (`where` names it in errors) and `options` given on the
        command line or in Python (precedence). The default: a rule without parameters."""
        return cls()

    def fields(self) -> dict[str, Any]:
        """Its parameters as the document's `trigger` section writes them (besides `kind`)."""
        return {}

    def forms(self, design, cl, nz: int) -> tuple[list[np.ndarray], list[float]]:
        """`(Qs, offsets)`: one quadratic form over `z = (x, e)` and one offset per node."""
        raise NotImplementedError

    def reset_mask(self, nx: int, ny: int, nu: int) -> np.ndarray:
        """Rows: nodes; columns: which components of `z` a node's transmission sets to zero (default: one node
        resetting all of `e`)."""
        m = np.zeros((1, nx + ny + nu))
        m[0, nx:] = 1
        return m

    def default_step(self, design, T: float, lam: float) -> float:
        """The simulator's step (continuous rules) or the sampling period (sampled ones) when none is given;
        `lam` is the flow's fastest rate (1/s)."""
        raise NotImplementedError

    def guarantee_time(self, design, h: float | None) -> float | None:
        """For a rule whose guarantee is Theorem 1's: the time that must lie in (0, MASP): the dwell time, or
        the sampling period."""
        return None

    def memory(self, design, cl, nz: int) -> Memory | None:
        """The rule's internal variable (a dynamic rule), or None (a static rule: the default)."""
        return None

    def guarantee_checks(self) -> list[tuple[str, str | None]]:
        """What a rule adds to Theorem 1's checks (`guarantee == "theorem1"`): `(what was checked, the reason it
        fails or None)` each. Default: nothing."""
        return []

    def check_loop(self, cl, where: str) -> None:
        """Checks that need the closed loop (`model.ClosedLoop`): a state-feedback rule on a plant with `C != I`, a
        rule that needs the controller's own transmissions on a static gain, are refused here. Default: none."""

    def validate(self, nx: int, ne: int, where: str) -> None:
        """Checks that need the loop's sizes (`nx` states, `ne` errors): a form of the wrong size is refused here."""
