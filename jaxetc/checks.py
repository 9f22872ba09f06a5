"""One validation layer for the library and the command line.

Every check takes the value and the name of the argument (`what`) and returns the value in its
canonical type, or raises `InputError` with one line that names the argument and says what was
expected. The CLI's argparse `type=` validators are built on these (`jaxetc.cli.args`), so an
argument means the same and is refused the same way whichever door it comes through.

Bounds on sizes live here too (`MAX_*`): they are checked before anything is allocated or solved.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import InputError

__all__ = [
    "MAX_ORDER",
    "MAX_IO",
    "MAX_GAMMA",
    "MAX_SAMPLES",
    "MAX_STATE_NOT_HOMOGENEOUS",
    "MAX_STEPS",
    "MAX_GRID",
    "MAX_FIRST_EVENTS",
    "MAX_BUFFER_BYTES",
    "finite_number",
    "positive_number",
    "nonneg_number",
    "fraction",
    "positive_int",
    "nonneg_int",
    "seed",
    "numbers_list",
    "pair",
    "time_scale",
    "weights",
    "matrix",
    "psd_matrix",
    "cost_weight",
    "continuous_time",
    "zero_feedthrough",
    "initial_size",
    "state_bound",
    "initial_conditions",
]

# plant order: the LMIs grow as (4 n)^2 and the simulator's quadratic forms as n^4 (a 200-state plant
# took 12.5 GB in cvxpy's canonicalisation); above this, refuse before building anything
MAX_ORDER = 24
# inputs and outputs of a plant: they enter the LMIs' blocks as the order does
MAX_IO = MAX_ORDER
# the trigger's gain: gamma^2 = mu must be finite in float64, with room for the products the simulator forms
MAX_GAMMA = 1e150
# initial conditions of a Monte Carlo run (each is a row of figures, kept or streamed)
MAX_SAMPLES = 10**12
# size of an initial condition for a scheme that is not homogeneous (absolute thresholds: the state cannot be
# renormalised): its squares must stay finite in float64
MAX_STATE_NOT_HOMOGENEOUS = 1e150
# steps of the simulator per initial condition (horizon / step): beyond this a run would not end
MAX_STEPS = 10**9
# points of a tune or sweep grid
MAX_GRID = 100_000
# transmission times kept per condition
MAX_FIRST_EVENTS = 1_000_000
# memory one run may allocate for buffers that grow with its size (rows, kept transmission times)
MAX_BUFFER_BYTES = 8 * 2**30


def _is_bool(v) -> bool:
    return isinstance(v, (bool, np.bool_))


def finite_number(value, what: str) -> float:
    """A finite real number (not a boolean, not a string that is not a number)."""
    if _is_bool(value):
        raise InputError(f"{what}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{what}: expected a finite number, got {value!r}")
    return v


def positive_number(value, what: str, maximum: float | None = None, unit: str = "") -> float:
    """A finite number > 0 (and <= `maximum` when given)."""
    try:
        v = finite_number(value, what)
    except InputError:
        raise InputError(f"{what}: expected a positive number{unit}, got {value!r}") from None
    if not v > 0:
        raise InputError(f"{what}: expected a positive number{unit}, got {value!r}")
    if maximum is not None and v > maximum:
        raise InputError(f"{what}: expected a positive number{unit} of at most {maximum:g}, got {value!r}")
    return v


def nonneg_number(value, what: str) -> float:
    v = finite_number(value, what)
    if v < 0:
        raise InputError(f"{what}: expected a number >= 0, got {value!r}")
    return v


def fraction(value, what: str) -> float:
    """A number in the open interval (0, 1)."""
    v = finite_number(value, what)
    if not 0.0 < v < 1.0:
        raise InputError(f"{what}: expected a number in (0, 1), got {value!r}")
    return v


def _integer(value, what: str, expected: str) -> int:
    if _is_bool(value):
        raise InputError(f"{what}: expected {expected}, got {value!r}")
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, str):
        text = value.strip().replace("_", "")
        try:
            return int(text)
        except ValueError:
            pass
        try:
            f = float(text)  # "1e4"
        except ValueError:
            raise InputError(f"{what}: expected {expected}, got {value!r}") from None
    elif isinstance(value, float):
        f = value
    else:
        raise InputError(f"{what}: expected {expected}, got {value!r}")
    if not (math.isfinite(f) and f == int(f)):
        raise InputError(f"{what}: expected {expected}, got {value!r}")
    return int(f)


def positive_int(value, what: str, maximum: int | None = None) -> int:
    """An integer >= 1 (`10000`, `"1e4"`, `"10_000"`); at most `maximum` when given."""
    v = _integer(value, what, "a positive integer")
    if v <= 0:
        raise InputError(f"{what}: expected a positive integer, got {value!r}")
    if maximum is not None and v > maximum:
        raise InputError(f"{what}: expected a positive integer of at most {maximum:,}, got {value!r}")
    return v


CLUSTER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
MAX_LOCAL_WORKERS = 256


def cluster_address(value, what: str = "--cluster") -> str:
    """A Dask scheduler's address `SCHEME://HOST:PORT` (tcp, tls, ws, wss, ucx; `[::1]` for IPv6) or
    `local:N` (N worker processes, 1..256), checked before anything starts."""
    expected = "expected tcp://HOST:PORT or local:N"
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{what}: {expected}, got {value!r}")
    text = value.strip()
    if text.startswith("local:"):
        positive_int(text.split(":", 1)[1].strip(), f"{what} local:N", maximum=MAX_LOCAL_WORKERS)
        return text
    scheme, sep, rest = text.partition("://")
    if not sep or scheme not in CLUSTER_SCHEMES:
        raise InputError(f"{what}: {expected} (schemes: {', '.join(CLUSTER_SCHEMES)}), got {value!r}")
    host, colon, port = rest.rpartition(":")
    if not colon or not host or host == "[]" or "/" in rest or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise InputError(f"{what}: {expected} with a host and a port in 1..65535, got {value!r}")
    return text


def nonneg_int(value, what: str, maximum: int | None = None) -> int:
    v = _integer(value, what, "an integer >= 0")
    if v < 0:
        raise InputError(f"{what}: expected an integer >= 0, got {value!r}")
    if maximum is not None and v > maximum:
        raise InputError(f"{what}: expected an integer of at most {maximum:,}, got {value!r}")
    return v


def seed(value, what: str = "seed") -> int:
    """A random seed: an integer in [0, 2^63)."""
    return nonneg_int(value, what, maximum=2**63 - 1)


def numbers_list(text, what: str, n: int | None = None) -> list[float]:
    """Comma-separated finite numbers (or a sequence of numbers); exactly `n` of them when given."""
    if isinstance(text, (list, tuple, np.ndarray)):
        parts = list(text)
    else:
        parts = [p for p in str(text).replace(" ", "").split(",") if p != ""]
    vals = [finite_number(p, what) for p in parts]
    if n is not None and len(vals) != n:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
    if not vals:
        raise InputError(f"{what}: expected comma-separated numbers, got {text!r}")
    return vals


def pair(value, what: str) -> list[float]:
    """One number >= 0 or two (the y node, the u node): always returned as two."""
    if value is None:
        raise InputError(f"{what}: expected one or two numbers >= 0, got None")
    if isinstance(value, numbers.Real) and not _is_bool(value):
        value = [value]
    try:
        vals = numbers_list(value, what)
    except InputError:
        raise InputError(f"{what}: expected one or two numbers >= 0 (y node, u node), got {value!r}") from None
    if len(vals) not in (1, 2) or any(v < 0 for v in vals):
        raise InputError(f"{what}: expected one or two numbers >= 0 (y node, u node), got {value!r}")
    return vals * 2 if len(vals) == 1 else vals


def time_scale(value, what: str = "time_scale", allow_auto: bool = True):
    """A positive number, or `"auto"` (the search of `jaxetc.design.timescale`)."""
    if allow_auto and value == "auto":
        return "auto"
    expected = "a positive number or 'auto'" if allow_auto else "a positive number"
    try:
        s = positive_number(value, what)
    except InputError:
        raise InputError(f"{what}: expected {expected}, got {value!r}") from None
    if not 1e-12 <= s <= 1e12:
        raise InputError(f"{what}: expected {expected} between 1e-12 and 1e12, got {value!r}")
    return s


def weights(value, n: int = 4, what: str = "weights") -> tuple:
    """The LMI weights `(l1, l2, l3, l4)` of (19)/(21) on `(mu, alpha, beta, eps)` (three are (19),
    `l4 = 0`), or with `n = 2` the emulation weights `(w_mu, w_eps)`: >= 0, not all zero, at most 1e12."""
    names = "l1,l2,l3[,l4]" if n == 4 else "w_mu,w_eps"
    count = "3 or 4" if n == 4 else str(n)
    try:
        w = numbers_list(value, what)
    except InputError:
        raise InputError(f"{what}: expected {count} numbers {names}, got {value!r}") from None
    if len(w) == n - 1 and n == 4:
        w = w + [0.0]  # problem (19)
    if len(w) != n:
        raise InputError(f"{what}: expected {count} numbers ({names}), got {len(w)}")
    if any(x < 0 for x in w):
        raise InputError(f"{what}: expected weights >= 0, got {w}")
    if not any(x > 0 for x in w):
        raise InputError(f"{what}: expected at least one positive weight, got all zero")
    if max(w) > 1e12 or min(x for x in w if x > 0) < 1e-12 * max(w):
        raise InputError(
            f"{what}: expected positive weights within a ratio of 1e12 of each other and at most 1e12, got {w}"
        )
    return tuple(w)


def matrix(value, name: str) -> np.ndarray:
    """One real, finite, non-empty 2-D matrix, as float64 (JSON booleans are refused)."""
    if hasattr(value, "tolist") and not isinstance(value, np.ndarray):
        value = np.asarray(value)
    if isinstance(value, np.ndarray) and value.dtype == bool:
        raise InputError(f"{name}: expected a 2-D array of real numbers, got booleans")
    if isinstance(value, (list, tuple)) and _has_bool(value):
        raise InputError(f"{name}: expected a 2-D array of real numbers, got booleans (true/false)")
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise InputError(f"{name}: expected a 2-D array of real numbers ({exc})") from None
    if arr.dtype == object:
        raise InputError(f"{name}: expected a 2-D array of real numbers, got ragged or non-numeric entries")
    if np.iscomplexobj(arr):
        if np.any(np.imag(arr) != 0):
            raise InputError(f"{name}: expected real entries, got complex values")
        arr = np.real(arr)
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise InputError(f"{name}: expected a 2-D matrix, got an array of shape {arr.shape}")
    if arr.size == 0:
        raise InputError(f"{name}: expected a non-empty matrix, got shape {arr.shape}")
    with np.errstate(over="ignore"):
        arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite entries, got NaN or inf")
    return arr


def _has_bool(v) -> bool:
    if isinstance(v, bool):
        return True
    if isinstance(v, (list, tuple)):
        return any(_has_bool(x) for x in v)
    return False


def psd_matrix(value, name: str, n: int) -> np.ndarray:
    """A symmetric positive semidefinite n x n matrix (a scalar q means q I)."""
    if isinstance(value, numbers.Real) and not _is_bool(value):
        q = nonneg_number(value, name)
        return q * np.eye(n)
    M = matrix(value, name)
    if M.shape != (n, n):
        raise InputError(f"{name}: expected a {n} x {n} matrix, got shape {M.shape}")
    scale = max(float(np.max(np.abs(M))), 1e-300)
    if np.max(np.abs(M - M.T)) > 1e-12 * scale:
        raise InputError(f"{name}: expected a symmetric matrix")
    M = 0.5 * (M + M.T)
    lam = float(np.linalg.eigvalsh(M)[0])
    if lam < -1e-12 * scale:
        raise InputError(f"{name}: expected a positive semidefinite matrix, got an eigenvalue {lam:.3g}")
    return M


def continuous_time(dt, what: str) -> None:
    """The `dt` of a state-space model: 0 or None (continuous time). A positive `dt` or `True` (python-control's
    discrete time), a boolean, a string or NaN is refused."""
    if dt is None:
        return
    if _is_bool(dt) or not isinstance(dt, numbers.Real) or not dt == 0:
        raise InputError(
            f"{what}: a discrete-time system (dt = {dt!r}) is not supported; the paper's model is "
            "continuous-time (dt = 0 or null)"
        )


def zero_feedthrough(D, ny: int, nu: int, what: str) -> None:
    """The `D` of a state-space model: absent, the number 0, or a zero `ny x nu` matrix (the paper's model
    (2) has no feedthrough)."""
    if D is None:
        return
    if isinstance(D, numbers.Real) and not _is_bool(D):
        if finite_number(D, what) != 0:
            raise InputError(f"{what}: a nonzero feedthrough D is not supported (the paper's model (2) has D = 0)")
        return
    M = matrix(D, what)
    if np.any(M != 0):
        raise InputError(f"{what}: a nonzero feedthrough D is not supported (the paper's model (2) has D = 0)")
    if M.shape != (ny, nu):
        raise InputError(f"{what}: expected a {ny} x {nu} matrix (outputs x inputs), got shape {M.shape}")


def state_bound(dtype: str = "float64") -> float:
    """The largest size of a state that a scheme with absolute thresholds (not renormalised) can square."""
    return MAX_STATE_NOT_HOMOGENEOUS if dtype == "float64" else 1e18


def initial_size(size: float, homogeneous: bool, kind: str, what: str, dtype: str = "float64") -> None:
    """The size of initial conditions (a radius, or the largest |entry| of z(0)). A homogeneous scheme takes any
    finite size (the simulator renormalises by powers of two); one with absolute thresholds (the decentralised
    rule) works with the state itself, whose squares overflow above `MAX_STATE_NOT_HOMOGENEOUS` in float64
    (1e18 in float32)."""
    bound = state_bound(dtype)
    if not homogeneous and size > bound:
        raise InputError(
            f"{what}: initial size {size:.3g} is above {bound:g}, where the {kind} rule's trigger "
            f"(absolute thresholds, not homogeneous) overflows {dtype}; rescale the problem"
        )


def cost_weight(value, what: str) -> float:
    """The scalar of `--cost-q q` / `--cost-r r` (q I, r I): a number >= 0."""
    return nonneg_number(value, what)


def initial_conditions(z0, nz: int, what: str = "z0") -> np.ndarray:
    """Initial conditions `(x(0), e(0))`: one (a vector) or several (rows), finite numbers, `nz` each."""
    if isinstance(z0, (list, tuple)) and any(isinstance(v, bool) for v in np.ravel(np.asarray(z0, dtype=object))):
        raise InputError(f"{what}: expected numbers, got booleans")
    try:
        a = np.asarray(z0, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what}: expected numbers, got {z0!r}"[:200]) from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != nz or a.shape[0] == 0:
        raise InputError(
            f"{what}: expected {nz} values (x then e, as in (5)) per initial condition, got shape {np.shape(z0)}"
        )
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: expected finite values, got NaN or inf")
    return a
