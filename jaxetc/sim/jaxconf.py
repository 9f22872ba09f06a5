"""JAX's configuration for jaxetc, applied by one explicit call (`configure`, idempotent) before the first
simulation, never on import:

- float64 (`jax_enable_x64`); kernels may still run in float32 (`dtype="float32"`);
- one XLA host device per CPU core (of this process's affinity), so that Monte Carlo batches are sharded over all cores; this has to
  be set (`XLA_FLAGS`) before JAX starts its CPU backend (its first array or `jax.devices()`; importing JAX
  does not start it, and cvxpy imports JAX), so it does not apply when the caller used JAX first (XLA reads
  the variable no more; setting it then changes nothing but the environment of the processes started later);
  `JAXETC_NO_HOST_DEVICES=1` keeps JAX's default (one device);
- JAX's persistent compilation cache in a per-user folder, so that a repeated run does not compile its
  kernels again: `$JAXETC_CACHE_DIR`, else `$XDG_CACHE_HOME/jaxetc/jax`, else `~/.cache/jaxetc/jax`.
  `JAXETC_NO_CACHE=1` turns it off.
"""

from __future__ import annotations

import os
import re
import sys

from ..outputs import cache_dir  # where every cache of jaxetc lives

__all__ = ["configure", "devices", "cache_dir", "cores", "xla_flags", "worker_cores", "pin_process", "DEVICE_FLAG"]

_DONE = {"configured": False}

DEVICE_FLAG = "--xla_force_host_platform_device_count"


def _affinity() -> list[int] | None:
    """The CPU cores this process may run on (which a container or `taskset` restricts), None where the
    system does not say (not Linux)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def cores() -> int:
    """How many CPU cores this process may run on (`os.cpu_count()` counts the machine's)."""
    mine = _affinity()
    return max(1, len(mine)) if mine is not None else os.cpu_count() or 1


def xla_flags(devices: int | None) -> str:
    """This process's `XLA_FLAGS` with its host device count replaced by `devices` (None: removed), for a
    worker process to start with."""
    flags = re.sub(DEVICE_FLAG + r"=\d+", "", os.environ.get("XLA_FLAGS", "")).strip()
    return f"{flags} {DEVICE_FLAG}={devices}".strip() if devices is not None else flags


_CHECKED = "JAXETC_XLA_FLAGS_CHECKED"  # the XLA_FLAGS a parent process has already had XLA accept


def check_xla_flags() -> None:
    """`XLA_FLAGS` that XLA would abort on (its fatal log, 93 lines for a device count of 'abc') are refused in one
    line before XLA starts: the device count must be a positive integer, and other flags are tried once in a
    child process (about a second, only where the environment sets flags of its own)."""
    import subprocess

    from ..errors import InputError

    flags = os.environ.get("XLA_FLAGS", "").strip()
    if not flags or os.environ.get(_CHECKED) == flags:
        return
    for m in re.finditer(re.escape(DEVICE_FLAG) + r"(=(\S*))?", flags):
        v = m.group(2)
        if v is None or not re.fullmatch(r"[0-9]+", v) or int(v) < 1:
            raise InputError(f"XLA_FLAGS: {DEVICE_FLAG} expects a positive integer, got {v!r}")
    others = [f for f in flags.split() if not f.startswith(DEVICE_FLAG)]
    if others:
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        try:
            p = subprocess.run(
                [sys.executable, "-c", "import jax; jax.devices()"],
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
            )
        except (OSError, subprocess.SubprocessError):
            return  # nothing learnt: XLA decides
        if p.returncode != 0:
            lines = [ln.strip() for ln in p.stderr.splitlines() if ln.strip()]
            why = next((ln for ln in lines if "flag" in ln.lower()), lines[-1] if lines else f"exit {p.returncode}")
            raise InputError(f"XLA_FLAGS: XLA does not start with {' '.join(others)!r} ({why[:200]})")
    os.environ[_CHECKED] = flags


MIN_ADDRESS_SPACE = 3 << 30  # bytes: XLA's threads and allocator reserve address space (a small run needs ~1.8 GiB)


def check_address_space() -> None:
    """An address-space limit (`ulimit -v`) below MIN_ADDRESS_SPACE is refused in one line before XLA starts: under
    it XLA aborts (`std::bad_alloc` at 1 GiB, `pthread_create failed` at 1.5 GiB), which no handler can catch."""
    try:
        import resource
    except ImportError:  # not on this platform
        return
    soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY and soft < MIN_ADDRESS_SPACE:
        from ..errors import InputError

        raise InputError(
            f"ulimit -v: the address-space limit is {soft / 2**30:.2g} GiB; the simulator (XLA) needs at least "
            f"{MIN_ADDRESS_SPACE / 2**30:.0f} GiB of address space (not of memory): raise it (ulimit -v unlimited)"
        )


def configure() -> None:
    """Configure JAX for jaxetc, once (later calls return at once); see the module's docstring. Refuses in one line
    an address-space limit or `XLA_FLAGS` that XLA would abort on."""
    if _DONE["configured"]:
        return
    check_address_space()
    check_xla_flags()
    if not os.environ.get("JAXETC_NO_HOST_DEVICES"):
        if DEVICE_FLAG not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {DEVICE_FLAG}={cores()}").strip()
    import jax

    jax.config.update("jax_enable_x64", True)
    d = cache_dir()
    if d is not None:
        try:
            d.mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", str(d))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        except (OSError, AttributeError):  # a read-only home, an older JAX: run without the cache
            pass
    _DONE["configured"] = True


def worker_cores(index: int, workers: int) -> set[int] | None:
    """The CPU cores of local worker `index` of `workers` (this process's cores split into equal disjoint
    sets), or None where they cannot be split (more workers than cores, or `JAXETC_NO_PIN=1`)."""
    cores = _affinity()
    if cores is None or os.environ.get("JAXETC_NO_PIN") or workers < 1 or workers > len(cores):
        return None
    k = len(cores) // workers
    return set(cores[index % workers * k :][:k])


def pin_process(cores: set[int] | None) -> None:
    """Keep every thread of this process (and the threads it starts later, which inherit it) on `cores`.

    Why: XLA's CPU runtime spreads one device's work over a pool of one thread per core, so two worker
    processes side by side on two cores run four busy threads that migrate between cores; two workers pinned
    to a core each (with one XLA host device) ran 1e5 conditions in 14.5-14.9 s, unpinned in 20.9-21.1 s
    (in one Dask run, alternating; README "Scaling out: a Dask cluster")."""
    if not cores:
        return
    for t in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ():
        try:
            os.sched_setaffinity(int(t), cores)
        except (OSError, ValueError):  # a thread that ended meanwhile
            pass
    try:
        os.sched_setaffinity(0, cores)
    except OSError:
        pass


def devices() -> list:
    """`jax.devices()` (JAX configured first, `configure`), or a one-line error where the backend JAX was told to use
    is not here (`JAX_PLATFORMS=cuda` without a GPU had ended in "unexpected AssertionError")."""
    configure()
    import jax

    from ..errors import InputError

    try:
        return jax.devices()
    except (RuntimeError, AssertionError, ValueError) as exc:
        plat = os.environ.get("JAX_PLATFORMS")
        what = f"JAX_PLATFORMS={plat!r}" if plat else "JAX"
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise InputError(
            f"{what}: JAX cannot start that backend here ({first}); unset it or name one this machine has"
        ) from None
