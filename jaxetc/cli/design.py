"""`jaxetc design` (Theorem 1, problems (19)/(21)) and `jaxetc emulate` (condition (8) for a given controller)."""

from __future__ import annotations

import argparse

from .. import checks
from ..errors import InputError
from ..outputs import check_output_file
from . import args as A


def _emit(design, a, out):
    if out is not None:
        design.save(out, overwrite=a.force)
    if a.json:
        print(design.to_json())
    else:
        print(design.summary())
        if out is not None:
            print(f"  written to {out}")


def cmd_design(a):
    from ..document import load_plant
    from . import DESIGN_LIBS, shielded_import

    out = check_output_file(a.out, a.force) if a.out is not None else None
    plant = load_plant(a.plant)
    weights = checks.weights(a.weights, what="--weights")
    shielded_import(*DESIGN_LIBS)
    from ..design.codesign import codesign

    design = codesign(
        plant,
        weights,
        time_scale=a.time_scale,
        polish=a.polish,
        t_safety=a.t_safety,
        allow_uncertified=a.allow_uncertified,
    )
    _emit(design, a, out)
    return 0


def cmd_emulate(a):
    from ..document import load_controller, load_plant
    from . import DESIGN_LIBS, shielded_import

    out = check_output_file(a.out, a.force) if a.out is not None else None
    plant = load_plant(a.plant)
    if a.emulation_weights is not None and a.eps1 is not None:
        raise InputError(
            "--emulation-weights: not with --eps1 (a fixed eps1 minimises mu alone; the weights are for "
            "min w_mu mu + w_eps eps); give one of them"
        )
    controller = load_controller(a.controller, plant)
    w = checks.weights(
        a.emulation_weights if a.emulation_weights is not None else "1,1", n=2, what="--emulation-weights"
    )
    shielded_import(*DESIGN_LIBS)
    from ..design.emulation import emulate

    design = emulate(
        plant,
        controller,
        weights=w,
        eps1=a.eps1,
        time_scale=a.time_scale,
        t_safety=a.t_safety,
        allow_uncertified=a.allow_uncertified,
    )
    _emit(design, a, out)
    return 0


def _common(p):
    p.add_argument("--t-safety", type=A.fraction, default=1e-3, help="T = (1 - t_safety) MASP of (15) (default 1e-3)")
    p.add_argument(
        "--allow-uncertified", action="store_true", help="return a design that fails its certificate, marked so"
    )
    A.add_output_file(p, "the design document (JSON)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--json", action="store_true", help="print the design document as JSON")


def add_parsers(sub):
    p = sub.add_parser("design", help="co-design a controller and its trigger (Theorem 1, problems (19)/(21))")
    p.add_argument(
        "plant",
        metavar="PLANT",
        help="plant JSON {A, B, C} (D = 0, continuous time), a design document, or donkers2012",
    )
    p.add_argument(
        "--weights",
        default="1,1,1,0",
        help="LMI weights l1,l2,l3[,l4] on mu, alpha, beta, eps (default 1,1,1,0: problem (19); four: (21))",
    )
    p.add_argument(
        "--time-scale",
        type=A.time_scale,
        default=1.0,
        help="solve the LMIs at this time scale relative to the plant's own (10^round(log10(1/rho(A)))), "
        "or 'auto' to search 1e-2..1e1 (default 1)",
    )
    p.add_argument("--polish", action="store_true", help="re-solve (8) for the smallest mu at the same eps1")
    _common(p)
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("emulate", help="emulation design: the trigger of (8) for a given controller")
    p.add_argument("plant", metavar="PLANT", help="plant JSON {A, B, C}, a design document, or donkers2012")
    p.add_argument("--controller", required=True, help="JSON {A, B, C} or a design document (its controller is used)")
    p.add_argument(
        "--emulation-weights",
        default=None,
        help="w_mu,w_eps of min w_mu mu + w_eps eps over (8), eps = 1/eps1 (default 1,1; not with --eps1)",
    )
    p.add_argument(
        "--weights", dest="emulation_weights", action=A.deprecated, new="--emulation-weights", help=argparse.SUPPRESS
    )
    p.add_argument(
        "--eps1", type=A.positive_number, default=None, help="fix eps1 of (14) and minimise mu (instead of the weights)"
    )
    p.add_argument(
        "--time-scale",
        type=A.time_scale_number,
        default=1.0,
        help="solve (8) at this time scale relative to the plant's own (default 1)",
    )
    _common(p)
    p.set_defaults(func=cmd_emulate)
