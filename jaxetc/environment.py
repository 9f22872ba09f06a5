"""What the loop meets besides the paper's nominal model: a disturbance `w` and measurement noise `v` (NumPy only).

- **A disturbance** enters the plant, `xp' = A xp + B u + E w` (`Plant(..., E=...)`, `"E"` in the plant document;
  without `E` it enters at the plant's input, `E = B`).
- **Measurement noise** is added to the plant's output: the trigger and the transmitted value both see `y + v`,
  so the error the trigger reads is `e_y = y_hat - (y + v)` and a transmission sets `y_hat = y + v`.

Each is a `Signal`: a sum of terms, each term applied to every component of `w` (or `v`) independently:
- `gauss:std=S:hold=H[:lowpass=F]`, `uniform:std=S:hold=H[:lowpass=F]`: a random value held on the grid `j H`
  (Gaussian, or uniform on `[-sqrt(3) S, sqrt(3) S]`, standard deviation `S` either way), optionally through a
  first-order low-pass filter of cut-off `F` Hz (`q' = 2 pi F (g - q)`, `q(0) = 0`: band-limited noise);
- `sine:amp=A:freq=F[:phase=P]`: `A sin(2 pi F t + P)` (F in Hz, P in radians), from an oscillator's state;
- `step:amp=A[:at=T0]`: `A` from `T0` on; `pulse:amp=A:at=T0:width=W`: `A` on `[T0, T0 + W)`.
Terms are joined with `+` (`sine:amp=1:freq=2+gauss:std=0.01:hold=0.01`); at most one term per signal is held
(gauss, uniform, step or pulse), any number are sines.

Exactness: every term is a linear state with its own flow (held values do not move, an oscillator rotates, a filter
relaxes), so the loop's flow stays linear in the state augmented with these (`augment`) and the simulator keeps its
exact flow and event localisation; a held value changes only at its boundaries, which end the simulator's pieces.

Draws are counter-based (the keys of `jaxetc.channel`): the value of component `i` in hold interval `j` of
condition `gid` is a function of `(seed, gid, stream, j, i)` only (`stream` 1 for `w`, 2 for `v`), the same
whatever the chunk, device count or cluster, and the same for every rule (common random numbers). Gaussian values
come from two uniforms by Box and Muller, `sqrt(-2 ln(1 - u1)) cos(2 pi u2)` (the cosine from `cos_2pi`, the same
formula on the host and in the kernel).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import channel
from .errors import InputError

__all__ = [
    "Term",
    "Signal",
    "Disturbance",
    "Noise",
    "Environment",
    "parse_signal",
    "parse_environment",
    "Augmented",
    "augment",
    "stream_key",
    "stream_keys_array",
    "held_value",
    "held_values_array",
    "cos_2pi",
    "STREAM_W",
    "STREAM_V",
    "HELD_KINDS",
]

HELD_KINDS = ("gauss", "uniform", "step", "pulse")
KINDS = HELD_KINDS + ("sine",)
_PARAMS = {
    "gauss": ({"std", "hold"}, {"lowpass"}),
    "uniform": ({"std", "hold"}, {"lowpass"}),
    "sine": ({"amp", "freq"}, {"phase"}),
    "step": ({"amp"}, {"at"}),
    "pulse": ({"amp", "at", "width"}, set()),
}
STREAM_W, STREAM_V = 1, 2
_M64 = (1 << 64) - 1
_STREAM_MUL = 0xD1B54A32D192ED03  # odd: distinct streams give distinct keys


@dataclasses.dataclass(frozen=True)
class Term:
    """One term of a signal: its kind and its parameters (floats)."""

    kind: str
    params: tuple  # sorted (name, value) pairs

    def get(self, k: str, default: float = 0.0) -> float:
        return dict(self.params).get(k, default)

    @property
    def held(self) -> bool:
        return self.kind in HELD_KINDS

    @property
    def random(self) -> bool:
        return self.kind in ("gauss", "uniform")

    @property
    def n_states(self) -> int:
        """States of the term per component: a held value (and its filter), an oscillator's two."""
        if self.kind == "sine":
            return 2
        return 2 if self.get("lowpass") > 0 else 1

    def __str__(self) -> str:
        return ":".join([self.kind] + [f"{k}={v:g}" for k, v in self.params])


@dataclasses.dataclass(frozen=True)
class Signal:
    """A sum of terms (`Term`), for a disturbance or a noise; its text is `parse_signal`'s syntax."""

    terms: tuple

    @property
    def held(self) -> Term | None:
        """The signal's held term (at most one), or None."""
        return next((t for t in self.terms if t.held), None)

    @property
    def zero(self) -> bool:
        """Identically zero (every amplitude and standard deviation 0): the nominal loop."""
        return all((t.get("std") if t.random else t.get("amp")) == 0.0 for t in self.terms)

    def n_states(self) -> int:
        return sum(t.n_states for t in self.terms)

    def __str__(self) -> str:
        return "+".join(str(t) for t in self.terms)

    def to_spec(self) -> str:
        return str(self)


class Disturbance(Signal):
    """A disturbance `w` on the plant (`xp' = A xp + B u + E w`): `Disturbance("gauss:std=0.1:hold=0.01")`."""

    def __init__(self, spec):
        object.__setattr__(self, "terms", parse_signal(spec, "disturbance").terms)


class Noise(Signal):
    """Measurement noise `v` on the plant's output (the trigger and the transmitted value see `y + v`)."""

    def __init__(self, spec):
        object.__setattr__(self, "terms", parse_signal(spec, "noise").terms)


BURST_BELOW = 1e-3  # s: the default threshold of the figure `bursts` (inter-transmission times below it)
MAX_LEVEL = 1e100  # the largest standard deviation or amplitude of a term (squares stay within float64)
MAX_SIGNAL_RATE = 1e9  # rad/s: the fastest sine or low-pass the simulator follows (2 pi freq, 2 pi lowpass)


def _num(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{what}: expected a finite number, got {text!r}")
    return v


def _term(text: str, what: str) -> Term:
    kind, *fields = text.strip().split(":")
    kind = kind.strip()
    if kind not in KINDS:
        raise InputError(f"{what}: unknown model {kind!r} (expected one of {', '.join(KINDS)}), in {text!r}")
    need, opt = _PARAMS[kind]
    vals: dict[str, float] = {}
    for f in fields:
        k, eq, v = f.partition("=")
        k = k.strip()
        if not eq or not k:
            raise InputError(f"{what}: expected name=value after {kind!r}, got {f!r} in {text!r}")
        if k not in need | opt:
            raise InputError(
                f"{what}: {kind} has no parameter {k!r} (expected {', '.join(sorted(need | opt))}), in {text!r}"
            )
        if k in vals:
            raise InputError(f"{what}: {kind} parameter {k!r} given twice, in {text!r}")
        vals[k] = _num(v.strip(), f"{what} {kind} {k}")
    missing = sorted(need - set(vals))
    if missing:
        raise InputError(f"{what}: {kind} needs {', '.join(missing)} (e.g. {_EXAMPLE[kind]}), in {text!r}")
    for k in ("std", "freq", "at", "lowpass"):
        if k in vals and vals[k] < 0:
            raise InputError(f"{what}: {kind} {k} must be >= 0, got {vals[k]:g}")
    for k in ("std", "amp"):  # the kernel's forms square the state, which is not renormalised under a signal
        if k in vals and not abs(vals[k]) <= MAX_LEVEL:
            raise InputError(f"{what}: {kind} {k} must be at most {MAX_LEVEL:.0e} in size, got {vals[k]:g}")
    for k in ("freq", "lowpass"):  # refused with the spec, before any work (also in a study's search)
        if k in vals and not 2.0 * math.pi * vals[k] <= MAX_SIGNAL_RATE:
            raise InputError(
                f"{what}: {kind} {k} must be at most {MAX_SIGNAL_RATE / (2.0 * math.pi):.4g} Hz (a rate of "
                f"{MAX_SIGNAL_RATE:.0e} rad/s, the fastest the simulator follows), got {vals[k]:g}"
            )
    for k in ("hold", "width"):
        if k in vals and not vals[k] > 0:
            raise InputError(f"{what}: {kind} {k} must be > 0 (seconds), got {vals[k]:g}")
    return Term(kind, tuple(sorted(vals.items())))


_EXAMPLE = {
    "gauss": "gauss:std=0.1:hold=0.01",
    "uniform": "uniform:std=0.1:hold=0.01",
    "sine": "sine:amp=1:freq=2",
    "step": "step:amp=1:at=0.5",
    "pulse": "pulse:amp=1:at=0.5:width=0.1",
}


def parse_signal(spec, what: str = "--disturbance") -> Signal:
    """A `Signal` from its text (`gauss:std=0.1:hold=0.01`, terms joined by `+`) or a `Signal`."""
    if isinstance(spec, Signal):
        return spec
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(
            f"{what}: expected a signal such as {_EXAMPLE['gauss']!r} or {_EXAMPLE['sine']!r}, got {spec!r}"
        )
    if any(not t.strip() for t in spec.split("+")):
        raise InputError(
            f"{what}: an empty term in {spec!r} (terms are joined by +, e.g. 'sine:amp=1:freq=2+{_EXAMPLE['gauss']}')"
        )
    terms = tuple(_term(t, what) for t in spec.split("+"))
    if sum(t.held for t in terms) > 1:
        raise InputError(
            f"{what}: at most one held term (gauss, uniform, step, pulse) per signal, got {spec!r}; sines may be added"
        )
    return Signal(terms)


@dataclasses.dataclass(frozen=True)
class Environment:
    """The disturbance and the noise of a run (None: none); `seed` keys their draws (`jaxetc.channel`)."""

    disturbance: Signal | None = None
    noise: Signal | None = None

    @property
    def active(self) -> bool:
        return any(s is not None and not s.zero for s in (self.disturbance, self.noise))

    def to_dict(self) -> dict:
        return {k: str(s) for k, s in (("disturbance", self.disturbance), ("noise", self.noise)) if s is not None}

    def random_holds(self) -> dict:
        """`{"disturbance" or "noise": hold}` of the signals with a held random term (gauss, uniform): a piece of the
        simulator ends at each boundary of their hold intervals."""
        return {
            k: float(s.held.get("hold"))
            for k, s in (("disturbance", self.disturbance), ("noise", self.noise))
            if s is not None and s.held is not None and s.held.random
        }


def parse_environment(
    disturbance=None, noise=None, doc=None, explicit: bool = False, where: str = "environment"
) -> Environment | None:
    """The environment of a run from `--disturbance`, `--noise` (texts or Signals) over the design document's
    `"environment": {"disturbance": ..., "noise": ...}` (`doc`, named `where` in messages); None when nothing is active
    (today's kernel), unless `explicit`: then the Environment itself, inactive (zero signals: none, whatever the design
    document says)."""
    if doc is not None:
        if not isinstance(doc, dict):
            raise InputError(f"{where}: expected an object with 'disturbance' and/or 'noise', got {doc!r}")
        unknown = sorted(set(doc) - {"disturbance", "noise"})
        if unknown:
            raise InputError(f"{where}: unexpected field(s) {', '.join(map(repr, unknown))}")
        if disturbance is None and doc.get("disturbance") is not None:
            disturbance = parse_signal(doc["disturbance"], f"{where}.disturbance")
        if noise is None and doc.get("noise") is not None:
            noise = parse_signal(doc["noise"], f"{where}.noise")
    w = parse_signal(disturbance, "--disturbance") if disturbance is not None else None
    v = parse_signal(noise, "--noise") if noise is not None else None
    env = Environment(w, v)
    return env if env.active or explicit else None


# --- counter-based draws ---------------------------------------------------------------------------------------


def stream_key(key: int, stream: int) -> int:
    """The key of a condition's stream (`w`: STREAM_W, `v`: STREAM_V), from its key (`channel.condition_key`)."""
    return channel.splitmix64((int(key) ^ ((stream * _STREAM_MUL) & _M64)) & _M64)


def stream_keys_array(keys, stream: int) -> np.ndarray:
    """`stream_key(key, stream)` for each key of `keys` (ints or a uint64 array), as a uint64 array."""
    return channel.splitmix64_array(np.asarray(keys, np.uint64) ^ np.uint64((stream * _STREAM_MUL) & _M64))


def _u(skey: int, counter: int) -> float:
    return (channel.splitmix64(skey ^ int(counter)) >> 11) * 2.0**-53


# cos(2 pi u) on [0, 1) for the Gaussian draws, shared by the host and the kernel (`parts.held_values`), written with
# `where` and `round` of the array library given: XLA CPU's cos on [0, 2 pi) took 19 of a draw's 29 ns
_COS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(10))  # 1 - x^2/2! + ... + x^18/18!
_SIN = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(10))  # x - x^3/3! + ... + x^19/19!


def cos_2pi(u, xp=np):
    """`cos(2 pi u)` for `u` in [0, 1) (`xp`: numpy or jax.numpy): the nearest quarter `q = round(4 u)` is split off
    exactly (`r = u - q / 4`, |r| <= 1/8, exact by Sterbenz's lemma), `x = 2 pi r` is rounded once, and `cos x` or
    `sin x` (|x| <= pi / 4) comes from its Taylor polynomial, whose first omitted term is below 3e-21 (cos) and 1e-22
    (sin): within about 2 ulps of 1 of the exact value (`tests/test_environment.py`)."""
    q = xp.round(4.0 * u)
    x = (2.0 * math.pi) * (u - 0.25 * q)
    x2 = x * x
    c = _COS[-1]
    for k in _COS[-2::-1]:
        c = c * x2 + k
    sn = _SIN[-1]
    for k in _SIN[-2::-1]:
        sn = sn * x2 + k
    sn = sn * x
    m = xp.asarray(q).astype("int32") % 4  # 0 cos, 1 -sin, 2 -cos, 3 sin
    return xp.where(m == 0, c, xp.where(m == 1, -sn, xp.where(m == 2, -c, sn)))


def held_value(term: Term, skey: int, j: int, i: int, nd: int) -> float:
    """The value of the held `term` for component `i` (of `nd`) in hold interval `j` (the kernel's rule)."""
    if term.kind == "gauss":
        c = 2 * (j * nd + i)
        u1, u2 = _u(skey, c), _u(skey, c + 1)
        return term.get("std") * math.sqrt(-2.0 * math.log(1.0 - u1)) * float(cos_2pi(np.float64(u2)))
    if term.kind == "uniform":
        return term.get("std") * math.sqrt(3.0) * (2.0 * _u(skey, j * nd + i) - 1.0)
    if term.kind == "step":  # interval 0 before `at`, 1 after (a step at 0 starts in interval 1)
        return term.get("amp") if j >= 1 else 0.0
    return term.get("amp") if j == 1 else 0.0  # pulse


def held_values_array(term: Term, skeys: np.ndarray, j: int, i: int, nd: int) -> np.ndarray:
    """`held_value(term, skey, j, i, nd)` for each stream key of the uint64 array `skeys`, the same numbers (the
    same IEEE operations elementwise; the logarithm is `math.log`'s, as `held_value`'s)."""
    skeys = np.asarray(skeys, np.uint64)

    def u(counter: int) -> np.ndarray:
        return (channel.splitmix64_array(skeys ^ np.uint64(counter)) >> np.uint64(11)).astype(np.float64) * 2.0**-53

    if term.kind == "gauss":
        c = 2 * (j * nd + i)
        u1, u2 = u(c), u(c + 1)
        lg = np.fromiter(map(math.log, 1.0 - u1), np.float64, count=u1.size)
        return term.get("std") * np.sqrt(-2.0 * lg) * cos_2pi(u2)
    if term.kind == "uniform":
        return term.get("std") * math.sqrt(3.0) * (2.0 * u(j * nd + i) - 1.0)
    return np.full(skeys.shape, held_value(term, 0, j, i, nd))  # step, pulse: no draw


def boundary(term: Term, j: int) -> float:
    """The end of hold interval `j` of a held term (inf: none)."""
    if term.random:
        return (j + 1) * term.get("hold")
    at = term.get("at")
    if term.kind == "step":
        return at if j == 0 else math.inf
    return at if j == 0 else (at + term.get("width") if j == 1 else math.inf)


def first_interval(term: Term) -> int:
    """The hold interval at t = 0: a step or a pulse at 0 has begun."""
    return 1 if term.kind in ("step", "pulse") and term.get("at") == 0.0 else 0


# --- the augmented loop -------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Augmented:
    """The loop's flow with the environment's states `a` (w's terms, then v's): the kernel's state is
    `z = (x, e, a)`, `e = y_hat - (y + v)` with noise; between transmissions the flowing part `f = (x, a)` obeys
    `f' = Mf f + const` and `z(s) = z(0) + R d(s)` with `d` the increment of `f` (`sim.tables`), `f'(0) = AB z(0)`.
    """

    na: int
    F: np.ndarray  # (nk, nk): z' = F z between transmissions and boundaries
    Mf: np.ndarray  # (nf, nf)
    AB: np.ndarray  # (nf, nk)
    R: np.ndarray  # (nk, nf)
    Tm: np.ndarray  # (nz, nk): the (x, e) the trigger sees (x + Xv v, e)
    Te: np.ndarray  # (nz, nk): the true (x, e = y_hat - y)
    Cw: np.ndarray  # (nw, na): w from a
    Cv: np.ndarray  # (nv, na): v from a (zero rows where there is no noise)
    Sa: np.ndarray  # (na, na): the flow of a
    w_idx: np.ndarray  # indices in z of w's held values (one per component; empty without a held term)
    v_idx: np.ndarray  # the same for v
    ey_idx: np.ndarray  # indices in z of e_y (a change of v shifts them: e_y -= dv)
    a0_w: tuple  # per component: (held index in a or -1, sine states (s, c) indices and (amp, phase, omega))
    nw: int
    nv: int


def _signal_blocks(sig: Signal | None, nd: int):
    """The states of one signal for `nd` components: (Sa, C (nd, na), held state per component, sine inits)."""
    if sig is None:
        return np.zeros((0, 0)), np.zeros((nd, 0)), np.full(nd, -1), []
    blocks, cols, held_idx, sines = [], [], np.full(nd, -1), []
    n = 0
    for t in sig.terms:
        for i in range(nd):
            if t.kind == "sine":
                om = 2.0 * math.pi * t.get("freq")
                blocks.append(np.array([[0.0, om], [-om, 0.0]]))
                c = np.zeros((nd, 2))
                c[i, 0] = 1.0
                sines.append((n, t.get("amp"), t.get("phase")))
                n += 2
            elif t.get("lowpass") > 0:
                wc = 2.0 * math.pi * t.get("lowpass")
                blocks.append(np.array([[0.0, 0.0], [wc, -wc]]))
                c = np.zeros((nd, 2))
                c[i, 1] = 1.0
                held_idx[i] = n
                n += 2
            else:
                blocks.append(np.zeros((1, 1)))
                c = np.zeros((nd, 1))
                c[i, 0] = 1.0
                held_idx[i] = n
                n += 1
            cols.append(c)
    import scipy.linalg

    return scipy.linalg.block_diag(*blocks), np.hstack(cols), held_idx, sines


def augment(cl, E: np.ndarray, n_p: int, env: Environment) -> Augmented:
    """The augmented loop for a closed loop `cl` (`model.ClosedLoop`), the plant's disturbance input `E` (n_p, nw)
    and the environment `env`."""
    nx, ne = cl.nx, cl.ne
    nz = nx + ne
    ny = cl.ny
    nw = E.shape[1]
    Sw, Cw_, hw, sw = _signal_blocks(env.disturbance, nw)
    Sv_, Cv_, hv, sv = _signal_blocks(env.noise, ny)
    naw, nav = Sw.shape[0], Sv_.shape[0]
    na = naw + nav
    import scipy.linalg

    Sa = scipy.linalg.block_diag(Sw, Sv_) if na else np.zeros((0, 0))
    Cw = np.hstack([Cw_, np.zeros((nw, nav))])
    Cv = np.hstack([np.zeros((ny, naw)), Cv_])
    Ex = np.zeros((nx, nw))
    Ex[:n_p] = E
    Sv = np.zeros((ne, ny))  # v enters e through e_y (the first ny components of e)
    Sv[:ny] = np.eye(ny)
    nk, nf = nz + na, nx + na
    # f' with f = (x, a): x' = A1 x + B1 (e + Sv v) + Ex w, a' = Sa a
    AB = np.zeros((nf, nk))
    AB[:nx, :nx] = cl.A1
    AB[:nx, nx:nz] = cl.B1
    AB[:nx, nz:] = cl.B1 @ Sv @ Cv + Ex @ Cw
    AB[nx:, nz:] = Sa
    Mf = np.zeros((nf, nf))
    Mf[:nx, :nx] = cl.Mopen
    Mf[:nx, nx:] = Ex @ Cw
    Mf[nx:, nx:] = Sa
    R = np.zeros((nk, nf))  # (dx, G dx - Sv dv, da)
    R[:nx, :nx] = np.eye(nx)
    R[nx:nz, :nx] = cl.G
    R[nx:nz, nx:] = -Sv @ Cv
    R[nz:, nx:] = np.eye(na)
    F = R @ AB
    Xv = np.zeros((nx, ny))
    if env.noise is not None:
        Cp = -cl.G[:ny, : cl.n]  # the plant's C
        if np.linalg.matrix_rank(Cp) < ny:
            raise InputError("--noise: the plant's C has dependent rows; noise on y needs independent outputs")
        Xv[: cl.n] = np.linalg.pinv(Cp)
    Tm = np.zeros((nz, nk))
    Tm[:, :nz] = np.eye(nz)
    Tm[:nx, nz:] = Xv @ Cv
    Te = np.zeros((nz, nk))
    Te[:, :nz] = np.eye(nz)
    Te[nx:nz, nz:] = Sv @ Cv
    ey = np.arange(nx, nx + ny)
    w_idx = np.array([nz + i for i in hw if i >= 0], int)
    v_idx = np.array([nz + naw + i for i in hv if i >= 0], int)
    return Augmented(
        na=na,
        F=F,
        Mf=Mf,
        AB=AB,
        R=R,
        Tm=Tm,
        Te=Te,
        Cw=Cw,
        Cv=Cv,
        Sa=Sa,
        w_idx=w_idx,
        v_idx=v_idx,
        ey_idx=ey,
        a0_w=(tuple(sw), tuple((naw + n, a, p) for n, a, p in sv)),
        nw=nw,
        nv=ny,
    )


def initial_states(aug: Augmented, env: Environment, z: np.ndarray, keys, nz: int) -> np.ndarray:
    """The kernel's initial states `(x, e - v(0), a(0))` (N, nk) for conditions `z` (N, nz) = `(x, e)` with
    `e = y_hat - y`, and their keys (`channel.condition_key`: ints, or a uint64 array)."""
    N = z.shape[0]
    out = np.zeros((N, nz + aug.na))
    out[:, :nz] = z
    sines_w, sines_v = aug.a0_w
    for n, amp, ph in sines_w + sines_v:
        out[:, nz + n] = amp * math.sin(ph)
        out[:, nz + n + 1] = amp * math.cos(ph)
    for sig, idx, stream, nd in (
        (env.disturbance, aug.w_idx, STREAM_W, aug.nw),
        (env.noise, aug.v_idx, STREAM_V, aug.nv),
    ):
        t = sig.held if sig is not None else None
        if t is None:
            continue
        j0 = first_interval(t)
        sk = stream_keys_array(keys, stream)
        for i in range(nd):
            out[:, idx[i]] = held_values_array(t, sk, j0, i, nd)
    # the error the trigger reads: y_hat - (y + v(0))
    v0 = out[:, nz:] @ aug.Cv.T
    out[:, aug.ey_idx] -= v0
    return out
