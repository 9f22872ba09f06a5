"""A dynamic rule with the paper's dwell time: rule (14)'s slack filtered into an internal variable `eta`.

`trigger: {"kind": "dynamic", "gamma", "eps1", "T", "lam", "theta", "eta0"}`, on the command line
`dynamic:lam=0.1:theta=1[:eta0=0]`. With `s(x, e) = eps1 |y|^2 - gamma^2 |e|^2` the slack of (14):

    eta' = -lam eta + s(x, e)   once tau >= T,      eta' = -lam eta   while tau < T,
    a transmission when tau >= T and eta + theta s(x, e) <= 0,   eta unchanged by a transmission,

`eta(0) = eta0 >= 0`, `lam > 0`, `theta >= 0` (`theta -> inf` gives back rule (14): `s <= 0`). This is the
family of Girard (IEEE TAC 60(7), 2015) and of Dolk, Borgers and Heemels (IEEE TAC 62(1), 2017), whose
rules with a dwell time ("time regularisation") have this form; in Dolk et al. the filter also runs inside
the dwell time with the slack of the time-regularised storage function, which needs that function's
`phi(tau)`; here it only decays there (`eta' = -lam eta <= 0`), the form the project's issue asks for, which
keeps `eta >= 0` without it. Like (14), jump priority on the boundary: at `tau = T`
a transmission at once if `eta + theta s <= 0` already.

Why the design's own certificate covers it (docs/dynamic-rule.md has the argument in full):
- the inter-transmission times are at least `T` by construction (no transmission while `tau < T`);
- `eta >= 0` along every solution: inside the dwell time `eta` only decays; after it, the flow set
  `eta + theta s >= 0` gives `s >= -eta / theta`, so `eta' >= -(lam + 1 / theta) eta`, and `eta(t) >=
  e^{-(lam + 1/theta) t} eta(t0) >= 0` (for `theta = 0` the flow set is `eta >= 0` itself); jumps keep it;
- condition (8) with its `P` reads, with `V = x' P x`: `V' <= -|A2 x|^2 - s(x, e) - m |(x, e)|^2` along every
  flow (`m > 0` its float64 margin), so after the dwell time the storage function `V + eta` has
  `(V + eta)' <= -m |(x, e)|^2 - lam eta < 0`: the same decrease the static rule gets from `s >= 0`, with
  `eta` paying for the stretches where `s < 0`. Inside the dwell time `eta` only adds `-lam eta <= 0` to
  the paper's argument for (14) (the MASP condition `T < MASP` (15)).
So the float64 checks are Theorem 1's (A1 Hurwitz, `T < MASP`, (8) with a certified `P`) and this rule's own:
`lam > 0`, `theta >= 0`, `eta0 >= 0` (`guarantee_checks`). The tests check along simulated solutions that
`eta >= 0` and that `V + eta` decreases after the dwell time.
"""

from __future__ import annotations

import dataclasses

from .. import checks
from ..errors import InputError
from .base import Memory, param_name
from .rule14 import Rule14, rule14_form

__all__ = ["Dynamic"]


def _param(trigger, options, key, where):
    v = options.get(key, trigger.get(key))
    if v is None:
        return None
    return checks.finite_number(v, param_name(where, key))


@dataclasses.dataclass(frozen=True)
class Dynamic(Rule14):
    """Rule (14)'s form, dwell time, step and guarantee time, with an internal variable on top (`memory`)."""

    kind = "dynamic"
    aliases = ()
    doc = "rule (14)'s slack filtered into eta (Girard 2015, Dolk et al. 2017): transmit when eta + theta s <= 0"
    title = "the dynamic rule"
    spec_keys = ("lam", "theta", "eta0", "T")
    lam: float = 0.1
    theta: float = 1.0
    eta0: float = 0.0

    @classmethod
    def from_trigger(cls, trigger, where, options):
        vals = {}
        for key in ("lam", "theta", "eta0"):
            v = _param(trigger, options, key, where)
            if v is None:
                if key in ("lam", "theta"):
                    raise InputError(
                        f"{param_name(where, key)}: missing (the dynamic rule needs lam > 0 and theta >= 0, e.g. "
                        "dynamic:lam=0.1:theta=1)"
                    )
                v = 0.0
            vals[key] = v
        if not vals["lam"] > 0:
            raise InputError(f"{param_name(where, 'lam')}: expected a positive rate (1/s), got {vals['lam']:g}")
        if not vals["theta"] >= 0:
            raise InputError(f"{param_name(where, 'theta')}: expected a number >= 0, got {vals['theta']:g}")
        if not vals["eta0"] >= 0:
            raise InputError(
                f"{param_name(where, 'eta0')}: expected a number >= 0 (eta starts non-negative), got {vals['eta0']:g}"
            )
        return cls(**vals)

    def fields(self):
        return {"lam": self.lam, "theta": self.theta, "eta0": self.eta0}

    def memory(self, design, cl, nz):
        return Memory(lam=self.lam, theta=self.theta, S=(-rule14_form(design, cl, nz),), eta0=self.eta0)

    def guarantee_checks(self):
        ok = self.lam > 0 and self.theta >= 0 and self.eta0 >= 0
        why = None if ok else f"lam = {self.lam:g}, theta = {self.theta:g}, eta0 = {self.eta0:g}"
        return [("lam > 0, theta >= 0, eta0 >= 0 (the storage function V + eta, eta >= 0)", why)]
