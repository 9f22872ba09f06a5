"""Everything jaxetc writes goes through here: whole files or nothing, never a device replaced.

- `check_output_file(path, force, what)`: before any work, refuse what could not or must not be
  written: an empty path, a path ending in `/`, a missing directory, an existing directory, device
  or FIFO, anything in /dev, /proc or /sys, and an existing regular file unless `force`. A symbolic
  link is written through (its target is checked and replaced; the link stays).
- `write_text`, `write_bytes`, `save_figure`: through a temporary file in the same directory and a
  rename (a kill leaves the old file or the new one; the temporary file is removed on any exception,
  Ctrl-C and SIGTERM included). The new file gets the mode the umask gives (not mkstemp's 0600).
- `OutputDir`: a set of files written into a staging folder beside the target and swapped in whole
  (`renameat2(RENAME_EXCHANGE)` where the kernel has it), so that a reader sees the old set or the
  new one, never a mix. The staging folder is also where a resumable run keeps its finished chunks:
  a killed run leaves it, and a rerun with the same arguments picks it up.
- Exclusion: every output a command checks is locked for the rest of the command (`lock_output`: an
  `flock` on a sibling `.NAME.jaxetc-lock`), so that a second jaxetc process refuses at once to write the same
  file or folder, `--force` or not. The last step is atomic against what exists THEN: a file checked
  without `force` is created by a rename that must not replace (`renameat2(RENAME_NOREPLACE)`, else a hard
  link), and a folder is swapped in only over a folder jaxetc wrote (its `.jaxetc.json`) or an empty one:
  whatever another program put at the path while the run was under way is left as it is, the results are
  kept in the staging folder or temporary file, and the message says where. jaxetc never removes a folder
  that lacks its mark.
- Names of the sibling files (temporary, staging, lock) keep within the file system's name limit: a long
  name gets a short hashed sibling instead (`_sibling`); a name over the limit is refused before any work.
- `dumps`: JSON with `null` for NaN and infinities (`NaN` is not JSON).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "check_output_file",
    "write_text",
    "write_bytes",
    "save_figure",
    "OutputDir",
    "dumps",
    "jsonable",
    "read_json",
    "lock_output",
    "release_outputs",
]

MARK = ".jaxetc.json"  # written into every output folder jaxetc owns


def cache_dir() -> Path | None:
    """The folder of jaxetc's caches (JAX's compilation cache, the exported kernels, the guarantee's Lyapunov
    matrices): `$JAXETC_CACHE_DIR`, else `$XDG_CACHE_HOME/jaxetc/jax`, else `~/.cache/jaxetc/jax`; None with
    `JAXETC_NO_CACHE=1`. Nothing read from it is trusted: it only saves work that is checked again."""
    if os.environ.get("JAXETC_NO_CACHE"):
        return None
    if os.environ.get("JAXETC_CACHE_DIR"):
        return Path(os.environ["JAXETC_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxetc" / "jax"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_SPECIAL = ("/dev/", "/proc/", "/sys/")
_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _name_max(parent: Path) -> int:
    try:
        return int(os.pathconf(parent if str(parent) else ".", "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _check_name(p: Path, what: str) -> None:
    """A name the file system can hold, refused before any work (not after a solve)."""
    limit = _name_max(p.parent if str(p.parent) else Path("."))
    n = len(os.fsencode(p.name))
    if n > limit:
        raise InputError(
            f"{what}: the name {p.name[:40]}... is {n} bytes long; this file system allows at most {limit}"
        )


def _sibling(p: Path, tag: str) -> Path:
    """The hidden sibling `.NAME.TAG` of `p`, or `.jaxetc-HASH.TAG` where that would exceed the name limit (a
    legal name of 250 characters must not be refused for the suffix jaxetc adds)."""
    name = f".{p.name}.{tag}"
    if len(os.fsencode(name)) + 16 > _name_max(p.parent if str(p.parent) else Path(".")):  # + mkstemp's random part
        name = f".jaxetc-{hashlib.sha1(os.fsencode(p.name)).hexdigest()[:16]}.{tag}"
    return p.parent / name


# --------------------------------------------------------------------------------------------
# exclusion of other jaxetc processes

_LOCKS: dict[str, tuple[int, Path, bool]] = {}  # real path -> (fd, lock file, overwrite allowed)


def _key(p: Path) -> str:
    return os.path.join(os.path.realpath(p.parent if str(p.parent) else "."), p.name)


def lock_output(p: Path, what: str, overwrite: bool) -> None:
    """Hold an exclusive lock on the output `p` until `release_outputs` (or the process's end): a second jaxetc
    process that wants to write `p` is refused at once. `overwrite` is remembered: a path checked without
    `--force` is never replaced at the end, whatever the writer asks (a file created there meanwhile is kept)."""
    k = _key(p)
    if k in _LOCKS:
        fd, lp, ow = _LOCKS[k]
        _LOCKS[k] = (fd, lp, ow and overwrite)
        return
    lp = _sibling(p, "jaxetc-lock")
    for _ in range(8):
        try:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666 & ~_umask())
        except OSError as exc:
            raise InputError(
                f"{what}: cannot create files in {p.parent if str(p.parent) else '.'} ({exc.strerror})"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise InputError(
                f"{what}: another jaxetc process (pid {pid}) is writing {p}; wait for it to finish or "
                "choose another path"
            ) from None
        try:  # the lock file may have been removed and created again by its last holder: lock the one at the path
            same = os.stat(lp).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            _LOCKS[k] = (fd, lp, overwrite)
            return
        os.close(fd)
    raise InputError(f"{what}: could not lock {p} (its lock file {lp} keeps changing)")


def _overwrite_allowed(p: Path, overwrite: bool) -> bool:
    held = _LOCKS.get(_key(p))
    return overwrite and (held is None or held[2])


def _release(k: str) -> None:
    held = _LOCKS.pop(k, None)
    if held is not None:
        fd, lp, _ = held
        try:
            os.unlink(lp)  # while still locked: a process that opened the old file finds it gone and retries
        except OSError:
            pass
        os.close(fd)


def release_output(p: Path) -> None:
    _release(_key(p))


def release_outputs() -> None:
    """Release every output lock this process holds (the command is over)."""
    for k in list(_LOCKS):
        _release(k)


def _real_target(path, what: str) -> Path:
    """Where a write to `path` lands: the path itself, or the file a symbolic link names (a rename onto the
    link would replace the link, not write its file; `/dev/stdout` was replaced by a regular file that way).
    Paths in /dev (but /dev/shm), /proc and /sys, given or reached through links, are refused: nothing there is
    a file jaxetc may create or replace."""
    p = Path(path)
    for q in {os.path.abspath(p), os.path.realpath(p)}:
        if (q + "/").startswith(_SPECIAL) and not q.startswith("/dev/shm/"):
            raise InputError(
                f"{what}: {path} is in /{q.split('/')[1]}, where jaxetc creates or replaces nothing (devices, "
                "terminals, pipes); give the path of a file"
            )
    if os.path.islink(p):
        return Path(os.path.realpath(p))
    return p


def check_output_file(path, force: bool, what: str = "--out") -> Path:
    """The path of an output file, checked before any work is done (a symbolic link: its target's)."""
    if path is None or str(path) == "":
        raise InputError(f"{what}: expected a file path, got an empty string")
    text = str(path)
    if text.endswith(os.sep) or text.endswith("/"):
        raise InputError(f"{what}: expected a file path, got a directory path {text!r}")
    p = _real_target(text, what)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{what}: the directory {parent} does not exist")
    _check_name(p, what)
    _check_existing(p, what, force, "pass --force to overwrite it")
    lock_output(p, what, force)
    _check_existing(p, what, force, "pass --force to overwrite it")  # again, now that no jaxetc process can create it
    return p


def _check_existing(p: Path, what: str, overwrite: bool, hint: str = "refusing to overwrite it") -> None:
    """What may be replaced at `p`: nothing, or a regular file when `overwrite`."""
    if os.path.lexists(p):
        st = os.stat(p) if p.exists() else os.lstat(p)
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"{what}: {p} is a directory, expected a file path")
        if not stat.S_ISREG(st.st_mode):
            raise InputError(
                f"{what}: {p} exists and is not a regular file (a device, FIFO or socket); refusing to replace it"
            )
        if not overwrite:
            raise InputError(f"{what}: {p} exists already; {hint}")


def _rename_noreplace(src: str, dst: Path) -> None:
    """Rename `src` to `dst` unless `dst` exists (FileExistsError): atomic against a file created meanwhile."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(str(dst)), _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(dst))
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
            raise OSError(err, os.strerror(err), str(dst))
    os.link(src, dst)  # fails if dst exists; where neither works, the caller's OSError says so
    os.unlink(src)


def _atomic(path, write, overwrite: bool = True) -> None:
    path = _real_target(path, str(path))
    checked = _key(path) in _LOCKS  # checked free before the work: what is there now appeared during the run
    overwrite = _overwrite_allowed(path, overwrite)
    _check_existing(path, "output file", overwrite or checked)  # a directory, a device: never replaced
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: the directory {parent} does not exist")
    side = _sibling(path, "")
    fd, tmp_name = tempfile.mkstemp(prefix=side.name, suffix=".jaxetc-tmp", dir=parent)
    tmp: str | None = tmp_name
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp creates 0600; a written file keeps the umask's mode
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp_name, path)
        else:
            try:
                _rename_noreplace(tmp_name, path)
            except FileExistsError:
                kept, tmp = tmp_name, None
                raise InputError(
                    f"{path} was created by another program while this run was under way; it is left "
                    f"as it is, and this run's result is kept in {kept}"
                ) from None
    except BaseException:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        raise
    release_output(path)


def write_bytes(path, data: bytes, overwrite: bool = True) -> None:
    _atomic(path, lambda f: f.write(data), overwrite)


def write_text(path, text: str, overwrite: bool = True) -> None:
    write_bytes(path, text.encode(), overwrite)


def save_figure(fig, path, dpi: int = 120, overwrite: bool = True) -> None:
    """Save a matplotlib figure to exactly `path` (the format from its suffix, PNG when it has none
    that matplotlib knows), through a temporary file, and close it."""
    import matplotlib.pyplot as plt

    suffix = Path(path).suffix.lower().lstrip(".")
    fmt = suffix if suffix in fig.canvas.get_supported_filetypes() else "png"
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=fmt, dpi=dpi)
    finally:
        plt.close(fig)
    write_bytes(path, buf.getvalue(), overwrite)


def jsonable(o):
    """Plain JSON values: NumPy scalars and arrays converted, NaN and infinities as None."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        o = float(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def dumps(obj, indent=None) -> str:
    return json.dumps(jsonable(obj), indent=indent, allow_nan=False)


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list) -> dict:
    """An object of a JSON document, refused where it gives a key twice (Python's json keeps the last, silently)."""
    seen: dict = {}
    for k, v in pairs:
        if k in seen:
            raise _DuplicateKey(k)
        seen[k] = v
    return seen


def read_json(path, what: str) -> dict:
    """A JSON object from a file, or a one-line InputError naming `what` (a key given twice in one object is
    refused: which of the two was meant is not known)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what}: no such file {path}")
    if p.is_dir():
        raise InputError(f"{what}: {path} is a directory, expected a JSON file")
    try:
        size = p.stat().st_size
        if size > 64 * 2**20:
            raise InputError(f"{what}: {path} is {size / 2**20:.0f} MiB, too large for a jaxetc document")
        with open(p, "rb") as f:
            d = json.loads(f.read().decode("utf-8"), object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise InputError(
            f"{what}: {path} gives the key {exc.args[0]!r} twice in one object; give each field once"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise InputError(f"{what}: {path} is not valid JSON ({type(exc).__name__}: {str(exc)[:80]})") from None
    except OSError as exc:
        raise InputError(f"{what}: cannot read {path} ({exc.strerror})") from None
    if not isinstance(d, dict):
        raise InputError(f"{what}: {path} must hold a JSON object")
    return d


# --------------------------------------------------------------------------------------------
# output folders


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where that is not available."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(str(a)), _AT_FDCWD, os.fsencode(str(b)), _RENAME_EXCHANGE)
    return rc == 0


class OutputDir:
    """A set of result files for a folder that jaxetc owns, committed whole.

    `OutputDir(target, names, force, key)` checks the target before any work: it must be a folder
    jaxetc wrote (it holds `.jaxetc.json`), or empty, or absent; a folder that already holds files (one of
    `names`, or another command's: the commit replaces the folder whole) needs `force`. Files are written
    into `staging` (a sibling folder `.NAME.jaxetc-partial`) and `commit()` swaps it in. `key` identifies the arguments of a resumable run: a staging folder
    left by a killed run with the same key is reused (its chunks are kept), one with another key is
    refused unless `force`, which discards it.
    """

    @staticmethod
    def check(target, names, force: bool, what: str = "--out") -> Path:
        """The checks of the target folder, creating nothing (call it before any work); returns the folder
        (the one a symbolic link names: the swap must not replace the link)."""
        if target is None or str(target) == "":
            raise InputError(f"{what}: expected a directory path, got an empty string")
        t = Path(str(target).rstrip("/") or "/")
        if os.path.islink(t) or (os.path.abspath(t) + "/").startswith(_SPECIAL):
            t = _real_target(t, what)
        here = os.path.realpath(os.getcwd())
        real = os.path.realpath(t)
        if here == real or here.startswith(real.rstrip("/") + "/"):
            # the swap of the committed set would move the folder this process (and the user's shell) is in
            raise InputError(
                f"{what}: {target} is the current folder or one above it; give the name of a folder for the results"
            )
        if not t.parent.is_dir():
            raise InputError(f"{what}: the directory {t.parent} does not exist")
        _check_name(t, what)
        OutputDir._check_contents(t, names, force, what)
        lock_output(t, what, force)
        OutputDir._check_contents(t, names, force, what)  # again, now that no other jaxetc process can write it
        return t

    @staticmethod
    def _check_contents(t: Path, names, force: bool, what: str) -> None:
        if os.path.lexists(t) and not t.is_dir():
            raise InputError(f"{what}: {t} exists and is not a directory")
        if t.is_dir():
            if os.path.ismount(t):
                raise InputError(
                    f"{what}: {t} is a mount point; the results are swapped in whole, give a folder inside it"
                )
            entries = [e for e in os.listdir(t)]
            if entries and MARK not in entries:
                raise InputError(f"{what}: {t} holds files jaxetc did not write; choose a new or empty folder")
            # the new set replaces the folder whole: whatever it holds (another command's results too) needs --force
            clash = [n for n in names if (t / n).exists()] + sorted(e for e in entries if e != MARK and e not in names)
            if clash and not force:
                shown = ", ".join(clash[:5]) + (f" and {len(clash) - 5} more" if len(clash) > 5 else "")
                raise InputError(f"{what}: {t} already holds {shown}; pass --force to overwrite")

    def __init__(self, target, names, force: bool, key: dict | None = None, what: str = "--out"):
        self.target = t = self.check(target, names, force, what)
        self.what, self.names, self.force = what, list(names), force
        self.staging = _sibling(t, "jaxetc-partial")
        self.key = key or {}
        mark = self.staging / MARK
        if self.staging.exists():
            old = None
            try:
                old = json.loads(mark.read_text()).get("key")
            except (OSError, ValueError):
                pass
            if old != jsonable(self.key):
                if not force:
                    raise InputError(
                        f"{what}: {self.staging} holds an unfinished run with other arguments; "
                        "rerun with those, or pass --force to discard it"
                    )
                shutil.rmtree(self.staging)
        self.resumed = self.staging.exists()
        self.staging.mkdir(exist_ok=True)
        write_text(mark, dumps({"jaxetc": "output folder", "key": self.key}, indent=2) + "\n")

    def path(self, name: str) -> Path:
        return self.staging / name

    def discard(self) -> None:
        """Remove the staging folder of a run refused after it was set up, when it holds no finished chunk (a
        refused run changes nothing on disk); one with chunks, of this run or an earlier one, is kept."""
        chunks = self.staging / "chunks"
        if chunks.is_dir() and any(p.name.startswith("chunk_") for p in chunks.iterdir()):
            return
        shutil.rmtree(self.staging, ignore_errors=True)

    def commit(self, drop=("chunks",)) -> Path:
        """Swap the staging folder in as the target, atomically against what is at the target NOW: nothing
        (a rename that does not replace), a folder jaxetc wrote (exchanged, then the old set removed) or an empty
        folder. Anything else that appeared there while the run was under way is left untouched and the
        results stay in the staging folder (InputError saying so). The lock is released."""
        for d in drop:
            p = self.staging / d
            if p.exists():
                shutil.rmtree(p)
        write_text(self.staging / MARK, dumps({"jaxetc": "output folder", "key": self.key}, indent=2) + "\n")
        t = self.target
        kept = (
            f"; this run's results are kept in {self.staging} (rerun the same command once the path is free, "
            "or move them)"
        )
        try:
            self._check_contents(t, self.names, self.force, self.what)
        except InputError as exc:
            raise InputError(f"{exc} (it changed while this run was under way){kept}") from None
        if not os.path.lexists(t):
            try:
                _rename_noreplace(str(self.staging), t)
            except FileExistsError:
                raise InputError(
                    f"{self.what}: {t} was created by another program while this run was under way; "
                    f"it is left as it is{kept}"
                ) from None
        elif _exchange(self.staging, t):
            old = self.staging  # now holds what was at the target
            if (old / MARK).exists():
                shutil.rmtree(old)
            else:
                try:
                    os.rmdir(old)  # an empty folder
                except OSError:  # replaced between the check and the exchange: put it back
                    _exchange(self.staging, t)
                    raise InputError(
                        f"{self.what}: {t} was replaced by another program while this run was under "
                        f"way; it is left as it is{kept}"
                    ) from None
        else:  # no atomic exchange here: move the old set aside first
            old = _sibling(t, "jaxetc-old")
            if old.exists():
                shutil.rmtree(old)
            os.rename(t, old)
            os.rename(self.staging, t)
            if (old / MARK).exists():
                shutil.rmtree(old)
            else:
                os.rmdir(old)
        release_output(t)
        return t
