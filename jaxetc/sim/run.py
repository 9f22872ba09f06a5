"""Running the kernel: configuration, compilation (cached, ahead of time), devices, slices.

A batch of initial conditions is one launch: on `ndev` devices (`jax.pmap`, one XLA host device per
core, or the GPUs), each running `lanes` lanes over a queue of conditions. The launch runs in slices of
iterations (about `SLICE_S` seconds each), so that progress is reported from the first second and Ctrl-C
stops a run within a slice: the host checks for it between slices.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import checks
from ..errors import InputError
from . import jaxconf
from .loop import Cfg, make_kernel
from .system import HybridSystem

__all__ = ["make_cfg", "kernel_params", "default_max_steps", "sampling_instants", "compiled", "run_batch", "SLICE_S"]

SLICE_S = 0.5  # target wall time of one slice of iterations
_COMPILED: dict = {}


def make_cfg(
    system: HybridSystem,
    capacity: int,
    max_events: int,
    dtype: str,
    histogram: bool = False,
    lanes: int = 0,
    control: bool = True,
) -> Cfg:
    return Cfg(
        kind=system.kind,
        nz=system.nk,
        nx=system.nx,
        n_nodes=system.n_nodes,
        taylor=system.taylor,
        degree=system.degree,
        homogeneous=system.homogeneous,
        sampled=system.kernel_sampled,
        dwell=system.rule.uses_dwell,
        always=system.rule.always,
        memory=system.memory is not None,
        loss=system.loss is not None,
        delay=system.delay is not None and system.env is None,  # under a signal: env_delay (run._env_cfg)
        kmax=system.rule.forced_after if system.sampled else 0,
        loss_max=system.loss.m if system.loss is not None else 0,
        capacity=int(capacity),
        max_events=int(max_events),
        histogram=bool(histogram),
        control=bool(control),
        dtype=dtype,
        lanes=int(lanes),
        **_env_cfg(system),
    )


# the first piece of an iteration inside the dwell time (loop.dwell_boundary) where a held random value's hold is at
# most this many dwell times, or with a delay (whose update always falls inside the dwell time): it saves the
# iterations of the boundaries inside the dwell times (about T / hold of a transmission's) for about a third of an
# iteration's cost each time. Paired with it against without it on paper-21b (T = 0.0109 s), gauss:std=1 held
# 0.01 s (0.92 T): 1.24; 0.012 s (1.10 T): 1.02; 0.015 s (1.38 T): 0.92; 0.02 s (1.83 T): 0.89; 0.05 s: 0.92
PRE_HOLD = 1.2


def _env_cfg(system: HybridSystem) -> dict:
    """The static part of a disturbance and noise (`jaxetc.environment`): the held models and where they sit."""
    if system.env is None or system.aug is None:
        return {}
    from .. import environment

    out: dict = {
        "env": True,
        "env_ey": tuple(int(i) for i in system.aug.ey_idx),
        "env_sampled": system.sampled,
        "env_delay": system.delay is not None,
        "burst_below": float(system.burst_below),
    }
    j0 = [0, 0]
    T = float(system.params["T"]) if system.rule.uses_dwell else 0.0
    pre = False
    for k, (name, sig, idx) in enumerate(
        (("w", system.env.disturbance, system.aug.w_idx), ("v", system.env.noise, system.aug.v_idx))
    ):
        t = None if sig is None else sig.held
        if t is not None:
            out[f"env_{name}"] = t.kind
            out[f"env_{name}_idx"] = tuple(int(i) for i in idx)
            j0[k] = environment.first_interval(t)
            pre = pre or (t.random and t.get("hold") <= PRE_HOLD * T)
    out["env_j0"] = tuple(j0)
    out["env_pre"] = bool(T > 0 and (pre or system.delay is not None))
    return out


def kernel_params(system: HybridSystem, cfg: Cfg, horizon: float) -> dict:
    """The kernel's traced inputs: the system's tables, and what depends on the horizon (the sampled
    schemes' probes at H / 2 and H sit at one offset from a sampling instant for every lane)."""
    p = dict(system.params)
    p["reset"] = system.reset_mask()
    if cfg.sampled:
        from . import tables

        F, Qc = system.params["F"], system.params["Qc"]
        h = system.h
        kh = sampling_instants(h, 0.5 * horizon)
        p["Phi_half"] = tables.expm(F * max(0.5 * horizon - kh * h, 0.0))
        ke = sampling_instants(h, horizon)
        Phi_end, K_end = tables.van_loan(F, Qc, max(horizon - ke * h, 0.0))
        p["Phi_end"], p["K_end"] = Phi_end, tables.pack_upper(K_end)
        if system.delay is not None:  # the same offsets from a sample whose delayed update is due d after it
            d, J = system.delay, system.params["delay_J"]
            r = max(0.5 * horizon - kh * h, 0.0)
            p["delay_Phi_half"] = tables.expm(F * (r - d)) @ J if r >= d else p["Phi_half"]
            r = max(horizon - ke * h, 0.0)
            if r >= d:
                p["delay_Phi_end"], p["delay_K_end"] = tables.delayed_piece(F, Qc, J, d, r)
            else:
                p["delay_Phi_end"], p["delay_K_end"] = Phi_end, p["K_end"]
    # the loss probability stays float64 whatever the dtype: the kernel's draws are float64, compared with the same
    # p as the host's (jaxetc.channel.lost_mask)
    return {k: np.asarray(v, dtype="float64" if k == "loss_p" else cfg.dtype) for k, v in p.items()}


def sampling_instants(h: float, horizon: float) -> int:
    """The number of sampling instants `k h` (k >= 1) within `(0, horizon]`, with the float64 product
    the kernel forms."""
    k = int(math.floor(horizon / h))
    while k > 0 and k * h > horizon:
        k -= 1
    while (k + 1) * h <= horizon:
        k += 1
    return k


def default_max_steps(system: HybridSystem, horizon: float) -> int:
    """Iterations one condition may take: each pair of iterations advances a lane by at least min(T, h)
    unless it waits for the slow path's buffer. Refused beyond `checks.MAX_STEPS`."""
    est = system.steps_for(horizon)
    if not (math.isfinite(est) and est <= checks.MAX_STEPS):
        # a held random signal whose hold is the shortest time scale: a piece ends at each of its boundaries
        held = sorted((v, k) for k, v in system.env.random_holds().items()) if system.env is not None else []
        if held and held[0][0] <= min(system.h, system.T if system.rule.uses_dwell else math.inf):
            hold, name = held[0]
            raise InputError(
                f"--{name}: a hold of {hold:.3g} s ends a piece of the simulator every {hold:.3g} s, about {est:,.0f} "
                f"pieces per condition over {horizon:g} s; at most {checks.MAX_STEPS:,.0f} are allowed (a longer hold or "
                "a shorter horizon)"
            )
        raise InputError(
            f"horizon: {horizon:g} s is about {est:.3g} steps of the simulator per condition (step {system.h:.3g} s"
            + (f", dwell time {system.T:.3g} s" if system.rule.uses_dwell else "")
            + f"); at most {checks.MAX_STEPS:.0e} are allowed (a shorter horizon, or a larger --h)"
        )
    return int(4 * est + 1000)


_EXPORT_VERSION = 2  # 2: a checksum before the serialised module
_SOURCE_DIGEST: list = []


def _source_digest() -> str:
    """A digest of the simulator's own source: an exported module is only reused by the code that made it."""
    if not _SOURCE_DIGEST:
        import hashlib
        from pathlib import Path

        h = hashlib.sha256()
        here = Path(__file__).parent
        for f in sorted(here.glob("*.py")) + [here.parent / "checks.py"]:
            h.update(f.name.encode())
            h.update(f.read_bytes())
        _SOURCE_DIGEST.append(h.hexdigest())
    return _SOURCE_DIGEST[0]


def _register_pytrees(export) -> None:
    from .queue import Carry, Lanes

    for cls in (Lanes, Carry):
        try:
            export.register_namedtuple_serialization(cls, serialized_name=f"jaxetc.sim.loop.{cls.__name__}")
        except ValueError:  # registered already
            pass


def exported(name: str, cfg: Cfg, fn, args):
    """`fn` (one device's function) as the `call` of a `jax.export.Exported` for these argument shapes, kept
    in the compilation cache's folder (`jaxconf.cache_dir() / "export"`): a later process deserialises it
    instead of tracing and lowering `fn`; XLA then finds the compiled executable in JAX's persistent cache.
    The key holds the configuration, the shapes, the versions of JAX and of this code (`_source_digest`), the
    backend. Without a cache folder (`JAXETC_NO_CACHE=1`), without `flatbuffers`, or when anything about
    the file is wrong, `fn` itself (traced as before)."""
    import hashlib
    import os

    from . import jaxconf

    d = jaxconf.cache_dir()
    if d is None or os.environ.get("JAXETC_NO_EXPORT"):
        return fn
    try:
        import flatbuffers  # noqa: F401  (needed by Exported.serialize)
        from jax import export
    except ImportError:
        return fn
    avals = jax.tree_util.tree_map(lambda a: (tuple(a.shape), str(a.dtype)), args)
    key = repr(
        (
            _EXPORT_VERSION,
            name,
            cfg,
            jax.tree_util.tree_structure(args),
            avals,
            jax.__version__,
            jax.default_backend(),
            _source_digest(),
        )
    )
    path = d / "export" / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.bin"
    _register_pytrees(export)
    ex = None
    if path.is_file():
        ex = _read_exported(export, path, args)
        if ex is None:
            from ..progress import note

            note(f"the kernel cache entry {path} is damaged or not this kernel's; it is exported again")
    if ex is None:
        try:
            ex = export.export(jax.jit(fn))(*args)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            blob = ex.serialize()
            tmp.write_bytes(hashlib.sha256(blob).digest() + blob)
            os.replace(tmp, path)
        except Exception:  # not exportable here, or a read-only cache: trace as before
            return fn
    return ex.call


def _read_exported(export, path, args):
    """The exported module in `path` if it is intact (its checksum) and takes these arguments (a foreign but valid
    module at the key failed every run with a pytree error), else None."""
    import hashlib

    try:
        data = path.read_bytes()
        digest, blob = data[:32], data[32:]
        if hashlib.sha256(blob).digest() != digest:
            return None
        ex = export.deserialize(bytearray(blob))
        want = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in jax.tree_util.tree_leaves(args)]
        have = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in ex.in_avals]
        if ex.in_tree != jax.tree_util.tree_structure((tuple(args), {})) or want != have:
            return None
        return ex
    except Exception:  # unreadable, truncated, not a module
        return None


def compiled(cfg: Cfg, ndev: int, p: dict, z0, valid):
    """`(init, step, finish)` compiled ahead of time for these shapes, and the compile time
    (0 when they were compiled before in this process; JAX's persistent cache serves later processes)."""
    # the tables' shapes too: most follow from cfg, a figure's significant rows from the system's numbers
    key = (cfg, ndev, z0.shape, tuple(sorted((k, np.shape(v)) for k, v in p.items())))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    init, step, finish = make_kernel(cfg)
    f_step = lambda p, c, z, v, hz, ms, it, kl: step(p, c, z, v, hz, ms, it, kl)  # noqa: E731
    dt = cfg.dtype
    hz = jnp.asarray(1.0, dt)
    ms = jnp.asarray(1, jnp.int64)
    # the step and the finish, traced once and kept as exported modules (`exported`): a later process skips
    # their tracing and lowering (0.7 s of a repeated run's fixed overhead)
    one = (
        (lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype))
        if ndev > 1
        else (lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype))
    )
    z1, v1 = one(z0), one(valid)
    carry1 = jax.eval_shape(init, p, z1, v1)
    f_step = exported("step", cfg, f_step, (p, carry1, z1, v1, hz, ms, ms, ms))
    finish = exported("finish", cfg, finish, (p, carry1, z1, hz))
    if ndev > 1:
        j_init = jax.pmap(init, in_axes=(None, 0, 0))
        j_step = jax.pmap(f_step, in_axes=(None, 0, 0, 0, None, None, None, None), donate_argnums=(1,))
        j_fin = jax.pmap(finish, in_axes=(None, 0, 0, None))
    else:
        j_init, j_step = jax.jit(init), jax.jit(f_step, donate_argnums=(1,))
        j_fin = jax.jit(finish)
    carry = jax.eval_shape(j_init, p, z0, valid)
    c_init = j_init.lower(p, z0, valid).compile()
    c_step = j_step.lower(p, carry, z0, valid, hz, ms, ms, ms).compile()
    c_fin = j_fin.lower(p, carry, z0, hz).compile()
    exe = (c_init, c_step, c_fin)
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t0


def run_batch(
    system: HybridSystem,
    cfg: Cfg,
    z0: np.ndarray,
    valid: np.ndarray,
    horizon: float,
    max_steps: int,
    ndev: int,
    on_progress=None,
    p=None,
):
    """Run one launch: `z0` (ndev, per, nz) or (per, nz), already renormalised. Returns the kernel's
    outputs as NumPy arrays (per-condition arrays flattened over devices) and the compile time."""
    jaxconf.configure()  # once, before the first array (a no-op after that)
    if p is None:
        p = kernel_params(system, cfg, horizon)
    zj = jnp.asarray(z0.astype(cfg.dtype))
    vj = jnp.asarray(valid)
    (c_init, c_step, c_fin), compile_s = compiled(cfg, ndev, p, zj, vj)
    dt = cfg.dtype
    hz = jnp.asarray(horizon, dt)
    ms = jnp.asarray(max_steps, jnp.int64)
    kl = jnp.asarray(sampling_instants(system.h, horizon) if system.kernel_sampled else 0, jnp.int64)
    carry = c_init(p, zj, vj)
    n_slice, it_end = 64, 0
    while True:
        it_end += n_slice
        t0 = time.perf_counter()
        carry, more, fin = c_step(p, carry, zj, vj, hz, ms, jnp.asarray(it_end, jnp.int64), kl)
        more, fin = jax.device_get((more, fin))
        el = time.perf_counter() - t0
        if on_progress is not None:
            on_progress(int(np.sum(fin)))
        if not np.any(more):
            break
        n_slice = int(min(max(n_slice * SLICE_S / max(el, 1e-3), 16), 1 << 22))
    out = jax.device_get(c_fin(p, carry, zj, hz))
    per = {k: np.asarray(v).reshape((-1,) + np.asarray(v).shape[2 if ndev > 1 else 1 :]) for k, v in out["per"].items()}
    pooled = {k: np.asarray(v) for k, v in out["pooled"].items()}
    return {"per": per, "pooled": pooled, "iterations": int(np.max(out["iterations"]))}, compile_s
