"""Helpers shared by the test modules: the CLI run in-process, its refusals, strict JSON, documents."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from jaxetc.cli import main
from jaxetc.examples import paper_design

PLANT = {"A": [[0, 1], [-2, 3]], "B": [[0], [1]], "C": [[-1, 4]]}


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def refused(capsys, *argv, match=None):
    """The command is refused: exit 2, one line on stderr (matching `match`), no traceback."""
    rc, out, err = cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert rc == 2, (rc, out[-300:], err[-600:])
    assert len(lines) == 1 and lines[0].startswith("jaxetc: error: "), err
    assert "Traceback" not in err
    if match is not None:
        assert re.search(match, lines[0]), lines[0]
    return lines[0]


def strict_json(text):
    """JSON that must not hold NaN or infinities (not JSON)."""

    def bad(token):
        raise AssertionError(f"{token} in a JSON output")

    return json.loads(text, parse_constant=bad)


def write(path, obj):
    Path(path).write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return str(path)


def design_doc(name="paper-21a", **trigger):
    d = paper_design(name)
    d["trigger"].update(trigger)
    return d


# Tolerances. Every floating tolerance of the tests is one of these, or is derived in its test from one of them:
# each is a bound derived from the arithmetic it checks, or a contract named with where it is stated.
U = np.finfo(np.float64).eps / 2  # float64's unit round-off
U32 = float(np.finfo(np.float32).eps) / 2  # float32's

LOC_TOL = 1e-12  # the kernel's convergence tolerance of one localisation in float64 (s; jaxetc/sim/loop.py, `tol`)
# the localisation's contract (the README's opening list: event localisation inside a step to better than 1e-10 s)
LOC_CONTRACT = 1e-10
REF_XTOL = 1e-14  # the references' brentq tolerance (tests/reference.py)


def loc_tol(h, dtype="float64"):
    """The kernel's convergence tolerance of one localisation on a step `h` (jaxetc/sim/loop.py, `tol`):
    max(1e-12, 64 eps h) with eps that of `dtype`."""
    return max(1e-12, 64 * float(np.finfo(dtype).eps) * h)


def event_time_bound(times, tol=LOC_TOL, u=U):
    """Bound on the difference of the k-th transmission time of two runs that each localise every
    transmission to `tol` (s): the errors of k intervals add up (2 k tol), and so does the
    rounding of the k additions that form t_k (k u t_k per run, `u` the unit round-off of the times)."""
    k = np.arange(1, len(times) + 1)
    return 2 * k * (tol + u * np.abs(times))


def dwell_bound(t, T):
    """Bound on |t_k - t_(k-1) - T| for an interval that the dwell time `T` ends at time `t`: the kernel forms
    t_k = t_(k-1) + T (one rounding, u t) and the difference is rounded once more (u (T + u t)); a factor 2 over
    that first-order sum."""
    return 2 * U * (np.abs(t) + T)


def sum_bound(n):
    """Relative bound on the difference of two float64 sums of the same `n` non-negative terms, in any order or
    grouping (a merge of chunks, a batch of another width): each is within (n - 1) u of the exact sum (the
    standard bound of recursive summation), so they are within twice that of each other."""
    m = max(int(n) - 1, 0)
    return 2 * m * U / (1 - m * U)


def flow_bound(F, t, pieces):
    """Relative bound (to the state's largest component) on a state the kernel flowed over time `t` in `pieces`
    products with matrix exponentials, against one fresh `expm(F t)`: each product within nz u of its terms'
    sizes, each exponential within about nz u |F| s of its own (scaling and squaring), to first order; twice
    for the two computations."""
    nz = F.shape[0]
    return 2 * pieces * nz * (1 + np.linalg.norm(F, 2) * t) * U


def printed(decimals):
    """Half a unit of the last digit a published number is printed to (`decimals` after the point): the
    rounding of the paper's Table I."""
    return 0.5 * 10.0 ** (-decimals)


# The paper's designs against ours (Table I): the paper solved its LMIs with SeDuMi (Section VI), and the optima
# sit on the boundary of a strict LMI set, where solvers stop at different points; the printed values have 4 to 5
# digits. A design's values (T, mu, eps, alpha, beta, its closed-loop eigenvalues) within 5% of the paper's, L (the
# gain |Cc Bc| of the controller, set by the plant and the objective's bound on it) within 1%.
PAPER_REL = 0.05
PAPER_L_REL = 0.01

# The LMIs' solver (Clarabel) is asked for a relative gap of 1e-7, then 1e-6 where that fails (jaxetc/design/lmi.py):
# two solves of one problem, or of problems equal up to rounding, agree in their objective to the looser of them.
LMI_GAP = 1e-6

# The control figures' contracts, stated in the README ("Guarantees and their limits"): against the independent reference
# (tests/reference_cost.py), the cost within 1e-8 relative, the decay rate within 1e-8, the continuous-feedback
# baseline within 1e-10. The error analysis behind them: the reference localises each transmission to ~1e-14 s
# and the kernel to LOC_TOL; a time error dt moves the cost by at most |integrand| dt at each of the n
# transmissions, a relative error of about n dt / H (n ~ 700, H = 20: ~4e-11), within the contract.
COST_RTOL = 1e-8
DECAY_ATOL = 1e-8
CONT_RTOL = 1e-10
# float32 against float64 (the same README section): the cost within 1e-3 relative, the decay rate within 1e-2
F32_COST_RTOL = 1e-3
F32_DECAY_ATOL = 1e-2
