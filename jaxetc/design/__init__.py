"""The design front end (cvxpy + Clarabel; no JAX of its own, though cvxpy imports it).

- `lmi`: the LMIs of Theorem 1, (9), (10), Claim 1's (17), the emulation condition (8), the
  controller reconstruction (11).
- `certificate`: the float64 certificate of a design (NumPy only: importing it does not import cvxpy).
- `trigger`: the working frame, the certified trigger of a fixed controller (back-off), polishing.
- `codesign`: problems (19) and (21); `timescale`: the time scale of the LMIs; `emulation`: (8) for a
  given controller; `baselines`: controllers designed without the network in mind; `guarantee`: what a
  design's guarantee for a rule rests on; `relative`: the certificate of a relative state-feedback rule.

The names below are imported lazily, so that `jaxetc.design.certificate` stays free of cvxpy.
"""

_LAZY = {
    "Certificate": ".certificate",
    "check_certificate": ".certificate",
    "codesign": ".codesign",
    "Designer": ".codesign",
    "emulate": ".emulation",
    "certify": ".trigger",
    "polish": ".trigger",
}


def __getattr__(name):
    if name in _LAZY:
        from ..imports import import_whole  # an interrupted import leaves nothing half-imported

        return getattr(import_whole(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'jaxetc.design' has no attribute {name!r}")
