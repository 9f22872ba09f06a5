"""The design document: a JSON file that every command reads and writes.

```
{"plant": {"A","B","C"}, "controller": {"A","B","C"}, "trigger": {"gamma","eps1","T"},
 "lmi": {"mu","eps","alpha","beta","weights","time_scale","status"}, "L", "masp",
 "certificate": {"certified": true, ...margins}, "polish": {...}, "trigger_codesign": {...}}
```
A hand-written document with only `plant`, `controller` and `trigger` is accepted (the paper's
published controllers are evaluated that way). `trigger` may give `mu` instead of `gamma`, and may
omit `T` (then `T = (1 - 1e-3) MASP`). A `kind` in `trigger` selects another rule (`jaxetc.rules`; the
paper's rule (14), `rule14`, when absent; `continuous` is its former name) and the rule reads its own
parameters there. NumPy only.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import rules
from .checks import MAX_GAMMA
from .errors import InputError
from .model import Controller, Plant, StaticGain, closed_loop, dwell_time, masp
from .outputs import jsonable, read_json, write_text

__all__ = ["Design", "load_design", "load_plant", "load_controller", "design_from_dict", "plant_from_dict"]


@dataclasses.dataclass(frozen=True, eq=False)
class Design:
    """A controller with its triggering rule (14) for a plant, and how it was obtained."""

    plant: Plant
    controller: Controller | StaticGain
    gamma: float
    eps1: float
    T: float
    trigger_extra: dict = dataclasses.field(default_factory=dict)  # kind, h, sigma, eps, ...
    lmi: dict | None = None
    certificate: Any = None  # a design.certificate.Certificate, or its dict read from a file
    polish: dict | None = None
    trigger_codesign: dict | None = None
    method: str = "given"
    info: dict = dataclasses.field(default_factory=dict)
    cost: dict | None = None  # {"Q": n x n, "R": nu x nu}: the weights of the control cost (checked)
    environment: dict | None = None  # {"disturbance": SPEC, "noise": SPEC}: the run's default (jaxetc.environment)

    @property
    def mu(self) -> float:
        return self.gamma**2

    @property
    def closed_loop(self):
        return closed_loop(self.plant, self.controller)

    @property
    def L(self) -> float:
        return self.closed_loop.L

    @property
    def masp(self) -> float:
        return masp(self.gamma, self.L)

    @property
    def certified(self) -> bool:
        c = self.certificate
        if c is None:
            return False
        return bool(c["certified"] if isinstance(c, dict) else c.certified)

    def trigger_dict(self) -> dict:
        d = {"gamma": float(self.gamma), "eps1": float(self.eps1), "T": float(self.T), "mu": float(self.mu)}
        d.update(self.trigger_extra)
        return d

    def to_dict(self) -> dict:
        d = {
            "plant": self.plant.to_dict(),
            "controller": self.controller.to_dict(),
            "trigger": self.trigger_dict(),
            "L": float(self.L),
            "masp": float(self.masp),
            "method": self.method,
        }
        if self.lmi is not None:
            d["lmi"] = self.lmi
        if self.certificate is not None:
            c = self.certificate
            d["certificate"] = c if isinstance(c, dict) else c.to_dict()
        if self.polish is not None:
            d["polish"] = self.polish
        if self.trigger_codesign is not None:
            d["trigger_codesign"] = self.trigger_codesign
        if self.info:
            d["info"] = self.info
        if self.cost is not None:
            d["cost"] = {k: np.asarray(v).tolist() for k, v in self.cost.items()}
        if self.environment is not None:
            d["environment"] = dict(self.environment)
        return jsonable(d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)

    def save(self, path, overwrite: bool = True) -> None:
        write_text(path, self.to_json() + "\n", overwrite=overwrite)

    def with_trigger(self, **kw) -> Design:
        """A copy with trigger fields replaced (`gamma`, `eps1`, `T`, or extras such as `kind`)."""
        base = {k: kw.pop(k) for k in ("gamma", "eps1", "T") if k in kw}
        extra = dict(self.trigger_extra)
        extra.update(kw)
        return dataclasses.replace(self, **base, trigger_extra=extra)

    @property
    def kind(self) -> str:
        """The canonical kind of the document's rule (`trigger.kind`, default rule (14))."""
        return rules.canonical(self.trigger_extra.get("kind", rules.DEFAULT), "trigger.kind")

    def lacks_gain_for(self, kind: str) -> bool:
        """Whether the rule `kind` would read rule (14)'s `gamma`, `eps1` from this design while its trigger (a rule
        of its own, tabuada, quadratic...) has none (`gamma = 0`)."""
        return rules.rule_class(kind).uses_gain and not rules.rule_class(self.kind).uses_gain and not self.gamma > 0

    def for_rule(self, kind: str, params: dict | None = None) -> Design:
        """This design under the rule `kind` with `params` (`--mode kind:key=value...`, a row of `compare`): the rule
        reads its parameters from the trigger. A rule whose `T` is its own optional dwell time (`Rule.own_dwell`:
        tabuada, quadratic) does not inherit another rule's dwell time: `T = 0` unless `params` give one."""
        params = dict(params or {})
        kind = rules.canonical(kind)
        if kind != self.kind and rules.rule_class(kind).own_dwell and "T" not in params:
            params["T"] = 0.0
        return self.with_trigger(kind=kind, **params)

    def summary(self) -> str:
        lines = [f"jaxetc design ({self.method})"]
        lines.append(f"  plant: n = {self.plant.n}, nu = {self.plant.nu}, ny = {self.plant.ny}")
        names = ("K",) if self.controller.static else ("A", "B", "C")
        for k in names:  # one row a line, the columns aligned under each other
            text = np.array2string(getattr(self.controller, k), precision=5, separator=", ")
            head = f"  controller {k}c = " if k != "K" else "  controller K (u = K y_hat) = "
            lines.append(head + text.replace("\n", "\n" + " " * len(head)))
        lines.append(
            f"  trigger: gamma = {self.gamma:.6g} (mu = {self.mu:.6g}), eps1 = {self.eps1:.6g}, "
            f"T = {self.T:.6g} (MASP {self.masp:.6g}), L = {self.L:.6g}"
        )
        if self.lmi:
            l = self.lmi
            g = lambda k: "—" if l.get(k) is None else f"{l[k]:.6g}"  # noqa: E731
            eps_mu = "—" if l.get("mu") is None or l.get("eps") is None else f"{l['mu'] * l['eps']:.6g}"
            lines.append(
                f"  LMIs: mu = {g('mu')}, eps = {g('eps')}, alpha = {g('alpha')}, beta = {g('beta')}, eps*mu = {eps_mu}, "
                f"weights = {l.get('weights')}, time scale = {_short(l.get('time_scale', 1))}, status = {l.get('status')}"
            )
        if self.trigger_codesign:
            t = self.trigger_codesign
            lines.append(
                f"  co-designed trigger: mu = {t['mu']:.6g}, T = {t['T']:.6g}; polished: mu = {self.mu:.6g}, T = {self.T:.6g}"
            )
        c = self.certificate
        if c is not None:
            cd = c if isinstance(c, dict) else c.to_dict()
            state = "CERTIFIED" if cd["certified"] else "NOT CERTIFIED: " + "; ".join(cd.get("reasons", []))
            lines.append(
                f"  certificate: {state} (margins: (8) {cd['lmi8_margin']:.3g}, P {cd['P_margin']:.3g}, "
                f"Hurwitz {cd['hurwitz_margin']:.3g}, 1 - T/MASP {cd['T_margin']:.3g}; tol {cd['tol']:.2g})"
            )
        return "\n".join(lines)


def _short(v):
    """A number to 4 significant digits for the eye (the document keeps every digit)."""
    return f"{v:.4g}" if isinstance(v, int | float) and not isinstance(v, bool) else v


def _num(d, key, where, positive=False, nonneg=False, maximum=None):
    """A numeric field of a JSON object (a JSON number: not a string, not a boolean), checked by the
    one validation layer."""
    from . import checks

    if key not in d:
        raise InputError(f"{where}: missing field '{key}'")
    v = d[key]
    what = f"{where}.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{what}: expected a number, got {v!r}")
    if positive:
        v = checks.positive_number(v, what)
    elif nonneg:
        v = checks.nonneg_number(v, what)
    else:
        v = checks.finite_number(v, what)
    if maximum is not None and v > maximum:
        raise InputError(f"{what}: expected a number of at most {maximum:g}, got {v!r}")
    return v


def _trigger_extras(tr: dict, where: str) -> dict:
    """What every rule's trigger section may hold besides the rule's own parameters (which the rule checks):
    `h`, the simulator's step or sampling period, a positive number."""
    out = {}
    if "h" in tr and tr["h"] is not None:
        out["h"] = _num(tr, "h", where, positive=True)
    return out


def _abc(d, where, cls):
    from . import checks

    if not isinstance(d, dict) or not all(k in d for k in "ABC"):
        raise InputError(f"{where}: expected an object with matrices 'A', 'B', 'C'")
    allowed = {"A", "B", "C", "D", "dt"} | ({"E"} if cls is Plant else set())
    unknown = sorted(set(d) - allowed)
    if unknown:
        expected = "'A', 'B', 'C'" + (", 'E'" if cls is Plant else "")
        raise InputError(f"{where}: unexpected field(s) {', '.join(map(repr, unknown))} (expected {expected})")
    checks.continuous_time(d.get("dt"), f"{where}.dt")
    extra = {}
    if cls is Plant and d.get("E") is not None:  # the disturbance input (jaxetc.environment)
        extra["E"] = checks.matrix(d["E"], f"{where}.E")
    try:
        obj = cls(
            checks.matrix(d["A"], f"{where}.A"),
            checks.matrix(d["B"], f"{where}.B"),
            checks.matrix(d["C"], f"{where}.C"),
            **extra,
        )
    except InputError as exc:  # the shapes, the order: named as the document's fields
        text, prefix = str(exc), f"{cls.__name__}."
        if text.startswith(prefix):
            raise InputError(f"{where}.{text[len(prefix) :]}") from None
        raise
    checks.zero_feedthrough(d.get("D"), obj.C.shape[0], obj.B.shape[1], f"{where}.D")
    return obj


def plant_from_dict(d, where="plant") -> Plant:
    return _abc(d, where, Plant)


def controller_from_dict(d, where="controller") -> Controller | StaticGain:
    """`{"A", "B", "C"}` (the dynamic controller (3)) or `{"K"}` (a static gain `u = K y_hat`)."""
    if isinstance(d, dict) and "K" in d:
        unknown = sorted(set(d) - {"K"})
        if unknown:
            raise InputError(
                f"{where}: unexpected field(s) {', '.join(map(repr, unknown))} beside 'K' (a static gain has only K)"
            )
        from . import checks

        try:
            return StaticGain(checks.matrix(d["K"], f"{where}.K"))
        except InputError as exc:
            text = str(exc)
            if text.startswith("controller."):
                raise InputError(f"{where}.{text[len('controller.') :]}") from None
            raise
    if isinstance(d, dict) and not all(k in d for k in "ABC"):
        raise InputError(f"{where}: expected an object with matrices 'A', 'B', 'C' (or 'K', a static gain)")
    return _abc(d, where, Controller)


def design_from_dict(d: dict, where: str = "design", require_trigger: bool = True) -> Design:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a JSON object")
    if "plant" not in d or "controller" not in d:
        raise InputError(f"{where}: not a design document (expected 'plant' and 'controller' sections)")
    plant = plant_from_dict(d["plant"], f"{where}.plant")
    controller = controller_from_dict(d["controller"], f"{where}.controller")
    controller.check_fits(plant)
    tr = d.get("trigger")
    if tr is None:
        if require_trigger:
            raise InputError(f"{where}: has no 'trigger' section (expected {{'gamma', 'eps1', 'T'}})")
        tr = {}
    if not isinstance(tr, dict):
        raise InputError(f"{where}.trigger: expected an object")
    kind = rules.canonical(tr.get("kind", rules.DEFAULT), f"{where}.trigger.kind")
    rule_cls = rules.rule_class(kind)
    extra = {k: v for k, v in tr.items() if k not in ("gamma", "eps1", "T", "mu")}
    if "kind" in tr:
        extra["kind"] = kind  # an alias (`continuous`) is written back under the rule's name
    extra.update(_trigger_extras(tr, f"{where}.trigger"))
    rule = rule_cls.from_trigger(tr, f"{where}.trigger", {})  # the rule's own parameters, checked here
    cl = closed_loop(plant, controller)
    rule.validate(cl.nx, cl.ne, f"{where}.trigger")
    rule.check_loop(cl, f"{where}.trigger")
    extra.update({k: v for k, v in rule.fields().items() if k in tr})  # as the rule reads them (a pair, a list)
    if rule_cls.uses_gain or "gamma" in tr or "mu" in tr:
        if "gamma" in tr:
            gamma = _num(tr, "gamma", f"{where}.trigger", nonneg=True, maximum=MAX_GAMMA)
            if "mu" in tr:  # written beside gamma by every jaxetc document: an edit of one of them only is refused
                mu = _num(tr, "mu", f"{where}.trigger", nonneg=True)
                if not abs(mu - gamma * gamma) <= 4 * np.finfo(float).eps * max(mu, gamma * gamma):
                    raise InputError(
                        f"{where}.trigger: mu = {mu!r} is not gamma^2 = {gamma * gamma!r}; give one of them"
                    )
        elif "mu" in tr:
            gamma = math.sqrt(_num(tr, "mu", f"{where}.trigger", nonneg=True, maximum=1e300))
        else:
            raise InputError(f"{where}.trigger: missing field 'gamma' (or 'mu')")
        eps1 = _num(tr, "eps1", f"{where}.trigger", positive=True)
    else:
        gamma, eps1 = 0.0, 1.0
    if "T" in tr:
        T = _num(tr, "T", f"{where}.trigger", nonneg=True)
    elif rule.uses_dwell:
        T = dwell_time(gamma, cl.L)
    else:
        T = 0.0
    cost = check_cost(d.get("cost"), plant, where=f"{where}.cost") if d.get("cost") is not None else None
    environment = _environment_block(d, where)
    for k in ("lmi", "certificate", "polish", "trigger_codesign", "info"):
        if d.get(k) is not None and not isinstance(d[k], dict):
            raise InputError(f"{where}.{k}: expected an object, got {type(d[k]).__name__}")
    c = d.get("certificate")
    if c is not None and not isinstance(c.get("certified"), bool):
        raise InputError(f"{where}.certificate.certified: expected true or false, got {c.get('certified')!r}")
    if not isinstance(d.get("method", "given"), str):
        raise InputError(f"{where}.method: expected a string, got {d['method']!r}")
    return Design(
        plant=plant,
        controller=controller,
        gamma=gamma,
        eps1=eps1,
        T=T,
        trigger_extra=extra,
        lmi=d.get("lmi"),
        certificate=d.get("certificate"),
        polish=d.get("polish"),
        trigger_codesign=d.get("trigger_codesign"),
        method=d.get("method", "given"),
        info=d.get("info") or {},
        cost=cost,
        environment=environment or None,
    )


def check_cost(cost, plant: Plant, where: str = "cost") -> dict:
    """The weights of the control cost `J = int x_p' Q x_p + uhat' R uhat dt`: `{"Q", "R"}` (either may
    be absent: Q = I, R = 0), each symmetric positive semidefinite of the plant's sizes."""
    from . import checks

    if not isinstance(cost, dict):
        raise InputError(f"{where}: expected an object {{'Q': [[...]], 'R': [[...]]}}")
    unknown = sorted(set(cost) - {"Q", "R"})
    if unknown:
        raise InputError(f"{where}: unexpected field(s) {', '.join(map(repr, unknown))} (expected 'Q', 'R')")
    Q = checks.psd_matrix(cost.get("Q", 1.0), f"{where}.Q", plant.n)
    R = checks.psd_matrix(cost.get("R", 0.0), f"{where}.R", plant.nu)
    return {"Q": Q, "R": R}


def _source(src, what: str, kinds: str) -> None:
    """A document's source must be one of what the loaders read: refused in one line naming the argument (a
    None or a list reached pathlib, which raised TypeError)."""
    if not isinstance(src, (str, Path, dict)):
        raise InputError(
            f"{what}: expected {kinds}, a dict, a JSON file's path or a shipped example's name, got "
            f"{type(src).__name__}"[:200]
        )


def load_design(src, require_trigger: bool = True) -> Design:
    """A Design from a Design, a dict, a JSON path, or the name of a shipped example design."""
    if isinstance(src, Design):
        return src
    _source(src, "design", "a Design")
    if isinstance(src, dict):
        return design_from_dict(src, require_trigger=require_trigger)
    from . import examples

    if isinstance(src, str) and src in examples.DESIGNS:
        return design_from_dict(examples.DESIGNS[src](), where=src, require_trigger=require_trigger)
    if isinstance(src, str) and "#" in src and not Path(src).exists():
        return _from_front(src, require_trigger)
    return design_from_dict(read_json(src, "DESIGN"), where=str(src), require_trigger=require_trigger)


def _from_front(src: str, require_trigger: bool) -> Design:
    """`FILE#TRIAL`: the design of one trial in a Pareto front written by `optimize --pareto --out FILE`."""
    path, _, trial = src.rpartition("#")
    d = read_json(path, "DESIGN")
    designs = d.get("designs")
    if d.get("jaxetc") != "pareto front" or not isinstance(designs, list):
        raise InputError(f"DESIGN {src}: {path} is not a Pareto front (written by optimize --pareto --out)")
    trials = [(x.get("info") or {}).get("optimize", {}).get("trial") if isinstance(x, dict) else None for x in designs]
    try:
        k = trials.index(int(trial))
    except ValueError:
        raise InputError(
            f"DESIGN {src}: no trial {trial!r} in the front (its trials: {', '.join(str(t) for t in trials)})"
        ) from None
    return design_from_dict(designs[k], where=f"{path}#{trial}", require_trigger=require_trigger)


def _environment_block(d: dict, where: str) -> dict | None:
    """A document's `"environment": {"disturbance": SPEC, "noise": SPEC}` (jaxetc.environment), checked as a run reads
    it (`environment.parse_environment`) and its specs written canonically; None where it has none."""
    if d.get("environment") is None:
        return None
    from .environment import parse_environment

    env = parse_environment(doc=d["environment"], explicit=True, where=f"{where}.environment")
    assert env is not None  # explicit: an Environment, active or not
    return env.to_dict() or None


def load_environment(src) -> dict | None:
    """The `environment` block of a plant or design document (a dict or a JSON path; None for a shipped example or a
    model object, which have none): the run's default disturbance and noise, as `load_design` reads them."""
    if not isinstance(src, (str, Path, dict)):
        return None
    from . import examples

    if isinstance(src, str) and (src in examples.PLANTS or src in examples.DESIGNS):
        return None
    d = src if isinstance(src, dict) else read_json(src, "PLANT")
    return _environment_block(d, "PLANT" if not isinstance(src, (str, Path)) else str(src))


def load_plant(src) -> Plant:
    """A Plant from a Plant, a dict, a JSON path (a plant or a design document), or an example name."""
    if isinstance(src, Plant):
        return src
    from . import examples
    from .model import is_state_space

    if is_state_space(src):
        return Plant(src)
    _source(src, "plant", "a Plant, a state-space object")
    if isinstance(src, str) and src in examples.PLANTS:
        return examples.PLANTS[src]()
    if isinstance(src, str) and src in examples.DESIGNS:
        return plant_from_dict(examples.DESIGNS[src]()["plant"], src)
    d = src if isinstance(src, dict) else read_json(src, "PLANT")
    if "plant" in d and isinstance(d["plant"], dict):
        d = d["plant"]
    return plant_from_dict(d, "PLANT" if not isinstance(src, (str, Path)) else str(src))


def load_controller(src, plant: Plant | None = None) -> Controller | StaticGain:
    """A Controller from `{"A","B","C"}` (or a StaticGain from `{"K"}`), a design document (its controller), or a
    shipped design's name."""
    from . import examples
    from .model import is_state_space

    if isinstance(src, Controller | StaticGain):
        c = src
    elif is_state_space(src):
        c = Controller(src)
    elif isinstance(src, str) and src in examples.DESIGNS:
        c = controller_from_dict(examples.DESIGNS[src]()["controller"], src)
    else:
        _source(src, "controller", "a Controller, a state-space object")
        d = src if isinstance(src, dict) else read_json(src, "--controller")
        if "controller" in d and isinstance(d["controller"], dict):
            d = d["controller"]
        c = controller_from_dict(d, "--controller")
    if plant is not None:
        c.check_fits(plant)
    return c
