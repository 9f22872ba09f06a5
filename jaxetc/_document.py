"""The design document: a JSON file that every command reads and writes.

```
{"plant": {"A","B","C"}, "controller": {"A","B","C"}, "trigger": {"gamma","eps1","T"},
 "lmi": {"mu","eps","alpha","beta","weights","time_scale","status"}, "L", "masp",
 "certificate": {"certified": true, ...margins}, "polish": {...}, "trigger_codesign": {...}}
```
A hand-written document with only `plant`, `controller` and `trigger` is accepted (the paper's
published controllers are evaluated that way). `trigger` may give `mu` instead of `gamma`, and may
omit `T` (then `T = (1 - 1e-3) MASP`). A `kind` in `trigger` selects another scheme for the
simulator (`continuous`, the paper's rule (14), when absent). NumPy only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ._errors import InputError
from ._model import Controller, Plant, closed_loop, dwell_time, masp

__all__ = ["Design", "load_design", "atomic_write_text", "read_json"]

TRIGGER_KINDS = ("continuous", "periodic", "petc", "decentralized")


@dataclasses.dataclass(frozen=True, eq=False)
class Design:
    """A controller with its triggering rule (14) for a plant, and how it was obtained."""

    plant: Plant
    controller: Controller
    gamma: float
    eps1: float
    T: float
    trigger_extra: dict = dataclasses.field(default_factory=dict)  # kind, h, sigma, eps, ...
    lmi: dict | None = None
    certificate: object | None = None  # Certificate or a dict read from a file
    polish: dict | None = None
    trigger_codesign: dict | None = None
    method: str = "given"
    info: dict = dataclasses.field(default_factory=dict)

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
        return _jsonable(d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path, overwrite: bool = True) -> None:
        atomic_write_text(path, self.to_json() + "\n", overwrite=overwrite)

    def with_trigger(self, **kw) -> "Design":
        """A copy with trigger fields replaced (`gamma`, `eps1`, `T`, or extras such as `kind`)."""
        base = {k: kw.pop(k) for k in ("gamma", "eps1", "T") if k in kw}
        extra = dict(self.trigger_extra)
        extra.update(kw)
        return dataclasses.replace(self, **base, trigger_extra=extra)

    def summary(self) -> str:
        lines = [f"jaxetc design ({self.method})"]
        lines.append(f"  plant: n = {self.plant.n}, nu = {self.plant.nu}, ny = {self.plant.ny}")
        np.set_printoptions(precision=5, suppress=False)
        for k in ("A", "B", "C"):
            lines.append(f"  controller {k}c = {np.array2string(getattr(self.controller, k), precision=5, separator=', ')}")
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
                f"weights = {l.get('weights')}, time scale = {l.get('time_scale', 1)}, status = {l.get('status')}"
            )
        if self.trigger_codesign:
            t = self.trigger_codesign
            lines.append(f"  co-designed trigger: mu = {t['mu']:.6g}, T = {t['T']:.6g}; polished: mu = {self.mu:.6g}, T = {self.T:.6g}")
        c = self.certificate
        if c is not None:
            cd = c if isinstance(c, dict) else c.to_dict()
            state = "CERTIFIED" if cd["certified"] else "NOT CERTIFIED: " + "; ".join(cd.get("reasons", []))
            lines.append(
                f"  certificate: {state} (margins: (8) {cd['lmi8_margin']:.3g}, P {cd['P_margin']:.3g}, "
                f"Hurwitz {cd['hurwitz_margin']:.3g}, 1 - T/MASP {cd['T_margin']:.3g}; tol {cd['tol']:.2g})"
            )
        return "\n".join(lines)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating,)):
        o = float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    return o


def atomic_write_text(path, text: str, overwrite: bool = True) -> None:
    """Write a file through a temporary file and a rename: never half-written."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path}: exists already; refusing to overwrite it")
    if path.exists() and path.is_dir():
        raise InputError(f"{path}: is a directory, expected a file path")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{path}: the directory {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp creates 0600; a written file keeps the umask's mode
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_json(path, what: str) -> dict:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what}: no such file {path}")
    if p.is_dir():
        raise InputError(f"{what}: {path} is a directory, expected a JSON file")
    try:
        with open(p) as f:
            d = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{what}: {path} is not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise InputError(f"{what}: {path} must hold a JSON object")
    return d


def _num(d, key, where, positive=False, nonneg=False):
    if key not in d:
        raise InputError(f"{where}: missing field '{key}'")
    v = d[key]
    if isinstance(v, str) and v in ("inf", "-inf"):
        v = float(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{where}.{key}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise InputError(f"{where}.{key}: expected a finite number, got {v}")
    if positive and not v > 0:
        raise InputError(f"{where}.{key}: expected a positive number, got {v}")
    if nonneg and not v >= 0:
        raise InputError(f"{where}.{key}: expected a number >= 0, got {v}")
    return v


def _abc(d, where, cls):
    if not isinstance(d, dict) or not all(k in d for k in "ABC"):
        raise InputError(f"{where}: expected an object with matrices 'A', 'B', 'C'")
    return cls(d["A"], d["B"], d["C"])


def plant_from_dict(d, where="plant") -> Plant:
    return _abc(d, where, Plant)


def controller_from_dict(d, where="controller") -> Controller:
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
    kind = tr.get("kind", "continuous")
    if kind not in TRIGGER_KINDS:
        raise InputError(f"{where}.trigger.kind: expected one of {', '.join(TRIGGER_KINDS)}, got {kind!r}")
    extra = {k: v for k, v in tr.items() if k not in ("gamma", "eps1", "T", "mu")}
    if kind in ("continuous", "petc") or "gamma" in tr or "mu" in tr:
        if "gamma" in tr:
            gamma = _num(tr, "gamma", f"{where}.trigger", nonneg=True)
        elif "mu" in tr:
            gamma = math.sqrt(_num(tr, "mu", f"{where}.trigger", nonneg=True))
        else:
            raise InputError(f"{where}.trigger: missing field 'gamma' (or 'mu')")
        eps1 = _num(tr, "eps1", f"{where}.trigger", positive=True)
    else:
        gamma, eps1 = 0.0, 1.0
    cl = closed_loop(plant, controller)
    if "T" in tr:
        T = _num(tr, "T", f"{where}.trigger", nonneg=True)
    elif kind in ("continuous",):
        T = dwell_time(gamma, cl.L)
    else:
        T = 0.0
    return Design(
        plant=plant, controller=controller, gamma=gamma, eps1=eps1, T=T, trigger_extra=extra,
        lmi=d.get("lmi"), certificate=d.get("certificate"), polish=d.get("polish"),
        trigger_codesign=d.get("trigger_codesign"), method=d.get("method", "given"), info=d.get("info") or {},
    )


def load_design(src, require_trigger: bool = True) -> Design:
    """A Design from a Design, a dict, a JSON path, or the name of a shipped example design."""
    if isinstance(src, Design):
        return src
    if isinstance(src, dict):
        return design_from_dict(src, require_trigger=require_trigger)
    from . import _examples

    if isinstance(src, str) and src in _examples.DESIGNS:
        return design_from_dict(_examples.DESIGNS[src](), where=src, require_trigger=require_trigger)
    return design_from_dict(read_json(src, "DESIGN"), where=str(src), require_trigger=require_trigger)


def load_plant(src) -> Plant:
    """A Plant from a Plant, a dict, a JSON path (a plant or a design document), or an example name."""
    if isinstance(src, Plant):
        return src
    from . import _examples

    if isinstance(src, str) and src in _examples.PLANTS:
        return _examples.PLANTS[src]()
    if isinstance(src, str) and src in _examples.DESIGNS:
        return plant_from_dict(_examples.DESIGNS[src]()["plant"], src)
    d = src if isinstance(src, dict) else read_json(src, "PLANT")
    if "plant" in d and isinstance(d["plant"], dict):
        d = d["plant"]
    return plant_from_dict(d, "PLANT" if not isinstance(src, (str, Path)) else str(src))


def load_controller(src, plant: Plant | None = None) -> Controller:
    """A Controller from `{"A","B","C"}` or a design document (its controller)."""
    if isinstance(src, Controller):
        c = src
    else:
        d = src if isinstance(src, dict) else read_json(src, "--controller")
        if "controller" in d and isinstance(d["controller"], dict):
            d = d["controller"]
        c = controller_from_dict(d, "--controller")
    if plant is not None:
        c.check_fits(plant)
    return c
