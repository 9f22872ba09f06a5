"""Outputs: atomic files and folders, devices, FIFOs, directories and links, --force, the umask (issue 9);
and races: what another program puts at an output path while a run is under
way is never removed or overwritten, a second jaxetc process is refused at once, and long names are handled before
work; a sweep does not write into another command's output folder.

The races are made deterministic by doing the other program's step just before jaxetc's last step (a
wrapper around the commit or the save), and the second process is a real one holding the lock.
"""

from __future__ import annotations

import hashlib
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from jaxetc import outputs
from jaxetc.document import Design

from .helpers import cli, refused, strict_json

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


# ------------------------------------------------------------------------------------------------
# 4. outputs


def _tree(root):
    """Every path under `root` with its kind, mode, size and content hash (links as their target)."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        st = os.lstat(p)
        if stat.S_ISLNK(st.st_mode):
            out[str(p)] = ("link", os.readlink(p))
        elif stat.S_ISREG(st.st_mode):
            out[str(p)] = ("file", st.st_mode, hashlib.sha256(p.read_bytes()).hexdigest())
        else:
            out[str(p)] = (stat.S_IFMT(st.st_mode), st.st_mode)
    return out


def _targets(tmp):
    os.mkfifo(tmp / "fifo")
    (tmp / "dir").mkdir()
    (tmp / "file.txt").write_text("keep me")
    os.symlink("/dev/null", tmp / "to_null")
    return tmp


FILE_OPTIONS = [
    ["design", "donkers2012", "--out"],
    ["emulate", "donkers2012", "--controller", "paper-21a", "--out"],
    ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--plot"],
    ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--csv"],
    ["tune", "paper-21a", "--samples", "4", "--eps1-grid", "rel:1:1:1", "--out"],
    ["tune", "paper-21a", "--samples", "4", "--eps1-grid", "rel:1:1:1", "--plot"],
]


@pytest.mark.parametrize("argv", FILE_OPTIONS)
def test_only_regular_files_are_replaced(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(_targets(tmp_path))
    before = _tree(tmp_path)
    for target, match in (
        ("/dev/null", "where jaxetc creates or replaces nothing"),
        ("fifo", "not a regular file"),
        ("dir", "is a directory"),
        ("dir/", "a directory path"),
        ("", "empty string"),
        ("nodir/x", "does not exist"),
        ("to_null", "/dev"),
        ("file.txt", "exists already"),
    ):
        for force in ([], ["--force"]):
            if target == "file.txt" and force:
                continue
            refused(capsys, *argv, target, *force, match=match)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "paper-21a", "--samples", "4", "--horizon", "0.1", "--quiet", "--out"],
        ["sweep", "donkers2012", "--weights", "1,1,1,1", "--samples", "4", "--horizon", "0.1", "--quiet", "--out"],
    ],
)
def test_output_folders_refuse_what_is_not_theirs(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(_targets(tmp_path))
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    before = _tree(tmp_path)
    for target, match in (
        ("/dev/null", r"/dev"),
        ("fifo", "not a directory"),
        ("file.txt", "not a directory"),
        ("", "empty string"),
        ("nodir/x", "does not exist"),
        ("foreign", "did not write"),
    ):
        refused(capsys, *argv, target, "--force", match=match)
    assert _tree(tmp_path) == before


def test_an_output_folder_of_another_command_is_not_replaced_without_force(tmp_path, capsys):
    """`evaluate --out` commits its set by swapping the folder whole: a sweep's folder (jaxetc's, but holding
    none of evaluate's names) was replaced, its results deleted, without --force."""
    d = tmp_path / "S"
    d.mkdir()
    (d / ".jaxetc.json").write_text('{"jaxetc": "output folder", "command": "sweep"}\n')
    (d / "sweep.csv").write_text("point\n")
    before = _tree(tmp_path)
    refused(
        capsys,
        "evaluate",
        "paper-21a",
        "--samples",
        "4",
        "--horizon",
        "0.1",
        "--quiet",
        "--out",
        d,
        match=r"already holds sweep\.csv; pass --force",
    )
    assert _tree(tmp_path) == before


def test_sweep_does_not_write_into_another_commands_folder(tmp_path, capsys):
    from .helpers import cli

    out = tmp_path / "ev"
    rc, _, _ = cli(capsys, "evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet", "--out", out)
    assert rc == 0
    import os

    before = sorted(os.listdir(out))
    refused(
        capsys,
        "sweep",
        "donkers2012",
        "--weights",
        "1,0,0,1e4",
        "--samples",
        "8",
        "--out",
        out,
        match=r"holds another command's results .*--force",
    )
    assert sorted(os.listdir(out)) == before


def test_the_current_folder_is_not_an_output_folder(tmp_path, monkeypatch, capsys):
    """`evaluate --out .` ran the whole evaluation, then failed to swap the folder it was in ("Device or resource
    busy") and left `..jaxetc-partial` behind."""
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    for target in (".", "./", "..", tmp_path / "here"):
        refused(
            capsys,
            "evaluate",
            "paper-21a",
            "--samples",
            "4",
            "--horizon",
            "0.1",
            "--quiet",
            "--out",
            target,
            match="is the current folder or one above it",
        )
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["here"]


@pytest.mark.slow
def test_a_link_is_written_through_not_replaced(tmp_path, capsys):
    """A rename onto a symbolic link replaces the link: `--csv /dev/stdout --force` turned /dev/stdout into a
    regular file. The file a link names is written, and the link stays."""
    target = tmp_path / "real.csv"
    target.write_text("old")
    os.symlink(target, tmp_path / "link.csv")
    refused(
        capsys,
        "simulate",
        "paper-21a",
        "--z0",
        "1,0,0,0,0,0",
        "--horizon",
        "0.1",
        "--csv",
        tmp_path / "link.csv",
        match="real.csv exists already",
    )
    rc, out, err = cli(
        capsys,
        "simulate",
        "paper-21a",
        "--z0",
        "1,0,0,0,0,0",
        "--horizon",
        "0.1",
        "--csv",
        tmp_path / "link.csv",
        "--force",
    )
    assert rc == 0, err
    assert os.path.islink(tmp_path / "link.csv") and target.read_text().startswith("t,transmission")
    # a linked output folder: the link stays, the set lands in its target
    (tmp_path / "realdir").mkdir()
    os.symlink(tmp_path / "realdir", tmp_path / "linkdir")
    for force in ([], ["--force"]):
        rc, out, err = cli(
            capsys,
            "evaluate",
            "paper-21a",
            "--samples",
            "4",
            "--horizon",
            "0.1",
            "--quiet",
            "--out",
            tmp_path / "linkdir",
            *force,
        )
        assert rc == 0, err
        assert os.path.islink(tmp_path / "linkdir") and (tmp_path / "realdir" / "summary.json").is_file()
    assert not list(tmp_path.glob(".*jaxetc*"))


def test_force_checks_the_path_actually_written(tmp_path, capsys):
    (tmp_path / "t_tune.png").write_text("old plot")
    refused(
        capsys,
        "tune",
        "paper-21a",
        "--samples",
        "4",
        "--eps1-grid",
        "rel:1:1:1",
        "--out",
        tmp_path / "t.json",
        match=r"--plot: .*t_tune\.png exists already",
    )
    assert not (tmp_path / "t.json").exists()
    rc, out, err = cli(
        capsys, "simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1", "--plot", tmp_path / "fig"
    )
    assert rc == 0, err
    assert (tmp_path / "fig").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # exactly the path given, a PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig", "t_tune.png"]


def test_outputs_keep_the_umask_mode(tmp_path, capsys):
    old = os.umask(0o027)
    try:
        assert (
            cli(
                capsys,
                "simulate",
                "paper-21a",
                "--z0",
                "1,0,0,0,0,0",
                "--horizon",
                "0.1",
                "--csv",
                tmp_path / "c.csv",
                "--plot",
                tmp_path / "p.png",
            )[0]
            == 0
        )
        assert (
            cli(
                capsys,
                "evaluate",
                "paper-21a",
                "--samples",
                "4",
                "--horizon",
                "0.1",
                "--quiet",
                "--out",
                tmp_path / "ev",
            )[0]
            == 0
        )
    finally:
        os.umask(old)
    for p in [tmp_path / "c.csv", tmp_path / "p.png", *(tmp_path / "ev").iterdir()]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o640, p


def test_an_interrupted_write_leaves_the_old_file(tmp_path):
    from jaxetc import outputs

    f = tmp_path / "x.json"
    f.write_text("old")

    def half(fh):
        fh.write(b"new, half of it")
        raise KeyboardInterrupt

    for path in (f, tmp_path / "new.json"):
        with pytest.raises(KeyboardInterrupt):
            outputs._atomic(path, half)
    assert f.read_text() == "old" and not (tmp_path / "new.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]  # no temporary file left


@pytest.mark.slow
def test_a_killed_evaluate_keeps_the_old_set_and_resumes(tmp_path, monkeypatch, capsys):
    args = ["evaluate", "paper-21a", "--horizon", "2", "--out", "ev", "--quiet"]
    monkeypatch.chdir(tmp_path)
    if True:
        assert cli(capsys, *args[:-3], "--samples", "8", "--out", "ev", "--quiet")[0] == 0
        old = _tree(tmp_path / "ev")
        big = args + ["--samples", "3000", "--chunk-size", "500", "--force"]
        p = subprocess.Popen(
            [sys.executable, "-m", "jaxetc", *big], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        chunks = tmp_path / ".ev.jaxetc-partial" / "chunks"
        t0 = time.time()
        while time.time() - t0 < 120 and not list(chunks.glob("chunk_*.npz")) and p.poll() is None:
            time.sleep(0.05)
        p.kill()
        p.wait()
        assert p.returncode == -signal.SIGKILL
        assert _tree(tmp_path / "ev") == old  # the old set, whole
        done = len(list(chunks.glob("chunk_*.npz")))
        assert done >= 1
        rc, out, err = cli(capsys, *big, "--json")
        s = strict_json(out)
        assert rc == 0 and s["samples"] == 3000 and s["resumed_chunks"] >= done
        assert not (tmp_path / ".ev.jaxetc-partial").exists()
        assert len((tmp_path / "ev" / "per_ic.csv").read_text().splitlines()) == 3001
