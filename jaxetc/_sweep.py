"""Deprecated: `jaxetc._sweep` moved to `jaxetc.studies.sweep` (use `jaxetc.sweep`)."""

import warnings

from .studies.sweep import *  # noqa: F401,F403
from .studies.sweep import COLUMNS, parse_weights, read_rows, sweep  # noqa: F401

warnings.warn("jaxetc._sweep is deprecated; use jaxetc.sweep or jaxetc.studies.sweep", DeprecationWarning, stacklevel=2)
