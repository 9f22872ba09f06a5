"""Deprecated: `jaxetc._tune` moved to `jaxetc.studies.tune` (use `jaxetc.tune`)."""

import warnings

from .studies.tune import *  # noqa: F401,F403
from .studies.tune import TuneResult, parse_grid, tune  # noqa: F401

warnings.warn("jaxetc._tune is deprecated; use jaxetc.tune or jaxetc.studies.tune", DeprecationWarning, stacklevel=2)
