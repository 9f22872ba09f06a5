"""`HybridSystem`: the one NumPy -> JAX crossing. Everything the kernel needs, computed once on the host.

The hybrid model (5)-(6) of the paper: `z = (x, e)`, `z' = F z` with `F = [[A1, B1], [A2, B2]]`
between transmissions (propagated exactly with matrix exponentials, never an ODE integrator), `e+ = 0`
at a transmission (for the decentralised rule, the transmitting node's part of `e`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import channel, checks, environment, rules
from ..document import Design, load_design
from ..errors import InputError
from ..model import closed_loop
from ..rules import Memory, Rule
from . import tables
from .tables import N_SUB

__all__ = ["HybridSystem", "cost_form", "MAX_SIGNAL_RATE"]

MAX_FLOW_NORM = 1e100  # the largest norm of the flow matrix whose series' tables stay within float64
MAX_SIGNAL_RATE = environment.MAX_SIGNAL_RATE  # rad/s: the fastest sine or low-pass (refused with the spec)


def cost_form(design: Design, nz: int, Q=None, R=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The integrand of the control cost as a quadratic form of `z = (x, e)`: `xp' Q xp + uhat' R uhat`, `uhat`
    the input the plant receives (held between transmissions: `Cc xc + e_u`, or `K (y + e_y)` for a static gain,
    `ClosedLoop.Cu`). Defaults: `Q = I`, `R = 0`, or the design document's `cost`."""
    plant = design.plant
    cl = closed_loop(plant, design.controller)
    n, nu = plant.n, plant.nu
    base = design.cost or {}
    Q = checks.psd_matrix(base.get("Q", 1.0) if Q is None else Q, "cost Q", n)
    R = checks.psd_matrix(base.get("R", 0.0) if R is None else R, "cost R", nu)
    Sx = np.zeros((n, nz))
    Sx[:, :n] = np.eye(n)
    Su = cl.Cu
    Qc = Sx.T @ Q @ Sx + Su.T @ R @ Su
    return 0.5 * (Qc + Qc.T), Q, R


@dataclasses.dataclass(frozen=True, eq=False)
class HybridSystem:
    """The simulator's inputs for one design and scheme.

    Static (shape-defining, compiled into the kernel): `nz`, `kind`, `taylor`, `degree`, the number of
    nodes. Traced (a sweep over designs of one size does not recompile): every matrix and threshold in
    `params`.
    """

    kind: str  # the rule's kind (jaxetc.rules)
    rule: Rule
    nx: int
    ny: int
    nu: int
    T: float
    h: float
    params: dict  # name -> np.ndarray, the traced inputs of the kernel
    taylor: int = 14
    degree: int = 12
    design: Design = None  # type: ignore[assignment]  # always set by from_design; a default keeps the fields' order
    cost_Q: np.ndarray = None  # type: ignore[assignment]
    cost_R: np.ndarray = None  # type: ignore[assignment]
    memory: Memory | None = None  # a dynamic rule's internal variable (rules.Memory)
    loss: channel.Loss | None = None  # lost packets (jaxetc.channel); None: every packet arrives
    delay: float | None = None  # a constant delay between a transmission and the update of the held values (s)
    env: environment.Environment | None = None  # a disturbance and measurement noise (jaxetc.environment)
    aug: environment.Augmented | None = None  # the loop's flow with the environment's states (env only)
    # env only: the figure `bursts` counts the inter-transmission times below this (s; sim.accumulators.Bursts)
    burst_below: float = environment.BURST_BELOW

    @property
    def nz(self) -> int:
        """The size of an initial condition `(x, e)`."""
        return self.nx + self.ny + self.nu

    @property
    def na(self) -> int:
        """The environment's states carried by the kernel after `(x, e)` (0 without one)."""
        return 0 if self.aug is None else self.aug.na

    @property
    def nk(self) -> int:
        """The size of the kernel's state: `(x, e)`, then the environment's states."""
        return self.nz + self.na

    @property
    def homogeneous(self) -> bool:
        # a disturbance or a noise has its own size: the state is not renormalised
        return self.rule.homogeneous and self.env is None

    @property
    def sampled(self) -> bool:
        """The rule is checked at sampling instants `k h` (`h` its period)."""
        return self.rule.sampled

    @property
    def kernel_sampled(self) -> bool:
        """The kernel's body of the sampled rules (one period per iteration); under a disturbance or noise a sampled
        rule runs in the environment's body instead, which checks it at the ends of its pieces."""
        return self.rule.sampled and self.env is None

    @property
    def n_nodes(self) -> int:
        return int(self.params["Q"].shape[0])

    @property
    def n_mem(self) -> int:
        """Internal variables of the rule carried by each lane (a dynamic rule: one per node)."""
        return 0 if self.memory is None else self.n_nodes

    def queue_rows(self, zn: np.ndarray, norm2: np.ndarray, gids=None, seed: int = 0) -> np.ndarray:
        """The kernel's queue: the renormalised initial states `zn` (N, nz); for a dynamic rule its `eta(0)` in the
        same scale (`eta0 / |z(0)|^2`, `norm2` the squares of the factors); with lost packets the keys of the
        conditions `gids` (their indices in the run) for `seed` (`jaxetc.channel`), as extra columns."""
        gids = np.arange(zn.shape[0]) if gids is None else gids
        if (
            self.env is not None and self.aug is not None
        ):  # the environment's states at t = 0 (its first draws), e as the trigger reads it
            keys = channel.condition_key_array(seed, gids)
            zn = environment.initial_states(self.aug, self.env, zn, keys, self.nz)
        cols = [zn]
        if self.memory is not None:
            cols.append(np.full((zn.shape[0], self.n_mem), self.memory.eta0) / np.asarray(norm2, float)[:, None])
        if self.keyed:
            cols.append(channel.condition_keys(seed, gids))
        return zn if len(cols) == 1 else np.concatenate(cols, axis=1)

    @property
    def keyed(self) -> bool:
        """Each lane carries its condition's key (lost packets, or the environment's draws)."""
        return (self.loss is not None and self.loss.active) or self.env is not None

    def reset_mask(self) -> np.ndarray:
        m = self.rule.reset_mask(self.nx, self.ny, self.nu)
        if self.na:  # a transmission leaves the environment's states alone
            m = np.hstack([m, np.zeros((m.shape[0], self.na))])
        return m

    def steps_for(self, horizon: float) -> float:
        """An upper estimate of the iterations one condition takes over `horizon` (float: may be huge)."""
        base = horizon / float(self.params["h"])  # the tables' step (a sampled rule's period but under a signal)
        if self.sampled and self.env is not None:  # pieces also end at the sampling instants
            base += horizon / self.h
        if self.delay is not None and self.env is not None:  # and at the update after each transmission
            base += horizon / (self.T if self.rule.uses_dwell else self.h)
        if self.rule.uses_dwell:
            base += 2 * horizon / max(self.T, 1e-300)
        if self.env is not None:  # a piece ends at every boundary of a held value
            for sig in (self.env.disturbance, self.env.noise):
                t = None if sig is None else sig.held
                if t is not None and t.random:
                    base += horizon / t.get("hold")
                elif t is not None:
                    base += 2
        return base

    def cost_continuous(
        self,
        z0: np.ndarray,
        horizon: float,
        queue: np.ndarray | None = None,
        devices: int = 1,
        timing: dict | None = None,
    ) -> np.ndarray:
        """The cost of the same controller from the same `x(0) = (xp, xc)(0)` with continuous feedback
        (`e = 0` throughout): `x(0)' W(H) x(0)`, `W` the finite-horizon Gramian of `A1` for
        `diag(Q, Cc' R Cc)` (`tables.finite_horizon_gramian`). With a disturbance or noise, the same loop driven by
        the same signals (the conditions' own draws: `queue`, the kernel's queue rows `queue_rows`, is needed then),
        `sim.baseline.continuous_cost`, on `devices` devices (its compile time added to `timing["compile_s"]`)."""
        if self.env is not None:
            if queue is None:
                raise ValueError("cost_continuous: a run under a disturbance or noise needs the queue rows")
            from . import baseline  # JAX, imported only here: this module stays NumPy

            return baseline.continuous_cost(self, queue, horizon, devices, timing)
        cl = closed_loop(self.design.plant, self.design.controller)
        n = self.design.plant.n
        Qx = np.zeros((self.nx, self.nx))
        Qx[:n, :n] = self.cost_Q
        if cl.static:  # uhat = K y with e = 0
            Cux = cl.Cu[:, : self.nx]
            Qx += Cux.T @ self.cost_R @ Cux
        else:  # uhat = Cc xc
            C = cl.Cu[:, n : self.nx]  # Cc, as closed_loop copied it
            Qx[n:, n:] = C.T @ self.cost_R @ C
        W = tables.finite_horizon_gramian(cl.A1, Qx, horizon)
        x0 = np.asarray(z0, float)[:, : self.nx]
        return np.einsum("ni,ij,nj->n", x0, W, x0)

    @classmethod
    def from_design(
        cls,
        design,
        mode: str | None = None,
        h: float | None = None,
        sigma=None,
        eps=None,
        T: float | None = None,
        cost_q=None,
        cost_r=None,
        loss=None,
        delay=None,
        env=None,
    ) -> HybridSystem:
        """Build the simulator's matrices for a design.

        - `mode`: a registered rule's kind (`jaxetc.rules`: `rule14`, `periodic`, `petc`, `decentralized`,
          `quadratic`, a user's). Default: the design's `trigger.kind`, else rule (14).
        - `h`: the step (continuous, decentralized) or the period (periodic, petc). Default for
          continuous: `min(H_PER_T T, 0.15 / lambda)`, `lambda` the largest modulus of the eigenvalues
          of `A1` and of the open-loop `diag(Ap, Ac)` (the flow's fastest time scale), and at most
          `1 / |diag(Ap, Ac)|`; decentralized: `min(0.05 / lambda, 1 / |diag(Ap, Ac)|)`; periodic: `T`.
          Continuous and decentralized: shortened (by factors 0.8) until the trigger's series is
          below 1e-15 of its size past degree DEGREE_CHOICES[-1]; a given `h` that needs it is refused.
        - `cost_q`, `cost_r`: the weights of the control cost (scalars times identity or matrices;
          default the design's `cost`, else `Q = I`, `R = 0`).
        - `loss`: lost packets, `jaxetc.channel.Loss` or `"P[:M]"` (default none).
        - `delay`: a constant delay `d` (seconds) between a transmission at `t_k` and the update of the held values
          at `t_k + d` with the values sampled at `t_k` (`e(t_k + d) = G (x(t_k + d) - x(t_k))`); `d` must be below
          the rule's dwell time (no transmission can come before the update). 0 or None: none (today's kernel).
        - `env`: a disturbance and measurement noise (`jaxetc.environment.Environment`, or None: the design
          document's `environment`, if any). The kernel's state is augmented with the signals' states; its pieces
          end at the held values' boundaries; the state is not renormalised.
        """
        loss = channel.parse_loss(loss)
        delay = channel.parse_delay(delay)
        design = load_design(design)
        if env is not None and not isinstance(env, environment.Environment):
            raise InputError(f"env: expected a jaxetc.environment.Environment, got {type(env).__name__}")
        if design.environment:  # the document's signals, each replaced by one given (a zero one included)
            doc_env = environment.parse_environment(doc=design.environment, explicit=True)
            assert doc_env is not None  # explicit: an Environment, active or not
            if env is None:
                env = doc_env
            else:
                env = environment.Environment(
                    doc_env.disturbance if env.disturbance is None else env.disturbance,
                    doc_env.noise if env.noise is None else env.noise,
                )
        # a zero signal removes the document's and is not simulated (its pieces would change nothing)
        if env is not None:
            env = environment.Environment(*(None if s is None or s.zero else s for s in (env.disturbance, env.noise)))
        if env is not None and not env.active:
            env = None
        tr = design.trigger_dict()  # the rule reads its parameters there (T, gamma, eps1 and its own)
        kind = rules.canonical(mode or tr.get("kind", rules.DEFAULT))
        if mode is not None and rules.canonical(tr.get("kind", rules.DEFAULT), "trigger.kind") != kind:
            tr = {}  # another rule than the document's: its parameters are not this one's
        scheme = rules.rule_for(kind, tr, sigma=sigma, eps=eps, h=h)
        if scheme.sampled and scheme.uses_dwell:  # a plug-in's (the built-in rules refuse T with h)
            raise InputError(
                f"trigger.kind: the rule {kind} is both sampled (a period h) and has a dwell time T; the simulator "
                "takes one of them (its sampled kernel has no dwell time)"
            )
        if design.lacks_gain_for(kind):
            raise InputError(
                f"--mode: the rule {kind} reads rule (14)'s gamma and eps1 from the design, and this design's trigger "
                f"({design.kind}) has none; emulate the controller for a rule (14) trigger first"
            )
        if loss is not None and loss.active and not (scheme.uses_dwell or scheme.sampled):
            raise InputError(
                f"--loss: the rule {kind} has neither a dwell time nor a sampling period, so a lost packet would be "
                "sent again at the same instant (the held values did not change); "
                + (
                    "give the rule a T or an h"
                    if rules.rule_class(kind).own_dwell
                    else "it takes neither: use a rule with one (rule14, periodic, petc, tabuada:T=...)"
                )
            )
        cl = closed_loop(design.plant, design.controller)
        scheme.check_loop(cl, "--mode" if mode is not None else "trigger")
        nx, ny, ne = cl.nx, cl.ny, cl.ne
        nu = ne - ny  # the inputs that cross the network (none for a static gain)
        F = cl.flow_matrix
        nz = nx + ne
        T_design = float(design.T if T is None else T)
        Tdw = T_design if scheme.uses_dwell else 0.0  # the dwell time the kernel applies
        h_src = "--h"
        if h is None:
            h, h_src = tr.get("h"), "trigger.h"
        user_h = h is not None
        Mopen = cl.Mopen  # diag(Ap, Ac): how x flows between transmissions
        with np.errstate(all="ignore"):
            lam = max(np.max(np.abs(np.linalg.eigvals(cl.A1))), np.max(np.abs(np.linalg.eigvals(Mopen))), 1e-12)
        if not math.isfinite(lam):
            raise InputError("design: the closed loop's matrices are too large to simulate (non-finite eigenvalues)")
        if h is None:
            h = scheme.default_step(design, T_design, lam)
        h = checks.positive_number(h, "--h", unit=" (seconds)")
        if scheme.uses_dwell and not (math.isfinite(Tdw) and Tdw > 0):
            raise InputError(f"trigger.T: expected a positive dwell time for the rule {kind}, got {Tdw}")
        if delay is not None:
            channel.check_delay(delay, kind, scheme.uses_dwell, scheme.sampled, h if scheme.sampled else Tdw)
        Qs, offsets = scheme.forms(design, cl, nz)
        mem = scheme.memory(design, cl, nz)
        aug = None
        if env is not None:
            E = design.plant.disturbance_input
            aug = environment.augment(cl, E, design.plant.n, env)
            rate = float(np.max(np.abs(aug.Sa), initial=0.0))
            if not (math.isfinite(rate) and rate <= MAX_SIGNAL_RATE):
                raise InputError(
                    f"--disturbance/--noise: a signal's rate ({rate:.3g} rad/s: a sine's 2 pi freq, a low-pass's "
                    f"2 pi cut-off) is beyond what the simulator follows (at most {MAX_SIGNAL_RATE:.0e} rad/s)"
                )
            holds = list(env.random_holds().values())
            if holds and not user_h and not scheme.sampled:
                # a piece ends at every boundary of a held value anyway: a step no longer than the shortest hold
                # (and a hair longer, so that t + h never ends a piece just short of a boundary) costs no piece
                # more, and the series and the trigger's polynomial need a lower degree over it
                h = min(h, min(holds) * (1.0 + 1e-9))
            # the trigger reads (x + Xv v, e) (jaxetc.environment.augment), the cost the true state
            Qs = [aug.Tm.T @ Q @ aug.Tm for Q in Qs]
            if mem is not None:
                mem = dataclasses.replace(mem, S=tuple(aug.Tm.T @ S_ @ aug.Tm for S_ in mem.S))
        if mem is not None and (scheme.sampled or not scheme.homogeneous or any(o != 0 for o in offsets)):
            raise InputError(
                f"trigger.kind: the rule {kind} has an internal variable; it must be checked "
                "continuously and be homogeneous (no offsets)"
            )
        Qc, cost_Q, cost_R = cost_form(design, nz, cost_q, cost_r)
        # the series of the flow inside a step needs |M| h <= 1
        G = cl.G
        M = Mopen  # = A1 + B1 G: x flows open-loop between transmissions
        if aug is not None:  # the flowing part is (x, a), the kernel's state (x, e, a)
            Qc = aug.Te.T @ Qc @ aug.Te
            F, M = aug.F, aug.Mf
            nz = nz + aug.na
        try:
            Mn = float(np.linalg.norm(M, 2))
        except np.linalg.LinAlgError:  # a signal's rate (a sine's freq, a low-pass's cut-off) or E beyond float64
            raise InputError(
                "--disturbance/--noise: the signals' time scale (a sine's freq, a low-pass's cut-off) or the plant's E "
                "is too large to simulate"
            ) from None
        if not Mn <= MAX_FLOW_NORM:  # its series' tables (squares of its powers) would leave float64
            raise InputError(
                ("--disturbance/--noise: with the plant's E, " if aug is not None else "design: ")
                + f"the loop's flow matrix has norm {Mn:.3g}, beyond what the simulator's tables hold in float64 "
                f"(at most {MAX_FLOW_NORM:.0e})"
            )
        period = h  # a sampled rule's period; under a signal its pieces are the series' steps, at most h long
        tabled = not scheme.sampled or aug is not None  # the flow's tables on a step h (the series' range)
        if scheme.sampled and aug is not None and Mn * h > 1.0:
            h = 1.0 / Mn
        elif not scheme.sampled and Mn * h > 1.0:
            if user_h:
                raise InputError(
                    f"--h: a step of {h:g} s is too long for the flow's time scale (at most {1.0 / Mn:.4g} s)"
                )
            h = 1.0 / Mn
        AB = np.hstack([cl.A1, cl.B1])
        R = np.vstack([np.eye(nx), G])  # z(s) = z(0) + R d(s)
        if aug is not None:
            AB, R = aug.AB, aug.R
        if tabled:
            # the trigger functions as polynomials in sigma = s / h on the step: the step is shortened
            # until the tail of their series past the largest degree is below 1e-15 of their size
            while True:
                if mem is None:
                    W, tail = tables.trigger_polynomials(Qs, M, AB, R, h)
                else:
                    W, tail, ex, ex_tail = tables.memory_polynomials(Qs, mem.S, mem.lam, mem.theta, M, AB, R, h)
                size = float(np.max(np.linalg.norm(W, 2, axis=(2, 3))))
                ok = [d for d in tables.DEGREE_CHOICES if np.max(tail[:, d]) <= 1e-15 * size]
                if ok:
                    degree = ok[0]
                    break
                if user_h and not scheme.sampled:
                    raise InputError(
                        f"--h: a step of {h:g} s is too long for the flow's time scale "
                        f"(the trigger's series needs more than {tables.DEGREE_CHOICES[-1]} terms)"
                    )
                h *= 0.8
                if h < 1e-300:
                    raise InputError("design: the flow's time scale is too short to simulate")
        else:  # not used by the sampled schemes' kernel, kept for a uniform set of inputs
            W, tail = tables.trigger_polynomials(Qs, M, AB, R, min(h, 1.0 / max(Mn, 1e-300)))
            degree = tables.DEGREE_CHOICES[0]
        W, tail = W[:, : degree + 1], tail[:, degree]
        taylor = tables.series_terms(Mn, h)
        iu, ju = np.triu_indices(nz)
        # p_q,m = za' W_q,m za and the Bernstein coefficients b_q = B p_q, both as one product with the
        # packed upper triangle of za za'
        Wsym = tables.pack_upper(W)  # (nn, D + 1, nsym)
        B = tables.bernstein_matrix(degree)
        BW = np.einsum("jm,qmk->qjk", B, Wsym)
        SB = np.stack([B @ tables.shift_matrix(degree, j / N_SUB, 1.0 / N_SUB) for j in range(N_SUB)])
        # rounding of the Bernstein coefficients, relative to |za|^2 and the unit roundoff
        rsum = np.max(np.sum(np.abs(BW), axis=2), axis=1)
        # the control cost: over a step, the integral of its integrand as a polynomial in sigma (not for
        # the sampled schemes, whose steps may exceed the series' range); over the dwell time and over a
        # sampling period, K(T) and K(h) exactly (Van Loan); the generator of Van Loan's block exponential
        # for the exact evaluation at the probes (H / 2, H)
        K_h = tables.van_loan(F, Qc, h)[1]
        K_T = tables.van_loan(F, Qc, Tdw)[1] if scheme.uses_dwell else np.zeros((nz, nz))
        Phi_h = tables.expm(F * h)
        Phi_T = tables.expm(F * Tdw) if scheme.uses_dwell else np.eye(nz)
        # the cost in the plant's own w = (xp, uhat), uhat = Cc xc + e_u (held between transmissions): its
        # integral over a piece of a step as a polynomial in sigma, and over the dwell time [ta - T, ta] as a
        # form of w at ta (Van Loan, exact)
        n_p, n_u = design.plant.n, design.plant.nu
        Fw = tables.input_held_flow(design.plant.A, design.plant.B)
        Qw = np.zeros((n_p + n_u, n_p + n_u))
        Qw[:n_p, :n_p] = cost_Q
        Qw[n_p:, n_p:] = cost_R
        Cw = np.zeros((n_p + n_u, nz))
        Cw[:n_p, :n_p] = np.eye(n_p)
        if aug is None:
            Cw[n_p:, :] = cl.Cu
        else:  # w = (xp, uhat, a): the plant is also driven by the disturbance, a flows on its own
            na = aug.na
            Cw = np.zeros((n_p + n_u + na, nz))
            Cw[:n_p, :n_p] = np.eye(n_p)
            Cw[n_p : n_p + n_u, :] = cl.Cu @ aug.Te
            Cw[n_p + n_u :, nz - na :] = np.eye(na)
            Fw = np.zeros((n_p + n_u + na,) * 2)
            Fw[: n_p + n_u, : n_p + n_u] = tables.input_held_flow(design.plant.A, design.plant.B)
            Fw[:n_p, n_p + n_u :] = design.plant.disturbance_input @ aug.Cw
            Fw[n_p + n_u :, n_p + n_u :] = aug.Sa
            Qw = np.zeros((n_p + n_u + na,) * 2)
            Qw[:n_p, :n_p] = cost_Q
            Qw[n_p : n_p + n_u, n_p : n_p + n_u] = cost_R
        c_rows, cost_tail, cost_degree_needed = tables.cost_rows(
            Fw, Qw, h if tabled else min(h, 1.0 / max(Mn, 1e-300)), degree
        )
        if scheme.uses_dwell:
            Einv = tables.expm(-Fw * Tdw)
            dwell_row = tables.pack_upper(Einv.T @ tables.van_loan(Fw, Qw, Tdw)[1] @ Einv)
        else:
            dwell_row = np.zeros(c_rows.shape[1])
        with np.errstate(all="ignore"):
            finite = all(np.all(np.isfinite(M_)) for M_ in (Phi_h, K_h, Phi_T, K_T, dwell_row, c_rows))
        if not finite:  # the flow over one step (a sampling period) or over the dwell time beyond float64
            what = (
                f"{h_src if user_h else '--h'}: the flow over a step of {h:.3g} s"
                if not scheme.uses_dwell or user_h
                else f"trigger.T: the flow over the dwell time T = {Tdw:.3g} s"
            )
            raise InputError(
                f"{what} overflows float64 (the closed loop's fastest mode is {lam:.3g} /s); a shorter one"
            )
        params = {
            "Phi_h": Phi_h,
            "Phi_T": Phi_T,
            "Q": np.stack(Qs),
            "off": np.asarray(offsets, float),
            "h": np.float64(h),  # the step of the tables (a sampled rule's period, but under a signal)
            "T": np.float64(Tdw),
            "Wt": tables.state_series(M, AB, taylor),
            "R": R,
            "WB": np.concatenate([Wsym.reshape(-1, iu.size), BW.reshape(-1, iu.size)]),
            "off_basis": np.stack([np.eye(1, degree + 1)[0], np.ones(degree + 1)]),  # where -off enters P and b
            "SB": SB,
            "tail": np.asarray(tail),
            "rsum": rsum,
            # control cost and decay rate
            "Cw": Cw,
            "cost_rows": c_rows,
            "cost_dwell_row": dwell_row,
            "cost_tail": np.float64(cost_tail),
            "cost_degree_needed": np.float64(cost_degree_needed),
            "K_T": tables.pack_upper(K_T),
            "K_h": tables.pack_upper(K_h),
            "F": F,
            "Qc": Qc,
        }
        if loss is not None and loss.active:
            params["loss_p"] = np.float64(loss.p)
        if delay is not None and aug is not None:  # the update is a piece's end (loop.env_body), no tables
            params["delay_d"] = np.float64(delay)
        elif delay is not None:
            if len(Qs) != 1:
                raise InputError(f"--delay: the rule {kind} has {len(Qs)} nodes; a delay is supported for one node")
            span = h if scheme.sampled else Tdw  # the update comes within the dwell time, or within the period
            params.update(tables.delay_tables(F, Qc, G, scheme.reset_mask(nx, ny, nu)[0], nx, delay, span, Fw, Qw))
        if aug is not None:
            params.update(_env_params(env, aug, Wsym, B, iu.size, degree, mem, Cw, Fw, h, n_p))
            params["cost_rows_env"] = tables.significant_rows(params["cost_rows"])  # the rows that count
            if scheme.sampled:  # the sampling instants k period, checked at the ends of the pieces (loop.env_body)
                params["period"] = np.float64(period)
        if mem is not None:
            exd = ex[: degree + 1]
            params.update(
                {
                    "mem_ex": exd,  # e^{-lam sigma h}: monomial and Bernstein coefficients, tail, rounding
                    "mem_exB": B @ exd,
                    "mem_tail": np.float64(ex_tail[degree]),
                    "mem_rsum": np.float64(np.sum(np.abs(B @ exd))),
                    "mem_decay_T": np.float64(math.exp(-mem.lam * Tdw)),
                    "mem_decay_h": np.float64(math.exp(-mem.lam * h)),
                    "mem_K": np.stack([tables.pack_upper(tables.filtered_gramian(F, S, mem.lam, h)) for S in mem.S]),
                    "mem_theta": np.float64(mem.theta),
                }
            )
        for k, v in params.items():
            if not np.all(np.isfinite(v)):
                raise InputError(f"design: the simulator's table {k} is not finite (matrices too large for float64)")
        return cls(
            kind=kind,
            rule=scheme,
            nx=nx,
            ny=ny,
            nu=nu,
            T=T_design,
            h=period if scheme.sampled else h,  # a sampled rule's period (its tables' step is params["h"])
            params=params,
            taylor=taylor,
            degree=degree,
            design=design,
            cost_Q=cost_Q,
            cost_R=cost_R,
            memory=mem,
            delay=delay,
            loss=loss if loss is not None and loss.active else None,
            env=env,
            aug=aug,
        )


def _env_params(env, aug, Wsym, B, nsym, degree, mem, Cw, Fw, h, n_p) -> dict:
    """The kernel's inputs for a disturbance or noise (`jaxetc.environment`): the trigger's monomial rows alone and
    the Bernstein matrix (a piece shorter than `h` rescales its polynomial, then takes its Bernstein coefficients);
    the held values' models; the rows of `int |xp|^2` and `int |w|^2` over a piece (the empirical L2 gain)."""
    out = {
        "WM": Wsym.reshape(-1, nsym),
        "Bmat": B,
        "rsum_m": np.max(np.sum(np.abs(Wsym), axis=2), axis=1),
    }
    for name, sig, idx, nd in (("w", env.disturbance, aug.w_idx, aug.nw), ("v", env.noise, aug.v_idx, aug.nv)):
        t = None if sig is None else sig.held
        if t is None:
            continue
        out[f"env_{name}_std"] = np.float64(t.get("std") if t.random else t.get("amp"))
        out[f"env_{name}_hold"] = np.float64(t.get("hold"))
        out[f"env_{name}_at"] = np.float64(t.get("at"))
        out[f"env_{name}_width"] = np.float64(t.get("width"))
        if name == "v":  # a change of a held v shifts e_y by -dv where v is the held value itself (no filter)
            out["env_v_cvh"] = np.array([aug.Cv[i, idx[i] - (aug.R.shape[0] - aug.na)] for i in range(nd)])
    if mem is not None:
        out["mem_lam"] = np.float64(mem.lam)
    nwv = Cw.shape[0]
    na = aug.na
    Qx = np.zeros((nwv, nwv))
    Qx[:n_p, :n_p] = np.eye(n_p)
    Qd = np.zeros((nwv, nwv))
    Qd[nwv - na :, nwv - na :] = aug.Cw.T @ aug.Cw
    # the figures' integrals under a signal, in the rows that count (`tables.significant_rows`: a held w's |w|^2 is one)
    out["l2x_rows"], out["l2w_rows"] = (
        tables.significant_rows(tables.cost_rows(Fw, Q_, h, degree)[0]) for Q_ in (Qx, Qd)
    )
    out["xp_row"] = tables.pack_upper(Qx)  # |xp|^2 as a form of the packed products of (xp, uhat, a)
    return out
