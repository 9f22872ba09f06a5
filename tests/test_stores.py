"""What jaxetc keeps on disk is checked before it is trusted: a chunk of a chunk store carries its index, sizes,
its run's key and a checksum, and a kernel cache entry a checksum and its argument types; a bad one is recomputed
and said in one line, never merged or run (a chunk copied over another's place had made a resumed run report
100 of 1600 conditions, exit 0; a bit flip in the cache had made every later run fail)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxetc

KW = dict(samples=48, chunk_size=16, horizon=0.5, seed=5)


@pytest.fixture
def stored(tmp_path):
    store = tmp_path / "chunks"
    first = jaxetc.monte_carlo("paper-21b", store=store, **KW)
    return store, first


def _flip(path: Path, at: int = -40):
    data = bytearray(path.read_bytes())
    data[at] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["copied", "flipped", "truncated", "foreign"])
def test_a_bad_chunk_is_recomputed_and_said(stored, capsys, tmp_path, damage):
    store, first = stored
    c0, c1 = store / "chunk_000000.npz", store / "chunk_000001.npz"
    if damage == "copied":
        shutil.copy(c0, c1)  # chunk 0 in chunk 1's place
    elif damage == "flipped":  # one value changed, the rest of the file as saved (its checksum no longer matches)
        with np.load(c1) as f:
            arrays = dict(f)
        arrays["rows.t_first"] = arrays["rows.t_first"].copy()
        arrays["rows.t_first"][3] = np.nextafter(arrays["rows.t_first"][3], np.inf)
        with open(c1, "wb") as f:
            np.savez(f, **arrays)
    elif damage == "truncated":
        c1.write_bytes(c1.read_bytes()[:100])
    else:  # a valid chunk of another run (another seed), in this store
        other = jaxetc.monte_carlo("paper-21b", store=tmp_path / "other", **{**KW, "seed": 6})
        assert other != first
        shutil.copy(tmp_path / "other" / "chunk_000001.npz", c1)
    capsys.readouterr()
    again = jaxetc.monte_carlo("paper-21b", store=store, **KW)
    err = capsys.readouterr().err
    assert "jaxetc: note: the chunk store" in err and "chunk 1 recomputed" in err
    assert again.samples == 48 and again == first and again.meta["resumed_chunks"] == 2


def test_intact_chunks_are_kept_silently(stored, capsys):
    store, first = stored
    capsys.readouterr()
    again = jaxetc.monte_carlo("paper-21b", store=store, **KW)
    assert again == first and again.meta["resumed_chunks"] == 3 and "note" not in capsys.readouterr().err


RUN = "import jaxetc; r = jaxetc.monte_carlo('paper-21b', samples=16, horizon=0.3, seed=1); print(repr(r.tau_avg))"


def _run(cache):
    env = {**os.environ, "JAXETC_CACHE_DIR": str(cache)}
    p = subprocess.run([sys.executable, "-c", RUN], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout.strip(), p.stderr


# a flipped entry in the default run; a foreign one (the same recompute path, 34 s more) behind the marker
@pytest.mark.parametrize("damage", ["flipped", pytest.param("foreign", marks=pytest.mark.slow)])
def test_a_bad_kernel_cache_entry_is_exported_again(tmp_path, damage):
    cache = tmp_path / "cache"
    tau, _ = _run(cache)
    step = next((cache / "export").glob("step-*.bin"))
    fin = next((cache / "export").glob("finish-*.bin"))
    if damage == "flipped":
        _flip(step, at=len(step.read_bytes()) // 2)
    else:  # a valid module, but not this one (the finish at the step's key)
        shutil.copy(fin, step)
    tau2, err = _run(cache)
    assert tau2 == tau and "jaxetc: note: the kernel cache entry" in err
    tau3, err = _run(cache)  # repaired: silent again
    assert tau3 == tau and "note" not in err
    assert np.isfinite(float(tau))
