"""The `jaxetc` command line. Every error is one line on stderr and a non-zero exit."""

from __future__ import annotations

import argparse
import math
import os
import sys

from ._errors import InputError, JaxetcError

EXIT_ERROR = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise InputError(f"{self.prog}: {message}")


def _floats(text: str, what: str, n: int | None = None) -> list[float]:
    try:
        vals = [float(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected finite numbers, got {text!r}")
    return vals


def _time_scale(text: str):
    if text == "auto":
        return "auto"
    try:
        s = float(text)
    except ValueError:
        raise InputError(f"--time-scale: expected a positive number or 'auto', got {text!r}") from None
    if not (math.isfinite(s) and s > 0):
        raise InputError(f"--time-scale: expected a positive number or 'auto', got {text!r}")
    return s


def _emit_design(design, args):
    if args.out:
        design.save(args.out, overwrite=args.force)
    if args.json:
        print(design.to_json())
    else:
        print(design.summary())
        if args.out:
            print(f"  written to {args.out}")


def _check_out_file(args):
    if getattr(args, "out", None) and os.path.exists(args.out) and not args.force:
        raise InputError(f"--out: {args.out} exists already; pass --force to overwrite it")


def cmd_design(args):
    from ._design import codesign
    from ._document import load_plant

    _check_out_file(args)
    plant = load_plant(args.plant)
    weights = _floats(args.weights, "--weights")
    if len(weights) not in (3, 4):
        raise InputError(f"--weights: expected 3 or 4 comma-separated numbers l1,l2,l3[,l4], got {len(weights)}")
    design = codesign(
        plant, weights, time_scale=_time_scale(args.time_scale), polish=args.polish, t_safety=args.t_safety,
        allow_uncertified=args.allow_uncertified,
    )
    _emit_design(design, args)
    return 0


def cmd_emulate(args):
    from ._design import emulate
    from ._document import load_controller, load_plant

    _check_out_file(args)
    plant = load_plant(args.plant)
    controller = load_controller(args.controller, plant)
    weights = _floats(args.weights, "--weights", 2)
    if args.time_scale == "auto":
        raise InputError("--time-scale: emulate takes a positive number (the automatic search is for co-design)")
    design = emulate(
        plant, controller, weights=weights, eps1=args.eps1, time_scale=_time_scale(args.time_scale),
        t_safety=args.t_safety, allow_uncertified=args.allow_uncertified,
    )
    _emit_design(design, args)
    return 0


def _add_design_parsers(sub):
    p = sub.add_parser("design", help="co-design a controller and its trigger (Theorem 1, problems (19)/(21))")
    p.add_argument("plant", metavar="PLANT", help="plant JSON {A,B,C} or an example name (donkers2012)")
    p.add_argument("--weights", default="1,1,1,0", help="l1,l2,l3[,l4] on mu, alpha, beta, eps (default 1,1,1,0: problem (19))")
    p.add_argument("--time-scale", default="1", help="solve the LMIs at time scale S (default 1) or 'auto'")
    p.add_argument("--polish", action="store_true", help="re-solve (8) for the smallest mu at the same eps1")
    p.add_argument("--t-safety", type=float, default=1e-3, help="T = (1 - t_safety) MASP (default 1e-3)")
    p.add_argument("--allow-uncertified", action="store_true", help="return a design that fails its certificate, marked so")
    p.add_argument("--out", help="write the design document (JSON) to this file")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--json", action="store_true", help="print the design document as JSON")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("emulate", help="emulation design: the trigger of (8) for a given controller")
    p.add_argument("plant", metavar="PLANT")
    p.add_argument("--controller", required=True, help="JSON {A,B,C} or a design document (its controller is used)")
    p.add_argument("--weights", default="1,1", help="w_mu,w_eps of min w_mu mu + w_eps eps (default 1,1)")
    p.add_argument("--eps1", type=float, default=None, help="fix eps1 and minimise mu")
    p.add_argument("--time-scale", default="1", help="solve (8) at time scale S (default 1)")
    p.add_argument("--t-safety", type=float, default=1e-3)
    p.add_argument("--allow-uncertified", action="store_true")
    p.add_argument("--out")
    p.add_argument("--force", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_emulate)


def build_parser():
    parser = _Parser(prog="jaxetc", description=__doc__)
    parser.add_argument("--version", action="version", version="jaxetc 0.1.0")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_design_parsers(sub)
    try:
        from . import _cli_sim

        _cli_sim.add_parsers(sub)
    except ImportError:  # pragma: no cover
        pass
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_ERROR
        return int(args.func(args) or 0)
    except JaxetcError as exc:
        print(f"jaxetc: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except (ValueError, OSError) as exc:
        print(f"jaxetc: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("jaxetc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
