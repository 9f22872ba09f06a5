"""Argument types and shared option groups of the command line, built on `jaxetc.checks`.

Every `type=` here is a thin wrapper around a check of the library, so that an option is validated the same
way the API validates the argument it feeds; argparse turns the InputError into one line (see
`cli._Parser`). One meaning per flag name across commands.
"""

from __future__ import annotations

import argparse
import math
import sys

from .. import checks, rules
from ..errors import InputError

__all__ = ["typed", "add_sim_options", "add_cost_options", "add_output_file", "add_cluster_option", "deprecated"]


class _Typed:
    """An argparse `type=` that runs a check and keeps its one-line message."""

    def __init__(self, fn, name, **kw):
        self.fn, self.kw = fn, kw
        self.__name__ = name  # argparse names the type in its messages

    def __call__(self, text):
        try:
            return self.fn(text, **self.kw)
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None


def mode(value: str) -> str:
    """A registered rule's kind (an alias resolved), with its parameters where it has them
    (`dynamic:lam=0.1:theta=1`), checked when the command line is parsed."""
    try:
        kind, params = rules.parse_spec(value, "--mode")
        cls = rules.rule_class(kind)
        if rules.own_spec_keys(cls) is not None:  # the values given are checked now (the others come from the document)
            import dataclasses

            base = {  # a document's values: a pair as a JSON list
                f.name: list(f.default) if isinstance(f.default, tuple) else f.default
                for f in dataclasses.fields(cls)
                if f.default is not dataclasses.MISSING
            }
            try:
                cls.from_trigger({**base, **params}, f"{kind}:", {})
            except InputError as exc:  # "dynamic:lam: expected ...", kept whole after argparse's "--mode: "
                raise argparse.ArgumentTypeError(str(exc)) from None
        return kind + "".join(f":{k}={v!r}" for k, v in params.items())
    except InputError as exc:  # argparse says "argument --mode: " before it
        msg = str(exc)
        for head in ("--mode: ", "--mode "):
            if msg.startswith(head):
                msg = msg[len(head) :]
                break
        raise argparse.ArgumentTypeError(msg) from None


def _channel(parse_name: str, flag: str, value: str):
    """`value` parsed by `jaxetc.channel.<parse_name>` when the command line is parsed; its one-line error without
    the flag's name (argparse says "argument FLAG: " before it)."""
    from .. import channel

    try:
        return getattr(channel, parse_name)(value)
    except InputError as exc:
        raise argparse.ArgumentTypeError(_without_flag(str(exc), flag)) from None


def _without_flag(msg: str, flag: str) -> str:
    """A parser's one-line error without the flag's name at its head (argparse writes "argument FLAG: " before it)."""
    for head in (flag + ": ", flag + " "):
        if msg.startswith(head):
            return msg[len(head) :]
    return msg


def loss(value: str):
    """`--loss P[:M]` (jaxetc.channel), checked when the command line is parsed."""
    return _channel("parse_loss", "--loss", value)


def is_finite(v) -> bool:
    """A figure that has a value to print (not None, NaN or infinite)."""
    return isinstance(v, (int, float)) and math.isfinite(v)


def delay(value: str):
    """`--delay D` (seconds, jaxetc.channel), checked when the command line is parsed."""
    return _channel("parse_delay", "--delay", value)


def add_channel_options(p, loss_help: str, delay_help: str, environment: bool = False, bursts: bool = False) -> None:
    """`--loss P[:M]` and `--delay D` (jaxetc/channel.py), with what each means for the command; with `environment`,
    `--disturbance SPEC` and `--noise SPEC` (jaxetc/environment.py); with `bursts`, `--burst-below S`."""
    p.add_argument("--loss", type=loss, default=None, metavar="P[:M]", help=loss_help)
    p.add_argument("--delay", type=delay, default=None, metavar="D", help=delay_help)
    if environment:
        p.add_argument(
            "--disturbance",
            type=_signal("--disturbance"),
            default=None,
            metavar="SPEC",
            help="a disturbance w on the plant, xp' = A xp + B u + E w (E from the plant, else B): "
            "gauss:std=S:hold=H[:lowpass=F], uniform:..., sine:amp=A:freq=F[:phase=P], step:amp=A[:at=T0], "
            "pulse:amp=A:at=T0:width=W, terms joined by + (jaxetc/environment.py; default the design's environment)",
        )
        p.add_argument(
            "--noise",
            type=_signal("--noise"),
            default=None,
            metavar="SPEC",
            help="measurement noise v on the plant's output, seen by the trigger and the transmitted value "
            "(the same models as --disturbance, independent draws)",
        )
    if bursts:
        p.add_argument(
            "--burst-below",
            type=typed(checks.positive_number, "seconds", what="value", unit=" (seconds)"),
            default=None,
            metavar="S",
            help="under --disturbance or --noise, the figure bursts counts the inter-transmission times below S "
            "seconds (default 0.001)",
        )


def _signal(flag: str):
    """A signal spec (jaxetc.environment.parse_signal), checked when the command line is parsed."""

    def parse(value: str):
        from ..environment import parse_signal

        try:
            return parse_signal(value, flag)
        except InputError as exc:
            raise argparse.ArgumentTypeError(_without_flag(str(exc), flag)) from None

    parse.__name__ = "signal"
    return parse


def typed(fn, name, **kw):
    return _Typed(fn, name, **kw)


positive_number = typed(checks.positive_number, "number", what="value")
nonneg_number = typed(checks.nonneg_number, "number", what="value")
finite_number = typed(checks.finite_number, "number", what="value")
positive_int = typed(checks.positive_int, "integer", what="value")
cluster_address = typed(checks.cluster_address, "ADDRESS")
nonneg_int = typed(checks.nonneg_int, "integer", what="value")
seed = typed(checks.seed, "seed", what="value")
fraction = typed(checks.fraction, "fraction", what="value")
pair = typed(checks.pair, "numbers", what="value")
time_scale = typed(checks.time_scale, "time scale", what="value")
time_scale_number = typed(checks.time_scale, "time scale", what="value", allow_auto=False)


def _bounded(maximum):
    return typed(checks.positive_int, "integer", what="value", maximum=maximum)


def _bounded0(maximum):
    return typed(checks.nonneg_int, "integer", what="value", maximum=maximum)


class deprecated(argparse.Action):
    """An old spelling of an option: accepted with a note on stderr, stored under the new one."""

    def __init__(self, option_strings, dest, new=None, **kw):
        self.new = new
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        sys.stderr.write(f"jaxetc: note: {option_string} is deprecated, use {self.new}\n")
        setattr(namespace, self.dest, values)


def add_sim_options(p, samples: bool = False):
    """The simulator's options (simulate, evaluate)."""
    p.add_argument(
        "design",
        metavar="DESIGN",
        help="design document (JSON) or a shipped design: paper-19, paper-21a, paper-21b (the paper's printed rows)",
    )
    p.add_argument("--horizon", type=positive_number, default=20.0, help="simulated time in seconds (default 20)")
    p.add_argument(
        "--mode",
        type=mode,
        default=None,
        metavar="RULE",
        help=f"triggering rule: {', '.join(rules.kinds())}, with its parameters as KIND:KEY=VALUE... "
        "(dynamic:lam=0.1:theta=1) (default: the design's trigger.kind, else rule14, the paper's rule (14); "
        "'continuous' is accepted as its former name)",
    )
    p.add_argument(
        "--h",
        type=positive_number,
        default=None,
        help="seconds: the step (rule14, decentralized) or the sampling period (periodic, petc); default from the design",
    )
    p.add_argument(
        "--dh-sigma",
        type=pair,
        default=None,
        help="decentralized (Donkers & Heemels): sigma_y[,sigma_u], relative thresholds (default 1e-3)",
    )
    p.add_argument(
        "--dh-eps", type=pair, default=None, help="decentralized: eps_y[,eps_u], absolute thresholds (default 1e-3)"
    )
    p.add_argument("--sigma", dest="dh_sigma", type=pair, action=deprecated, new="--dh-sigma", help=argparse.SUPPRESS)
    p.add_argument("--eps", dest="dh_eps", type=pair, action=deprecated, new="--dh-eps", help=argparse.SUPPRESS)
    add_channel_options(
        p,
        "lost packets: each transmission lost with probability P in [0, 1), at most M in a row (M = 0 or none: no limit; default no loss); "
        "a lost one resets the clock but not the held values (jaxetc/channel.py)",
        "a constant delay in seconds between a transmission and the update of the held values, below the "
        "rule's dwell time T or sampling period h (default none; jaxetc/channel.py)",
        environment=True,
        bursts=True,
    )
    p.add_argument(
        "--dtype", choices=("float64", "float32"), default="float64", help="arithmetic of the kernel (default float64)"
    )
    p.add_argument(
        "--max-steps",
        type=_bounded(checks.MAX_STEPS),
        default=None,
        help="iterations per condition before it is stopped with a status (default from the horizon)",
    )
    p.add_argument(
        "--allow-uncertified",
        action="store_true",
        help="simulate a design whose guarantee does not hold (A1 not Hurwitz, T >= MASP, a failing certificate)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")


def add_cost_options(p):
    p.add_argument(
        "--cost-q",
        type=nonneg_number,
        default=None,
        help="weight q of the cost int xp' (q I) xp + uhat' (r I) uhat dt (default 1, or the design's cost.Q)",
    )
    p.add_argument(
        "--cost-r",
        type=nonneg_number,
        default=None,
        help="weight r of the held input in the cost (default 0, or the design's cost.R)",
    )


def add_cluster_option(p):
    p.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        type=cluster_address,
        help="run on a Dask cluster: tcp://host:8786 (a running scheduler) or local:N (N worker processes "
        "started here); needs jaxetc[cluster]",
    )


def add_output_file(p, what="the result", name="--out"):
    p.add_argument(
        name, default=None, metavar="FILE", help=f"write {what} to FILE (refused if it exists, unless --force)"
    )


max_events = _bounded(checks.MAX_FIRST_EVENTS)
first_events = _bounded0(checks.MAX_FIRST_EVENTS)
samples = _bounded(checks.MAX_SAMPLES)
lanes = _bounded(1 << 20)
chunk_size = _bounded(1 << 26)
workers = _bounded(1024)
trials = _bounded(100_000)
