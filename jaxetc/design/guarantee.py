"""The guarantee of a design for a triggering scheme, re-checked now in float64.

Theorem 1 (through the emulation condition (8) that its proof establishes) gives global asymptotic
stability of the hybrid model (5)-(6) under rule (14) when three things hold:
- `A1` is Hurwitz;
- `0 < T < MASP(gamma, L)` (15);
- condition (8) holds for the trigger's `gamma`, `eps1` with some `P > 0`.
Time-triggered sampling with period `h < MASP` rests on the same `gamma` (the L2 gain of (8)), so the
same three checks apply with `h` in place of `T`.

The third check is never taken on trust: the document's `P` (its `certificate.P`) is checked with
`check_certificate`; where the document has no `P`, or its `P` does not certify this trigger (an edited
document), the `P` of (8) with the largest margin is searched (`lmi.find_lyapunov`) and that `P` is
certified in float64 the same way. A trigger for which no `P` certifies does not hold, whatever the
document says: a hand-written `{"gamma": 1e-3, "eps1": 1, "T": 1}` on a stable loop passes the first two
checks (its MASP is large) and diverges.

PETC and the decentralised rule are not covered by Theorem 1: nothing is claimed for them (`status`
"not covered"), but a loop whose `A1` is not Hurwitz fails for every scheme.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import numpy as np

from .. import rules
from ..document import Design
from ..errors import InputError
from ..model import masp
from ..outputs import cache_dir, dumps, write_text
from .certificate import Certificate, check_certificate
from .relative import certify_relative

__all__ = ["guarantee", "describe"]


def _lmi8(design: Design, T: float) -> tuple[str, list[str], Certificate | None]:
    """Condition (8) for the design's trigger: ("verified" | "found" | "failed", reasons, certificate)."""
    cl = design.closed_loop
    if not (design.mu > 0 and design.eps1 > 0 and math.isfinite(design.mu) and math.isfinite(design.eps1)):
        return (
            "failed",
            [f"condition (8) needs gamma > 0 and eps1 > 0, got gamma = {design.gamma:.6g}, eps1 = {design.eps1:.6g}"],
            None,
        )
    c = design.certificate
    cd = c if isinstance(c, dict) else (c.to_dict() if c is not None else None)
    notes = []
    if cd and cd.get("P") is not None:
        try:
            cert = check_certificate(
                cl, np.asarray(cd["P"], float), design.mu, design.eps1, T, state_scaling=cd.get("state_scaling")
            )
        except Exception as exc:  # a malformed P: searched for below
            notes.append(f"the document's P could not be checked ({type(exc).__name__})")
        else:
            if _lmi_ok(cert):
                return "verified", [], cert
            notes.append("the document's P does not certify this trigger")
    cached = _cached_P(design)
    if cached is not None:  # a P found by an earlier search: a candidate, certified again here in float64
        P, d = cached
        cert = check_certificate(cl, P, design.mu, design.eps1, T, P_source="lyapunov search (cached)", state_scaling=d)
        if _lmi_ok(cert):
            return "found", [], cert  # holds: the document's own P, if it failed, is not what it rests on
    from .trigger import certify  # deferred on purpose: the Lyapunov search imports cvxpy

    cert = certify(design.with_trigger(T=T))
    if cert.P is not None and _lmi_ok(cert):
        _store_P(design, cert)
        return "found", [], cert
    if cert.P is None:
        why = "no P > 0 satisfies it (the Lyapunov search is infeasible)"
    else:
        why = (
            f"the best P found has margins (8) {cert.lmi8_margin:.3g}, P {cert.P_margin:.3g}, "
            f"below the certification threshold {cert.tol:.2g}"
        )
    return (
        "failed",
        notes + [f"condition (8) does not hold for gamma = {design.gamma:.6g}, eps1 = {design.eps1:.6g}: {why}"],
        cert,
    )


def _cache_path(design: Design):
    d = cache_dir()
    if d is None:
        return None
    blob = dumps(
        {
            "plant": design.plant.to_dict(),
            "controller": design.controller.to_dict(),
            "mu": design.mu,
            "eps1": design.eps1,
        }
    )
    return d / "guarantee" / f"{hashlib.sha256(blob.encode()).hexdigest()[:32]}.json"


def _cached_P(design: Design):
    """`(P, state_scaling)` of an earlier Lyapunov search for this loop and trigger, or None (the search imports
    cvxpy, half a second of a repeated evaluate of a printed design). Only a candidate: it is certified again."""
    p = _cache_path(design)
    if p is None or not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text())
        P = np.asarray(rec["P"], float)
        d = None if rec.get("state_scaling") is None else np.asarray(rec["state_scaling"], float)
        n = design.closed_loop.A1.shape[0]
        if P.shape != (n, n) or (d is not None and d.shape != (design.plant.n,)):
            return None
        return P, d
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _store_P(design: Design, cert: Certificate) -> None:
    p = _cache_path(design)
    if p is None:
        return
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        write_text(p, dumps({"P": cert.P, "state_scaling": cert.state_scaling}) + "\n")
    except (OSError, InputError):  # a read-only cache: nothing saved
        pass


def _lmi_ok(cert: Certificate) -> bool:
    return bool(cert.lmi8_margin > cert.tol and cert.P_margin > cert.tol)


def guarantee(design: Design, mode: str | None = None, h: float | None = None) -> dict:
    """The design's guarantee for a scheme, every inequality re-checked in float64.

    Arguments:
        design: the design (its plant, controller and trigger `gamma`, `eps1`, `T`).
        mode: the rule's kind (`jaxetc.rules`; default the document's `trigger.kind`, else rule14).
        h: the period of `periodic` (default the document's `h`, else `T`).

    Returns:
        `{"status", "holds", "covered", "checked", "reasons", "certificate", "margins"}`: `status` is
        "holds", "fails", "not covered" (a scheme Theorem 1 says nothing about) or "uncertified" (a user's rule);
        `holds` is True only for "holds"; `certificate` says where the
        `P` of (8) came from ("verified": the document's; "found": the Lyapunov search; "failed";
        "absent" where (8) is not what the scheme rests on).
    """
    kind = rules.canonical(mode or design.trigger_extra.get("kind", rules.DEFAULT))
    rule_cls = rules.rule_class(kind)
    tr = design.trigger_dict() if rules.canonical(design.trigger_extra.get("kind", rules.DEFAULT)) == kind else {}
    rule = rule_cls.from_trigger(tr, "trigger", {}) if rule_cls.guarantee == "theorem1" else None
    cl = design.closed_loop
    reasons, checked = [], ["A1 Hurwitz"]
    with np.errstate(all="ignore"):
        eig = np.linalg.eigvals(cl.A1)
    stable = bool(np.max(eig.real) < 0)
    if not stable:
        reasons.append(f"the closed loop is not stable: A1 has an eigenvalue with real part {np.max(eig.real):.4g}")
    is_covered = rule is not None
    cert_state, margins = "absent", {}
    extra: dict = {}
    if rule_cls.guarantee == "relative":
        rel: Any = rule_cls.from_trigger(tr, "trigger", {})  # a rule with `sigma` and `covered` (rules.Tabuada)
        rel.check_loop(cl, "trigger")
        if rel.covered:
            is_covered = True
            checked.append("Tabuada's condition (S-procedure) with a P certified in float64")
            if stable:
                r = certify_relative(cl, rel.sigma)
                cert_state = "found" if r["ok"] else "failed"
                margins = dict(r["margins"])
                if r["reason"]:
                    reasons.append(r["reason"])
                extra["tau_bound"] = r["tau_bound"]
                if not (r["tau_bound"] > 0):
                    reasons.append(f"Tabuada's bound on the inter-transmission times is {r['tau_bound']:g} s")
                extra["P_source"] = r["P_source"]
                checked.append("inter-transmission times >= Tabuada's bound")
            for what, failed in rel.guarantee_checks():
                checked.append(what)
                if failed is not None:
                    reasons.append(f"{what} fails: {failed}")
        else:
            extra["note"] = (
                "Tabuada's certificate covers the rule checked continuously without a dwell time; "
                "sampled or with a dwell time nothing is claimed"
            )
    if rule is not None:
        m = masp(design.gamma, cl.L) if design.gamma > 0 else math.inf
        t = rule.guarantee_time(design, h)
        T = float(t) if t is not None else math.nan
        if rule.uses_dwell:
            checked.append("T < MASP (15)")
            if not (0 < T < m):
                reasons.append(
                    f"T = {T:.6g} is not in (0, MASP = {m:.6g}) of (15) for gamma = {design.gamma:.6g}, L = {cl.L:.6g}"
                )
        else:
            checked.append("h < MASP (15)")
            if not (0 < T < m):
                reasons.append(f"the period h = {t} is not in (0, MASP = {m:.6g})")
        if stable:
            checked.append("condition (8) with a P certified in float64")
            cert_state, why, cert = _lmi8(design, T if math.isfinite(T) and T > 0 else design.T)
            reasons += why
            if cert is not None:
                margins = {"lmi8": cert.lmi8_margin, "P": cert.P_margin, "tol": cert.tol}
        if math.isfinite(m) and T > 0:
            margins["T"] = 1.0 - T / m
        for what, failed in rule.guarantee_checks():  # the rule's own conditions on top of Theorem 1's
            checked.append(what)
            if failed is not None:
                reasons.append(f"{what} fails: {failed}")
    if reasons:
        status = "fails"
    elif is_covered:
        status = "holds"
    elif rule_cls.guarantee == "uncertified":
        status = "uncertified"
        reasons.append(f"the {kind} rule is a user's rule: nothing certifies it")
    else:
        status = "not covered"
    out = {
        "status": status,
        "holds": status == "holds",
        "covered": is_covered,
        "checked": checked,
        "reasons": reasons,
        "certificate": cert_state,
        "margins": margins,
    }
    out.update(extra)
    return out


def describe(g: dict) -> str:
    """The guarantee in one line, as the commands print it (with the caveat of a lossy channel, `g["channel"]`)."""
    text = _describe(g)
    return text + (f" [{g['channel']}]" if g.get("channel") else "")


def _describe(g: dict) -> str:
    if g["status"] == "holds":
        if "tau_bound" in g:
            if g.get("channel"):  # the bound is the nominal loop's: noise, for one, can take it to 0
                return (
                    f"holds for the nominal loop (Tabuada's condition certified with a P from the "
                    f"{g.get('P_source', 'search')}); its bound on the inter-transmission times, "
                    f"{g['tau_bound']:.4g} s, is not claimed here"
                )
            return (
                f"holds (Tabuada's condition certified with a P from the {g.get('P_source', 'search')}; "
                f"inter-transmission times >= {g['tau_bound']:.4g} s)"
            )
        src = {"verified": "the document's P", "found": "a P found by the Lyapunov search"}.get(g["certificate"], "")
        return "holds" + (f" (condition (8) certified with {src})" if src else "")
    if g["status"] == "not covered":
        if g.get("note"):
            return f"not covered ({g['note']})"
        return "not covered (Theorem 1 says nothing about this scheme; no guarantee is claimed)"
    if g["status"] == "uncertified":
        return "UNCERTIFIED: " + "; ".join(g["reasons"])
    return "DOES NOT HOLD: " + "; ".join(g["reasons"])
