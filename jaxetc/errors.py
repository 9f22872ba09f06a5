"""Exceptions of jaxetc.

Each subclasses a builtin so that callers can catch either (`except ValueError`).
Messages are one line, name the argument and say what was expected.
"""


class JaxetcError(Exception):
    """Base class of every error jaxetc raises on purpose."""


class InputError(JaxetcError, ValueError):
    """An argument has the wrong type, shape or value."""


class NotStabilizableError(InputError):
    """The plant fails the PBH test for stabilisability or detectability."""


class InfeasibleError(JaxetcError, RuntimeError):
    """The LMIs have no (certifiable) solution."""


class SolverError(JaxetcError, RuntimeError):
    """The SDP solver failed in a way retries could not mend."""


class CertificationError(JaxetcError, RuntimeError):
    """A design could not be certified in float64 (see its message for the margin)."""
