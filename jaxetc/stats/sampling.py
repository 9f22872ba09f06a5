"""Initial conditions: uniform in the ball of radius `r` in `(x, e)` space, `tau(0) = 0` (Table I's protocol)."""

from __future__ import annotations

import numpy as np

from .. import checks

__all__ = ["sample_ball", "BLOCK", "normalise"]

BLOCK = 65536  # points are drawn in blocks of this size, block b from the seed (seed, b)


def sample_ball(samples: int, dim: int, radius: float, seed: int = 0, start: int = 0) -> np.ndarray:
    """`samples` points uniform in the ball of `radius` in R^dim, reproducible for a seed.

    Point `i` depends only on `(seed, i)`: chunked runs and any chunk size give the same points."""
    samples = checks.positive_int(samples, "samples")
    radius = checks.positive_number(radius, "radius")
    seed = checks.seed(seed)
    start = checks.nonneg_int(start, "start")
    out = np.empty((samples, dim))
    i = start
    end = start + samples
    while i < end:
        b = i // BLOCK
        rng = np.random.default_rng([int(seed), int(b)])
        g = rng.standard_normal((BLOCK, dim))
        u = rng.random(BLOCK)
        lo = i - b * BLOCK
        hi = min(BLOCK, end - b * BLOCK)
        gg = g[lo:hi]
        r = radius * u[lo:hi] ** (1.0 / dim)
        out[i - start : i - start + (hi - lo)] = gg / np.linalg.norm(gg, axis=1, keepdims=True) * r[:, None]
        i += hi - lo
    return out


def normalise(z: np.ndarray):
    """`(z 2^-k, 4^k)` row by row with `k` the power of two that brings the largest entry into [0.5, 1):
    an exact scaling (so any initial size gives the same event times, bit for bit, up to the rounding of
    the size itself) that no finite size overflows; `4^k` may be inf (then the cost is reported as inf).
    Rows of zeros are left as they are (factor 1)."""
    z = np.asarray(z, float)
    m = np.max(np.abs(z), axis=1)
    _, k = np.frexp(np.where(m > 0, m, 1.0))
    zn = np.ldexp(z, -k[:, None])
    with np.errstate(over="ignore"):
        norm2 = np.ldexp(1.0, 2 * k.astype(np.int64)) if k.size else np.zeros(0)
    return zn, np.asarray(norm2, float)
