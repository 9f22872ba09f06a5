"""Host-side tables of the simulator (NumPy, float64), computed once per system.

Between two transmissions the plant and the controller flow open-loop while the transmitted values
are held: with `z = (x, e)`, `e = (e_y, e_u)`, `x' = M x + N_h` where `M = diag(Ap, Ac)` and the
held values enter through `[A1 B1]`, so the state `s` after a step's start is the exact series
`z(s) = z + R d(s)`, `d(s) = sum_k s^k M^(k-1) [A1 B1] z / k!`, `R = [I; G]`, `G = diag(-Cp, -Cc)`
(the error follows from `e = yhat - y`). Every quadratic form of `z(s)` is then a power series in
`sigma = s / h` whose coefficients are quadratic forms of `z`:
- `trigger_polynomials`: the trigger functions of a scheme (`phi = z' Q z - offset`);
- `memory_polynomials`, `filtered_gramian`: a dynamic rule's, with its internal variable `eta` (a filtered
  quadratic form of `z`) over a step;
- `cost_rows`: the running cost as a polynomial in `sigma`, in the plant's own `w = (xp, uhat)`;
- `bernstein_matrix`, `shift_matrix`: the Bernstein coefficients of a polynomial on [0, 1] and of its
  pieces (the simulator's exclusion and root-count tests);
- `state_series`: the rows that give `d(s)` by Horner's rule;
- `van_loan`: `expm(F s)` and `K(s) = int_0^s expm(F r)' Qc expm(F r) dr` in one block exponential;
- `finite_horizon_gramian`: `int_0^H expm(A r)' Q expm(A r) dr`, well conditioned for long horizons.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

__all__ = [
    "N_SUB",
    "TAYLOR_CHOICES",
    "DEGREE_CHOICES",
    "expm",
    "flow_series",
    "trigger_polynomials",
    "memory_polynomials",
    "filtered_gramian",
    "bernstein_matrix",
    "shift_matrix",
    "series_terms",
    "state_series",
    "pack_upper",
    "input_held_flow",
    "cost_rows",
    "significant_rows",
    "van_loan",
    "finite_horizon_gramian",
]

N_SUB = 16  # sub-intervals of the slow path's scan of a step (the shift matrices below, the kernel's slow path)
# terms of the series of the flow inside a step: the smallest of these whose truncation bound
# (|M| h)^K / (K+1)! is below 1e-15 (a static shape: few values, few compilations); |M| h <= 1
TAYLOR_CHOICES = (4, 6, 8, 10, 12, 14, 16, 18)
# degree of the trigger's polynomial on a step: the smallest of these whose tail is below 1e-15 of its
# size (static, like the number of terms of the series of the flow)
DEGREE_CHOICES = (8, 10, 12, 14, 16, 18, 20)
EXTRA_TERMS = 40  # terms past the largest degree summed for the tail bound (they decay like 1/m!)


def expm(M):
    return scipy.linalg.expm(M)


def flow_series(M, AB, R, h, n):
    """`E_k`, k = 0..n, with `z(sigma h) = sum_k sigma^k E_k z`: `E_0 = I`, `E_k = R M^(k-1) [A1 B1] h^k / k!`."""
    nz = R.shape[0]
    E = [np.eye(nz)]
    Mk = np.eye(M.shape[0])
    for k in range(1, n + 1):
        E.append(R @ (Mk @ AB) * (h**k / math.factorial(k)))
        Mk = M @ Mk
    return E


def _forms(Q, E):
    """`W_m = sum_(i+j=m) E_i' Q E_j` (symmetric): `z(sigma h)' Q z(sigma h) = sum_m sigma^m z' W_m z`."""
    W = []
    for m in range(len(E)):
        acc = sum(E[i].T @ Q @ E[m - i] for i in range(m + 1))
        W.append(0.5 * (acc + acc.T))
    return W


def trigger_polynomials(Qs, M, AB, R, h, extra=EXTRA_TERMS):
    """The Taylor coefficients of the quadratic forms `Qs` on a step, in sigma = s / h.

    Returns the coefficients up to the largest degree of DEGREE_CHOICES, shape (nq, D + 1, nz, nz), and
    `tail[q, m] >= sum_(m' > m) |W_q,m'|_2` (twice the sum of its `extra` next terms)."""
    n = DEGREE_CHOICES[-1] + extra
    E = flow_series(M, AB, R, h, n)
    return _kept_with_tails([_forms(Q, E) for Q in Qs])


def _kept_with_tails(series):
    """Each node's series of coefficient matrices (`extra` terms past the largest degree) kept up to the largest
    degree, `(nq, D + 1, nz, nz)`, and `tail[q, m] >= sum_(m' > m) |W_q,m'|_2` (twice the sum of the terms kept
    after m)."""
    W, tail = [], []
    for Wm in series:
        norms = np.array([np.linalg.norm(w, 2) for w in Wm])
        W.append(np.stack(Wm[: DEGREE_CHOICES[-1] + 1]))
        tail.append(2.0 * np.array([norms[m + 1 :].sum() for m in range(DEGREE_CHOICES[-1] + 1)]))
    return np.stack(W), np.stack(tail)


def memory_polynomials(Qs, Ss, lam, theta, M, AB, R, h, extra=EXTRA_TERMS):
    """A dynamic rule's trigger functions on a step as series in sigma = s / h (`jaxetc.rules.Memory`):
    `psi_q(sigma) = theta phi_q(z(sigma h)) - eta_q(sigma h)` with `eta_q(s) = e^{-lam s} eta_q(0) + I_q(s)`,
    `I_q(s) = int_0^s e^{-lam (s - r)} z(r)' S_q z(r) dr`. The part that depends on `z(0)`,
    `theta phi_q - I_q`, has coefficients that are quadratic forms of `z(0)`: with `z(sigma h)' S z(sigma h) =
    sum_m sigma^m z' G_m z`, `I' = -lam I + g` gives `I_0 = 0`, `I_(m+1) = h (G_m - lam I_m) / (m + 1)`. Returns
    them and their tails as `trigger_polynomials` does, and `e^{-lam sigma h}`'s coefficients up to the largest
    degree with their tails (`eta_q(0)` multiplies them in the kernel)."""
    n = DEGREE_CHOICES[-1] + extra
    E = flow_series(M, AB, R, h, n)
    series = []
    for Q, S in zip(Qs, Ss):
        Wphi, G = _forms(Q, E), _forms(S, E)
        Im = [np.zeros_like(G[0])]
        for m in range(n):
            Im.append(h * (G[m] - lam * Im[m]) / (m + 1))
        series.append([theta * a - b for a, b in zip(Wphi, Im)])
    W, tail = _kept_with_tails(series)
    x = -lam * h
    ex = np.array([x**m / math.factorial(m) for m in range(n + 1)])
    ex_tail = np.array([np.abs(ex[m + 1 :]).sum() * 2.0 for m in range(DEGREE_CHOICES[-1] + 1)])
    return W, tail, ex[: DEGREE_CHOICES[-1] + 1], ex_tail


def filtered_gramian(F, S, lam, s):
    """`int_0^s e^{-lam (s - r)} expm(F r)' S expm(F r) dr` (a dynamic rule's `eta` over a step from `z(0)`):
    `e^{-lam s} K(s)` with `K` Van Loan's integral for `F + lam / 2 I`."""
    n = F.shape[0]
    _, K = van_loan(F + 0.5 * lam * np.eye(n), S, s)
    return math.exp(-lam * s) * K


def bernstein_matrix(n):
    """b = B p: the Bernstein coefficients on [0, 1] of the polynomial sum_m p_m sigma^m of degree n;
    min b <= p(sigma) <= max b on [0, 1], and p has at most as many roots in (0, 1) as b has sign changes."""
    B = np.zeros((n + 1, n + 1))
    for j in range(n + 1):
        for m in range(j + 1):
            B[j, m] = math.comb(j, m) / math.comb(n, m)
    return B


def shift_matrix(n, a, w):
    """q = S p: the coefficients of q(tau) = p(a + w tau)."""
    S = np.zeros((n + 1, n + 1))
    for m in range(n + 1):
        for k in range(m + 1):
            S[k, m] = math.comb(m, k) * a ** (m - k) * w**k
    return S


def series_terms(Mn, h) -> int:
    """Terms of the series of the flow over a step h: the smallest of TAYLOR_CHOICES with
    `(|M| h)^K / (K+1)! <= 1e-15`."""
    # in logarithms: (|M| h)^k overflows a Python float for a long sampling period (h = 1e300)
    x = Mn * h
    if x <= 0:
        return TAYLOR_CHOICES[0]
    lx = math.log(x)
    return next((k for k in TAYLOR_CHOICES if k * lx - math.lgamma(k + 2) <= math.log(1e-15)), TAYLOR_CHOICES[-1])


def state_series(M, AB, taylor):
    """Rows `Wt` with `(Wt z)` = the coefficients of `d(s) = sum_k s^k M^(k-1) [A1 B1] z / k!`."""
    Wt = []
    Mk = np.eye(M.shape[0])
    for k in range(1, taylor + 1):
        Wt.append((Mk @ AB).T / math.factorial(k))
        Mk = M @ Mk
    return np.hstack(Wt).T.copy()


def pack_upper(W):
    """`z' W z = w . (z_i z_j)_(i <= j)`: the packed upper triangle, off-diagonal entries doubled."""
    nz = W.shape[-1]
    iu, ju = np.triu_indices(nz)
    return W[..., iu, ju] * np.where(iu == ju, 1.0, 2.0)


COST_RTOL = 1e-13  # truncation of the cost's polynomial on a step, relative to the integrand's size


def input_held_flow(Ap, Bp):
    """`Fw = [[Ap, Bp], [0, 0]]`: between two transmissions the plant is driven by the held input, so
    `w = (xp, uhat)` flows on its own, `w' = Fw w` (the cost's integrand is a form of w alone)."""
    n, nu = Bp.shape
    Fw = np.zeros((n + nu, n + nu))
    Fw[:n, :n] = Ap
    Fw[:n, n:] = Bp
    return Fw


def cost_rows(Fw, Qw, h, degree):
    """Packed rows `c_m`, m = 0..degree (the trigger's degree: a static shape shared by every design of one
    size), with `int_0^(sigma h) w(r)' Qw w(r) dr = sigma sum_m sigma^m (c_m . ww)` (`ww` the packed products
    of `w`, `w(r) = expm(Fw r) w`); the bound `|rest| <= tail |w|^2` (|sigma| <= 1) and the smallest degree
    whose truncation is below COST_RTOL of the integrand's size (for the record)."""
    n = DEGREE_CHOICES[-1] + EXTRA_TERMS
    E = [np.eye(Fw.shape[0])]
    for k in range(1, n + 1):
        E.append(E[-1] @ Fw * (h / k))
    W = _forms(Qw, E)
    norms = np.array([np.linalg.norm(w, 2) for w in W])
    tail = np.array([2.0 * norms[m + 1 :].sum() for m in range(n + 1)])
    size = max(norms[0], 1e-300)
    d = next((m for m in range(2, degree + 1) if tail[m] <= COST_RTOL * size), degree)
    m = np.arange(degree + 1)
    rows = pack_upper(np.stack(W[: degree + 1])) * (h / (m + 1.0))[:, None]
    return rows, float(h * tail[degree]), d


def significant_rows(rows):
    """The leading rows of a figure's integral polynomial (`cost_rows`) that count in float64: rows past them sum (in
    absolute value) to at most eps / 8 of the first row's, so dropping them changes the integral over a piece by at
    most eps / 8 |c_0|_1 max|ww|, below float64's resolution of the first row's form at that `w` (not always below
    the rounding of the integral itself: where the form is near 0 at the piece's start the integral is much smaller).
    Rows that are exactly zero (a held signal's `|w|^2`, constant over a piece) are always dropped. At least one."""
    a = np.abs(np.asarray(rows, float)).sum(axis=1)
    tail = np.cumsum(a[::-1])[::-1]  # tail[m] = sum of the rows from m on
    k = 1
    while k < len(a) and tail[k] > np.finfo(float).eps / 8 * a[0]:
        k += 1
    return np.ascontiguousarray(rows[:k])


def van_loan(F, Qc, s):
    """`(expm(F s), K(s))` with `K(s) = int_0^s expm(F r)' Qc expm(F r) dr`, from one block exponential
    (Van Loan 1978): `expm([[-F', Qc], [0, F]] s) = [[., E12], [0, E22]]`, `E22 = expm(F s)`, `K = E22' E12`."""
    n = F.shape[0]
    blk = np.zeros((2 * n, 2 * n))
    blk[:n, :n] = -F.T
    blk[:n, n:] = Qc
    blk[n:, n:] = F
    E = expm(blk * s)
    E22 = E[n:, n:]
    K = E22.T @ E[:n, n:]
    return E22, 0.5 * (K + K.T)


def finite_horizon_gramian(A, Q, H):
    """`W(H) = int_0^H expm(A r)' Q expm(A r) dr`.

    For Hurwitz `A`: `W = P - expm(A H)' P expm(A H)` with `A' P + P A + Q = 0`, which stays well
    conditioned however long the horizon; otherwise Van Loan's block exponential."""
    ev = np.linalg.eigvals(A)
    if np.max(ev.real) < 0:
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
        E = expm(A * H)
        W = P - E.T @ P @ E
    else:
        _, W = van_loan(A, Q, H)
    return 0.5 * (W + W.T)


def delay_tables(F, Qc, G, mask, nx: int, d: float, T: float, Fw, Qw) -> dict:
    """What the kernel needs for a constant delay `d < T` (`jaxetc.channel`): with `z(t_k)` the state at a
    transmission (not reset), the update at `t_k + d` is `z+ = J_d z(t_k)`: `x` flowed for `d`, and the components
    of `e` the transmission resets (`mask`) set to `G (x(t_k + d) - x(t_k))`, the others flowed. Then
    - `delay_DT = exp(F (T - d)) J_d`: the dwell time in one product (in place of `Phi_T` after a delivered
      transmission);
    - `delay_J`, `delay_K = K(d)` (Van Loan): the update and the cost over `[t_k, t_k + d]`, for the probes;
    - `delay_dwell_row`: the cost over `[t_k + d, t_k + T]` as a form of `w = Cw z` at `t_k + T` (as
      `cost_dwell_row` over the whole dwell time), the cost over `[t_k, t_k + d]` being `z(t_k)' K(d) z(t_k)`;
    - `delay_Kp`: the cost over `[t_k, t_k + T]` as a form of `z(t_k)`, `K(d) + J_d' K(T - d) J_d` (a sampled rule's
      period, `T = h`)."""
    Phi_d, K_d = van_loan(F, Qc, d)
    m = np.asarray(mask, float)[nx:]
    J = np.array(Phi_d, float)
    dx = Phi_d[:nx] - np.eye(nx, F.shape[0])  # x(t_k + d) - x(t_k)
    J[nx:] = (1.0 - m)[:, None] * Phi_d[nx:] + m[:, None] * (G @ dx)
    Ts = T - d
    Einv = expm(-Fw * Ts)
    row = pack_upper(Einv.T @ van_loan(Fw, Qw, Ts)[1] @ Einv)
    DT, Kp = delayed_piece(F, Qc, J, d, T)
    return {
        "delay_DT": DT,
        "delay_Kp": Kp,
        "delay_J": J,
        "delay_K": pack_upper(K_d),
        "delay_dwell_row": row,
        "delay_d": np.float64(d),
    }


def delayed_piece(F, Qc, J, d: float, r: float):
    """The flow and the cost over `[0, r]`, `r >= d`, from the state at a transmission whose delayed update `J`
    (`delay_tables`) comes at `d`: `(exp(F (r - d)) J, K(d) + J' K(r - d) J)`, the cost packed (`pack_upper`)."""
    K_d = van_loan(F, Qc, d)[1]
    Phi_r, K_r = van_loan(F, Qc, r - d)
    return Phi_r @ J, pack_upper(K_d + J.T @ K_r @ J)
