"""Triggering rules as plug-ins: one class a rule, each in its own file, in one registry (no JAX, no cvxpy).

A rule owns everything about itself: its parameters and their checks (one-line errors naming the design
document's field or the option), their round trip through the document's `trigger` section, what its
guarantee rests on (`guarantee`: Theorem 1's float64 checks with the rule's dwell time or period, nothing, or
"uncertified"), whether it uses the dwell time of (14), whether it is homogeneous, its default step, and
what the simulator's kernel needs of it: its trigger functions as quadratic forms of `z = (x, e)` (one a
node: `phi_q = z' Q_q z - offset_q`, the node transmits when `phi_q >= 0`), which parts of `e` a node's
transmission resets, whether it is checked continuously (localised inside each step) or at multiples of `h`.

The built-in rules: `rule14` (the paper's (14); `continuous` is the same rule under its former name),
`periodic` (time-triggered at the MASP), `petc` (rule (14)'s condition checked every `h`), `decentralized`
(Donkers & Heemels 2012), `quadratic` (a user's own form over `z`, from the design document) and `dynamic`
(rule (14)'s slack filtered into an internal variable `eta`: a rule with memory, `Rule.memory`) and `tabuada`
(Tabuada 2007's relative rule `|e| >= sigma |x|` for state feedback, sampled, with a dwell time or Girard's memory).

Adding a rule is one class (a subclass of `Rule`) and `register(TheRule)`; the list of kinds exists only
here (`kinds()`), and `canonical(kind)` resolves an alias or refuses an unknown kind in one line.
"""

from __future__ import annotations

from .. import checks
from ..errors import InputError
from .base import Memory, Rule

__all__ = [
    "Rule",
    "Memory",
    "register",
    "register_rule",
    "unregister",
    "kinds",
    "canonical",
    "rule_class",
    "rule_for",
    "parse_spec",
    "own_spec_keys",
    "DEFAULT",
]

_RULES: dict[str, type[Rule]] = {}
_ALIASES: dict[str, str] = {}
DEFAULT = "rule14"


def register(cls: type[Rule]) -> type[Rule]:
    """Register a rule class under its `kind` (and its `aliases`). Usable as a class decorator."""
    if not (isinstance(cls, type) and issubclass(cls, Rule)) or not cls.kind:
        raise InputError(f"register: expected a subclass of jaxetc.rules.Rule with a kind, got {cls!r}")
    for name in (cls.kind, *cls.aliases):
        owner = _ALIASES.get(name)
        if owner is not None and owner != cls.kind:
            raise InputError(f"register: the kind {name!r} is taken by the rule {owner!r}")
        if name in _RULES and _RULES[name] is not cls and name == cls.kind:
            raise InputError(f"register: a rule of kind {name!r} is registered already")
    _RULES[cls.kind] = cls
    for name in (cls.kind, *cls.aliases):
        _ALIASES[name] = cls.kind
    return cls


register_rule = register  # as jaxetc exports it


def unregister(kind: str) -> None:
    """Remove a rule that was registered (a test's, a session's); jaxetc's own stay."""
    if kind in _BUILTIN:
        raise InputError(f"unregister: {kind!r} is one of jaxetc's own rules")
    cls = _RULES.pop(kind, None)
    if cls is not None:
        for name in (cls.kind, *cls.aliases):
            _ALIASES.pop(name, None)


def is_builtin(kind: str) -> bool:
    """One of jaxetc's own rules (known in every process), not a user's."""
    return _ALIASES.get(kind, kind) in _BUILTIN


def kinds() -> tuple[str, ...]:
    """The registered kinds (canonical names), in registration order."""
    return tuple(_RULES)


def canonical(kind, what: str = "mode") -> str:
    """The canonical kind of `kind` (an alias resolved); an unknown kind is refused in one line."""
    if not isinstance(kind, str) or kind not in _ALIASES:
        raise InputError(f"{what}: expected one of {', '.join(kinds())}, got {kind!r}")
    return _ALIASES[kind]


def rule_class(kind, what: str = "mode") -> type[Rule]:
    return _RULES[canonical(kind, what)]


def rule_for(kind, trigger: dict | None = None, where: str = "trigger", **options) -> Rule:
    """The rule of `kind` with its parameters from a document's `trigger` section, and `options` given on the
    command line or in Python (they take precedence; None means not given)."""
    return rule_class(kind).from_trigger(
        dict(trigger or {}), where, {k: v for k, v in options.items() if v is not None}
    )


def own_spec_keys(cls) -> tuple[str, ...] | None:
    """The command-line parameters a rule class declares itself (`Rule.spec_keys`), None where it declares none: a
    user's subclass of a built-in rule, with parameters of its own, is not held to its base's."""
    return vars(cls).get("spec_keys")


def parse_spec(spec: str, what: str = "--rules") -> tuple[str, dict]:
    """A rule on the command line, `kind[:key=value...]` (e.g. `petc:h=0.01`, `dynamic:lam=0.1:theta=1`) ->
    `(kind, {key: number})`; one-line errors naming `what`. A rule that lists its `spec_keys` refuses others."""
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{what}: expected a rule such as rule14 or petc:h=0.01, got {spec!r}")
    head, *rest = spec.strip().split(":")
    kind = canonical(head.strip(), what)
    keys = own_spec_keys(_RULES[kind])
    params = {}
    for item in rest:
        if "=" not in item:
            raise InputError(f"{what}: expected key=value after {head}:, got {item!r} in {spec!r}")
        k, v = (x.strip() for x in item.split("=", 1))
        if not k.isidentifier() or k in ("kind", "gamma", "eps1", "mu"):
            raise InputError(f"{what}: {k!r} is not a parameter that can be given here ({spec!r})")
        if keys is not None and k not in keys:
            raise InputError(f"{what}: the rule {kind} has no parameter {k!r} (expected {', '.join(keys)})")
        params[k] = checks.finite_number(v, f"{what} {head}:{k}")
    return kind, params


from .decentralized import Decentralized  # noqa: E402
from .dynamic import Dynamic  # noqa: E402
from .periodic import Periodic  # noqa: E402
from .petc import PETC  # noqa: E402
from .quadratic import Quadratic  # noqa: E402
from .rule14 import Rule14  # noqa: E402
from .tabuada import Tabuada  # noqa: E402

_BUILTIN = tuple(register(cls).kind for cls in (Rule14, Periodic, PETC, Decentralized, Quadratic, Dynamic, Tabuada))
