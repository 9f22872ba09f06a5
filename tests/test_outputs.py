"""Outputs against races: what another program puts at an output path while a run is under way is never
removed or overwritten, a second jaxetc process is refused at once, and long names are handled before work.

The races are made deterministic by doing the other program's step just before jaxetc's last step (a
wrapper around the commit or the save), and the second process is a real one holding the lock.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from jaxetc import outputs
from jaxetc.document import Design

from .helpers import cli, refused

EVAL = ["--samples", "8", "--horizon", "0.5", "--quiet"]


def _before(monkeypatch, cls, name, action):
    """Run `action(self, *args)` just before `cls.name` does its work."""
    orig = getattr(cls, name)

    def wrapped(self, *args, **kw):
        action(self, *args)
        return orig(self, *args, **kw)

    monkeypatch.setattr(cls, name, wrapped)


def test_a_folder_that_appears_at_evaluate_out_is_left_alone(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ev"

    def someone_else(od):
        out.mkdir()
        (out / "thesis.tex").write_text("mine")

    _before(monkeypatch, outputs.OutputDir, "commit", someone_else)
    line = refused(capsys, "evaluate", "paper-21b", *EVAL, "--out", out, match="jaxetc did not write")
    assert "kept in" in line and "changed while this run was under way" in line
    assert sorted(os.listdir(out)) == ["thesis.tex"] and (out / "thesis.tex").read_text() == "mine"
    staging = tmp_path / ".ev.jaxetc-partial"
    assert (staging / "summary.json").is_file() and (staging / "per_ic.csv").is_file()  # nothing computed is lost
    # once the path is free, the same command finishes from what was kept
    (out / "thesis.tex").rename(tmp_path / "thesis.tex")
    out.rmdir()
    monkeypatch.undo()
    rc, _, _ = cli(capsys, "evaluate", "paper-21b", *EVAL, "--out", out)
    assert rc == 0 and (out / "summary.json").is_file() and not staging.exists()


def test_a_folder_filled_between_the_check_and_the_exchange_is_put_back(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    od = outputs.OutputDir(out, ["a.txt"], False)
    outputs.write_text(od.path("a.txt"), "result\n")
    out.mkdir()  # an empty folder passes the last check ...
    orig = outputs._exchange

    def racing_exchange(a, b):  # ... and another program fills it just before the exchange
        (b / "data.bin").write_text("theirs")
        return orig(a, b)

    monkeypatch.setattr(outputs, "_exchange", racing_exchange)
    with pytest.raises(outputs.InputError, match="replaced by another program.*kept in"):
        od.commit()
    assert os.listdir(out) == ["data.bin"] and (out / "data.bin").read_text() == "theirs"
    assert (od.staging / "a.txt").read_text() == "result\n"
    outputs.release_outputs()


def test_an_empty_folder_made_meanwhile_is_replaced(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ev"
    _before(monkeypatch, outputs.OutputDir, "commit", lambda od: out.mkdir())
    rc, _, _ = cli(capsys, "evaluate", "paper-21b", *EVAL, "--out", out)
    assert rc == 0 and (out / "summary.json").is_file() and (out / outputs.MARK).is_file()


def test_a_file_created_at_design_out_meanwhile_is_not_overwritten(tmp_path, monkeypatch, capsys):
    out = tmp_path / "d.json"
    _before(monkeypatch, Design, "save", lambda d, path, *a: out.write_text("theirs"))
    line = refused(
        capsys,
        "design",
        "donkers2012",
        "--weights",
        "1,0,0,1e4",
        "--out",
        out,
        match="created by another program while this run was under way",
    )
    assert out.read_text() == "theirs"
    kept = Path(line.rsplit("kept in ", 1)[1])
    assert kept.parent == tmp_path and '"controller"' in kept.read_text()  # the result, not lost
    # with --force the user said that the path may be replaced
    rc, _, _ = cli(capsys, "design", "donkers2012", "--weights", "1,0,0,1e4", "--out", out, "--force")
    assert rc == 0 and '"controller"' in out.read_text()


HOLDER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from jaxetc.outputs import lock_output
    lock_output(Path(sys.argv[1]), "--out", True)
    print("locked", flush=True)
    sys.stdin.read()
""")


@pytest.fixture
def held(tmp_path):
    """Another jaxetc process holding the lock of a path until the test ends."""
    procs = []

    def hold(path):
        p = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        procs.append(p)
        assert p.stdout.readline().strip() == "locked"
        return p

    yield hold
    for p in procs:
        p.kill()
        p.wait()


def test_a_second_process_is_refused_force_or_not(tmp_path, capsys, held):
    out = tmp_path / "same"
    p = held(out)
    for extra in ([], ["--force"]):
        refused(
            capsys,
            "evaluate",
            "paper-21b",
            *EVAL,
            "--out",
            out,
            *extra,
            match=rf"another jaxetc process \(pid {p.pid}\)",
        )
    f = tmp_path / "d.json"
    held(f)
    refused(capsys, "design", "donkers2012", "--out", f, "--force", match="another jaxetc process")
    assert not f.exists() and not out.exists()
    p.kill()
    p.wait()  # the lock goes with its process, killed or not
    rc, _, _ = cli(capsys, "evaluate", "paper-21b", *EVAL, "--out", out)
    assert rc == 0 and (out / "summary.json").is_file()


def test_no_lock_file_is_left_behind(tmp_path, capsys):
    rc, _, _ = cli(capsys, "evaluate", "paper-21b", *EVAL, "--out", tmp_path / "ev")
    assert rc == 0 and sorted(os.listdir(tmp_path)) == ["ev"]
    refused(capsys, "evaluate", "paper-21b", *EVAL, "--out", tmp_path / "ev")  # exists: needs --force
    assert sorted(os.listdir(tmp_path)) == ["ev"] and not outputs._LOCKS


def test_long_names(tmp_path, capsys):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    legal = "d" * (limit - 5) + ".json"  # the longest legal name: its temporary and lock siblings are hashed
    rc, _, err = cli(capsys, "emulate", "donkers2012", "--controller", "paper-21b", "--out", tmp_path / legal)
    assert rc == 0, err
    assert (tmp_path / legal).is_file() and os.listdir(tmp_path) == [legal]
    folder = "e" * limit
    rc, _, err = cli(capsys, "evaluate", "paper-21b", *EVAL, "--out", tmp_path / folder)
    assert rc == 0, err
    assert (tmp_path / folder / "summary.json").is_file()
    t0 = time.perf_counter()
    refused(
        capsys, "design", "donkers2012", "--out", tmp_path / ("x" * (limit + 45)), match=rf"bytes long.*at most {limit}"
    )
    assert time.perf_counter() - t0 < 5  # refused before the solve (the solve is what takes time)
    refused(capsys, "evaluate", "paper-21b", *EVAL, "--out", tmp_path / ("y" * (limit + 1)), match="bytes long")


def test_a_mount_point_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    out = tmp_path / "mnt"
    out.mkdir()
    real = os.path.ismount
    monkeypatch.setattr(os.path, "ismount", lambda p: Path(p) == out or real(p))
    refused(capsys, "evaluate", "paper-21b", *EVAL, "--out", out, match="mount point")
    assert not (tmp_path / ".mnt.jaxetc-partial").exists()


def test_an_interrupted_evaluate_says_how_to_resume_and_the_rerun_says_what_it_kept(tmp_path, monkeypatch, capsys):
    from jaxetc.stats import driver

    real, calls = driver.run_chunk, []

    def interrupted(spec, i, on_progress=None):
        calls.append(i)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(spec, i, on_progress)

    monkeypatch.setattr(driver, "run_chunk", interrupted)
    argv = [
        "evaluate",
        "paper-21b",
        "--samples",
        "48",
        "--chunk-size",
        "16",
        "--horizon",
        "0.5",
        "--quiet",
        "--out",
        tmp_path / "ev",
    ]
    rc, _, err = cli(capsys, *argv)
    assert rc == 130 and "interrupted; the finished chunks are kept in" in err and "rerun the same command" in err
    monkeypatch.setattr(driver, "run_chunk", real)
    rc, out, _ = cli(capsys, *argv)
    assert rc == 0 and "resumed: 1 of 3 chunks kept" in out
    rc, out, _ = cli(capsys, *argv[:-2], "--json")
    assert '"computed_samples": 48' in out
