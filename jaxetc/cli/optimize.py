"""`jaxetc optimize`: a design search with the simulator in the loop (Optuna)."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("optimize", help="search weights, time scale and trigger for a measured objective (Optuna)")
    p.add_argument("plant", metavar="PLANT")
    p.set_defaults(func=lambda a: 0)
