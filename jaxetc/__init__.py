"""jaxetc: certified co-design and fast Monte Carlo evaluation of output-feedback event-triggered
controllers, after Abdelrahim, Postoyan, Daafouz and Nesic, "Co-design of output feedback laws and
event-triggering conditions for linear systems", IEEE CDC 2014.

The design front end (cvxpy + Clarabel) and the JAX simulator are imported lazily: importing
`jaxetc` or its simulator never imports cvxpy, and importing the design part never imports JAX.
"""

from ._certify import Certificate as Certificate
from ._certify import check_certificate as check_certificate
from ._document import Design as Design
from ._document import load_controller as load_controller
from ._document import load_design as load_design
from ._document import load_plant as load_plant
from ._errors import CertificationError as CertificationError
from ._errors import InfeasibleError as InfeasibleError
from ._errors import InputError as InputError
from ._errors import JaxetcError as JaxetcError
from ._errors import NotStabilizableError as NotStabilizableError
from ._errors import SolverError as SolverError
from ._examples import donkers2012 as donkers2012
from ._examples import paper_design as paper_design
from ._model import ClosedLoop as ClosedLoop
from ._model import Controller as Controller
from ._model import Plant as Plant
from ._model import closed_loop as closed_loop
from ._model import dwell_time as dwell_time
from ._model import masp as masp

__version__ = "0.1.0"

_LAZY = {
    # design front end (cvxpy)
    "codesign": "._design",
    "emulate": "._design",
    "polish": "._design",
    "certify": "._design",
    "Designer": "._design",
    # simulator and statistics (JAX)
    "simulate": "._sim",
    "HybridSystem": "._sim",
    "monte_carlo": "._montecarlo",
    "MonteCarloResult": "._montecarlo",
    "sample_ball": "._montecarlo",
    # studies
    "tune": "._tune",
    "sweep": "._sweep",
    "reproduce": "._reproduce",
    "bench": "._bench",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(_LAZY[name], __name__)
        return getattr(mod, name)
    raise AttributeError(f"module 'jaxetc' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
