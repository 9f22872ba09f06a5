"""Deferred imports that leave nothing half-imported.

An import interrupted part way (Ctrl-C while cvxpy loads: a Jupyter "interrupt kernel") leaves the modules it had
started in `sys.modules`, half initialised, and every later import finds them so (`module 'cvxpy' has no
attribute 'promote'` for every later `codesign` of the process). `import_whole` removes every module the
interrupted import added, so the next attempt starts afresh. jaxetc's lazy names (`jaxetc.codesign`,
`jaxetc.monte_carlo`, ...) are imported through it.
"""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

__all__ = ["import_whole"]


def import_whole(name: str, package: str | None = None) -> ModuleType:
    """`importlib.import_module(name, package)`, or, where it is interrupted or fails, none of what it began."""
    before = set(sys.modules)
    try:
        return importlib.import_module(name) if package is None else importlib.import_module(name, package)
    except BaseException:
        for k in set(sys.modules) - before:
            sys.modules.pop(k, None)
        raise
