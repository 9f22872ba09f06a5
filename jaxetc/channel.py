"""The network channel between the plant and the controller: lost packets and a constant delay (NumPy only).

A delay `d` (`--delay D`, `delay=d`): a transmission at `t_k` samples `y(t_k)`, `u(t_k)`, and the held values take
them at `t_k + d`; until then they keep the previous ones. So `e` is not reset at `t_k` but jumps at `t_k + d` to
`e = G (x(t_k + d) - x(t_k))` (`G = diag(-Cp, -Cc)`, `-Cp` for a static gain), and `tau` counts from `t_k`. The kernel
applies the update inside the dwell time (`Phi_(T-d) J_d` in place of `Phi_T`), or inside the sampling period of a
sampled rule, so `d` must be below the rule's dwell time `T` or period `h` (`check_delay`); a lost packet (with
`--loss`) updates nothing.

`Loss(p, m)`: each transmission is lost with probability `p`; with `m > 0`, at most `m` consecutive ones are (the
next is delivered). A lost transmission used the channel: it counts as a transmission, the clock `tau` resets (the
dwell time of (14) starts again), but the held values `y_hat`, `u_hat` do not change, so `e` is not reset and the
trigger fires again as soon as the rule allows. On the command line `--loss P[:M]`, in Python `loss=Loss(p, m)` or
`loss="P[:M]"`.

The draws are counter-based: transmission `k` (0, 1, ...) of condition `i` (its index in the run) with seed `s`
is lost when `u(s, i, k) < p`, `u = (splitmix64(key_i ^ k) >> 11) 2^-53`, `key_i = splitmix64(splitmix64(s) ^ i)`
(SplitMix64, Steele, Lea, Flood 2014). A condition's losses are therefore the same whatever the chunk, the device
count or the cluster that runs it, and the same for every rule at a given transmission index (common random
numbers). The host computes `key_i` (`condition_keys`) and hands it to the kernel as four 16-bit parts (exact in
float32 and float64); the kernel forms `u` per transmission.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import checks
from .errors import InputError

__all__ = [
    "Loss",
    "parse_loss",
    "parse_delay",
    "check_delay",
    "splitmix64",
    "condition_key",
    "condition_keys",
    "splitmix64_array",
    "condition_key_array",
    "uniform",
    "lost_mask",
    "KEY_PARTS",
]

KEY_PARTS = 4  # 16-bit parts of a condition's key in the kernel's queue
MAX_LOSS_RUN = 2**31 - 1  # the largest M of `--loss P:M`: the kernel counts a lane's run of losses in an int32
_M64 = (1 << 64) - 1


@dataclasses.dataclass(frozen=True)
class Loss:
    """Packet loss: probability `p` in [0, 1), at most `m` consecutive losses (0: no limit)."""

    p: float
    m: int = 0

    def __post_init__(self):
        p = checks.finite_number(self.p, "loss P")
        if not 0.0 <= p < 1.0:
            raise InputError(f"loss: expected a probability P in [0, 1), got {self.p!r}")
        m = checks.nonneg_int(self.m, "loss M (most consecutive losses)", maximum=MAX_LOSS_RUN)
        object.__setattr__(self, "p", float(p))
        object.__setattr__(self, "m", int(m))

    @property
    def active(self) -> bool:
        return self.p > 0.0

    def to_dict(self) -> dict:
        return {"p": self.p, "m": self.m}

    def __str__(self) -> str:
        return f"{self.p:g}" + (f":{self.m}" if self.m else "")


def parse_loss(spec, what: str = "--loss") -> Loss | None:
    """`P[:M]` (a string), a number, a `Loss`, a dict `{"p", "m"}` or None -> a `Loss` (None: no loss)."""
    if spec is None or isinstance(spec, Loss):
        return spec
    if isinstance(spec, dict):
        return Loss(spec.get("p", 0.0), spec.get("m", 0))
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        if not 0.0 <= spec < 1.0:
            raise InputError(f"{what}: expected a probability P in [0, 1), got {spec!r}")
        return Loss(float(spec))
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{what}: expected P or P:M (a probability in [0, 1), at most M consecutive), got {spec!r}")
    head, *rest = spec.strip().split(":")
    if len(rest) > 1:
        raise InputError(f"{what}: expected P or P:M, got {spec!r}")
    p = checks.finite_number(head, f"{what} P")
    m = checks.nonneg_int(rest[0], f"{what} M", maximum=MAX_LOSS_RUN) if rest else 0
    if not 0.0 <= p < 1.0:
        raise InputError(f"{what}: expected a probability P in [0, 1), got {head!r}")
    return Loss(p, m)


def splitmix64(x: int) -> int:
    """One step of SplitMix64 on a 64-bit integer (Python ints: exact)."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    z = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def condition_key(seed: int, gid: int) -> int:
    """`key_i = splitmix64(splitmix64(seed) ^ i)`, the 64-bit key of condition `gid`."""
    return splitmix64(splitmix64(int(seed) & _M64) ^ int(gid))


def splitmix64_array(x: np.ndarray) -> np.ndarray:
    """`splitmix64` of each element of a uint64 array (NumPy's uint64 arithmetic wraps, as the `& _M64` of the scalar
    version): the host's keys and draws for many conditions at once."""
    x = np.asarray(x, np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def condition_key_array(seed: int, gids) -> np.ndarray:
    """`condition_key(seed, i)` for each condition of `gids`, as a uint64 array."""
    s = np.uint64(splitmix64(int(seed) & _M64))
    return splitmix64_array(s ^ np.asarray(gids, np.int64).astype(np.uint64))


def condition_keys(seed: int, gids) -> np.ndarray:
    """`key_i` of conditions `gids` as (len, KEY_PARTS) 16-bit parts, most significant first (floats)."""
    k = condition_key_array(seed, gids)
    sh = np.array([16 * (KEY_PARTS - 1 - q) for q in range(KEY_PARTS)], np.uint64)
    return ((k[:, None] >> sh[None]) & np.uint64(0xFFFF)).astype(np.float64).reshape(len(k), KEY_PARTS)


def _draw(key: int, k: int) -> float:
    return (splitmix64(key ^ int(k)) >> 11) * 2.0**-53


def uniform(seed: int, gid: int, k: int) -> float:
    """The draw `u(seed, gid, k)` in [0, 1) (the kernel forms the same in uint64)."""
    return _draw(condition_key(seed, gid), k)


def lost_mask(loss: Loss | None, seed: int, gid: int, n: int) -> np.ndarray:
    """Which of the first `n` transmissions of condition `gid` are lost (the kernel's rule, on the host)."""
    out = np.zeros(n, bool)
    if loss is None or not loss.active:
        return out
    key, run = condition_key(seed, gid), 0
    for k in range(n):
        lo = _draw(key, k) < loss.p and (loss.m == 0 or run < loss.m)
        out[k] = lo
        run = run + 1 if lo else 0
    return out


def parse_delay(d, what: str = "--delay") -> float | None:
    """A constant delay in seconds (a number >= 0, or its text); 0 and None: no delay (today's kernel)."""
    if d is None:
        return None
    if isinstance(d, str):
        try:
            d = float(d)
        except ValueError:
            raise InputError(f"{what}: expected a delay in seconds (a number >= 0), got {d!r}") from None
    v = checks.nonneg_number(d, what)
    return None if v == 0.0 else float(v)


def check_delay(d: float, kind: str, uses_dwell: bool, sampled: bool, T: float, what: str = "--delay") -> None:
    """A delay the kernel supports: below the dwell time `T` of a rule that has one, or below the sampling period
    `T = h` of a sampled rule (the update comes before the next transmission can). Refused in one line otherwise."""
    if not (sampled or uses_dwell):
        raise InputError(
            f"{what}: a delay needs a rule with a dwell time T > d (rule14, dynamic, or one with a T) or a sampled "
            f"rule with a period h > d; the rule {kind} has neither"
        )
    if not d < T:
        what_T = "sampling period h" if sampled else "dwell time T"
        raise InputError(
            f"{what}: d = {float(d)!r} s is not below the {what_T} = {float(T)!r} s (the held values must be updated "
            "before the next transmission can come)"
        )
