"""Cross-check against ETCetera (sync-lab/ETCetera, a tool nobody here wrote): the smallest average inter-sample
time (SAIST) of its PETC traffic models bounds jaxetc's per-condition long-run averages from below.

The numbers below were produced by ETCetera at commit 759a4a5 on Python 3.11.2 (Debian's python3-graph-tool 2.45,
python-control 0.9.4, z3-solver 5.5.0, numpy 1.24.2, scipy 1.10.1; one line patched for that scipy in
ETCetera/util/etcgraph.py: `from scipy.sparse.linalg import ArpackNoConvergence`), from its repository root:

    /usr/bin/python3 -m venv --system-site-packages /tmp/etcvenv
    /tmp/etcvenv/bin/pip install "control>=0.9,<0.10" z3-solver cvxpy sympy tqdm joblib shortuuid "pycddlib<3"
    PYTHONPATH=. /tmp/etcvenv/bin/python examples/example_quantitative.py

and for Tabuada's rule the same abstraction (`TrafficModelLinearPETC(trigger, depth=100, etc_only=True,
solver='z3', stop_if_mace_equivalent=True, smart_mace=True)`) of `systems.TabuadaPETC(plant, controller,
sigma=s, kmax=20)`, printing `traffic.limavg`, `traffic.cycles` and the number of regions. The plant and gain are
ETCetera's (and Tabuada's 2007 example): `A = [[0, 1], [-2, 3]]`, `B = [0; 1]`, `u = K x_hat`, `K = [1, -4]`,
`h = 0.1`, `kmax = 20`; ETCetera's trigger is `(x, x_hat)' Qbar (x, x_hat) > 0` at the samples, which over
`z = (x, e)`, `x_hat = x + e`, is `z' T' Qbar T z` with `T = [[I, 0], [I, I]]`.

Why the SAIST bounds a finite run: every run's sequence of inter-sample counts is a path in ETCetera's
abstraction (a sound over-approximation with `V` regions); a path of `N` edges is simple cycles, each of average at
least the SAIST (the minimum mean cycle), plus fewer than `V` edges of at least `kmin` each. So the average of `N`
intervals is at least `SAIST - V (SAIST - kmin) / N` (in samples); that is the tolerance used, nothing else.
"""

import numpy as np
import pytest
import scipy.linalg

import jaxetc

from .helpers import U

A = np.array([[0.0, 1.0], [-2.0, 3.0]])
B = np.array([[0.0], [1.0]])
K = np.array([[1.0, -4.0]])
H, KMAX = 0.1, 20
QBAR_EXAMPLE = np.array(  # examples/example_quantitative.py
    [
        [-0.14770797, -2.52808495, -0.20224506, 0.80898024],
        [-2.52808495, 13.75369717, 2.56242462, -10.24969847],
        [-0.20224506, 2.56242462, 0.33917205, -1.3566882],
        [0.80898024, -10.24969847, -1.3566882, 5.42675281],
    ]
)
# (name, Qbar or sigma, SAIST in samples, its cycle, regions V, kmin of the abstraction, cycle confirmed by ETCetera)
CASES = [
    ("example_quantitative", QBAR_EXAMPLE, 2.3333333333333335, (8, 1, 1, 1, 1, 2), 252, 1, True),
    ("tabuada sigma=0.2", 0.2, 2.125, (2, 2, 2, 1, 1, 2, 2, 2, 3, 3, 3, 3, 2, 2, 2, 2), 56, 1, True),
    ("tabuada sigma=0.35", 0.35, 2.730769230769231, None, 48, 2, True),
]


def _design(trig):
    if np.ndim(trig) == 0:  # Tabuada's rule, jaxetc's own
        trigger = {"kind": "tabuada", "sigma": float(trig), "h": H, "kmax": KMAX}
    else:  # ETCetera's Qbar over (x, x_hat) as jaxetc's quadratic rule over (x, e)
        T = np.block([[np.eye(2), np.zeros((2, 2))], [np.eye(2), np.eye(2)]])
        Q = T.T @ trig @ T
        trigger = {"kind": "quadratic", "Q": (0.5 * (Q + Q.T)).tolist(), "h": H, "kmax": KMAX}
    return jaxetc.load_design(
        {
            "plant": {"A": A.tolist(), "B": B.tolist(), "C": np.eye(2).tolist()},
            "controller": {"K": K.tolist()},
            "trigger": trigger,
        }
    )


def _circle(n):
    th = np.linspace(0.0, np.pi, n, endpoint=False)  # x(0) on the unit half circle (the rule is homogeneous), e(0) = 0
    return np.stack([np.cos(th), np.sin(th), 0 * th, 0 * th], axis=1)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_long_run_averages_at_or_above_etcetera_saist(case):
    name, trig, saist, _, V, kmin, _ = case
    d = _design(trig)
    r = jaxetc.monte_carlo(d, z0=_circle(64), horizon=4000 * H * (1 - 1e-9))
    n_int = r.row("n_events") - 1
    avg = r.row("iet_mean") / H  # in samples
    floor = saist - V * (saist - kmin) / n_int
    # the times are k H (one rounding each): an interval's length in samples within 4 u of the 4000 samples
    assert np.all(avg >= floor - 4 * U * 4000), (name, float(np.min(avg - floor)))
    # what the long runs settle on, for the record (the test above is the claim)
    print(f"{name}: SAIST {saist:.4f} samples; long-run averages {avg.min():.4f} .. {avg.max():.4f}")


def _cycle_matrix(cycle):
    """`M(k) = Phi(k h) + Gamma(k h) K` over one pass of the cycle (x at the samples, u = K x_hat held), built here."""
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * H)
    M = np.eye(2)
    for k in cycle:
        Ek = np.linalg.matrix_power(E, k)
        M = (Ek[:2, :2] + Ek[:2, 2:] @ K) @ M
    return M


def test_etcetera_cycle_is_reproduced_and_repelling():
    """ETCetera's minimum-average cycle of its example, (8, 1, 1, 1, 1, 2), from the real eigenvector of its matrix:
    jaxetc follows it for the first passes, then leaves it (a repelling cycle), settling above the SAIST."""
    name, trig, saist, cycle, *_ = CASES[0]
    w, vecs = np.linalg.eig(_cycle_matrix(cycle))
    i = int(np.argmin(np.abs(w.imag) + (w.real <= 0) * 1e9))  # the real positive eigenvalue
    v = np.real(vecs[:, i])
    ev = jaxetc.simulate(_design(trig), np.concatenate([v, [0.0, 0.0]]), horizon=400.0).event_times
    k = np.rint(np.diff(np.concatenate([[0.0], ev])) / H).astype(int)
    assert tuple(k[:12]) == cycle * 2  # two passes of ETCetera's cycle
    tail = k[len(k) // 2 :]
    assert tail.mean() > saist + 0.5  # the long run left the cycle: its average is well above the SAIST
