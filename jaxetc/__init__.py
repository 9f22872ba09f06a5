"""jaxetc: certified co-design and fast Monte Carlo evaluation of output-feedback event-triggered
controllers, after Abdelrahim, Postoyan, Daafouz and Nesic, "Co-design of output feedback laws and
event-triggering conditions for linear systems", IEEE CDC 2014.

The pipeline, one subpackage a stage (README, "Architecture"), each importing only the layers below it
(the import-linter contract in pyproject.toml):
plant -> `design` (LMIs, certificate, guarantee) -> `sim` (hybrid system, lanes, accumulators) -> `stats`
(Monte Carlo driver, result, one trajectory) -> `studies` (tune, sweep, compare, optimize, reproduce, bench) ->
`cli`, over `document`, `examples`, `rules`, `environment`, `channel`, `model`, `plots` and the leaf modules:
`checks`, `executors`, `imports`, `outputs`, `progress`, `status`, `summaries`, `errors`.

Everything is imported lazily: importing `jaxetc` imports neither cvxpy nor JAX, the simulator never
imports cvxpy and the design front end imports no JAX of its own (cvxpy imports it).
"""

from .environment import Disturbance as Disturbance
from .environment import Noise as Noise
from .errors import CertificationError as CertificationError
from .errors import InfeasibleError as InfeasibleError
from .errors import InputError as InputError
from .errors import JaxetcError as JaxetcError
from .errors import NotStabilizableError as NotStabilizableError
from .errors import SolverError as SolverError
from .model import ClosedLoop as ClosedLoop
from .model import Controller as Controller
from .model import Plant as Plant
from .model import StaticGain as StaticGain
from .model import closed_loop as closed_loop
from .model import dwell_time as dwell_time
from .model import masp as masp


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("jaxetc")
    except Exception:  # running from a source tree that is not installed
        return "0+unknown"


__version__ = _version()

_LAZY = {
    # documents and examples (NumPy)
    "Design": ".document",
    "load_design": ".document",
    "load_plant": ".document",
    "load_controller": ".document",
    "donkers2012": ".examples",
    "paper_design": ".examples",
    # design front end (cvxpy)
    "Certificate": ".design.certificate",
    "check_certificate": ".design.certificate",
    "codesign": ".design.codesign",
    "polish": ".design.trigger",
    "certify": ".design.trigger",
    "Designer": ".design.codesign",
    "emulate": ".design.emulation",
    "guarantee": ".design.guarantee",
    # simulator (JAX)
    "simulate": ".stats.simulate",
    "SimulationResult": ".stats.simulate",
    "HybridSystem": ".sim.system",
    # statistics
    "monte_carlo": ".stats.driver",
    "MonteCarloResult": ".stats.result",
    "sample_ball": ".stats.sampling",
    # studies
    "tune": ".studies.tune",
    "sweep": ".studies.sweep",
    "optimize": ".studies.optimize",
    "reproduce": ".studies.reproduce",
    "bench": ".studies.bench",
    "compare": ".studies.compare",
    # the base classes a user extends, and their registries
    "Rule": ".rules",
    "register_rule": ".rules",
    "Figure": ".stats.figures",
    "register_figure": ".stats.figures",
    "Executor": ".executors",
    "Status": ".status",
}

__all__ = [
    "__version__",
    "CertificationError",
    "InfeasibleError",
    "InputError",
    "JaxetcError",
    "NotStabilizableError",
    "SolverError",
    "ClosedLoop",
    "Controller",
    "Plant",
    "StaticGain",
    "Disturbance",
    "Noise",
    "closed_loop",
    "dwell_time",
    "masp",
    *_LAZY,
]


def __getattr__(name):
    if name in _LAZY:
        from .imports import import_whole  # an interrupted import leaves nothing half-imported

        return getattr(import_whole(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'jaxetc' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
