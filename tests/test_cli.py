"""The command line as a process: Ctrl-C and SIGTERM stop a run within seconds with one line, progress from the
start, and no traceback nor panic reaches the user (solver panics, overflow, malformed files, the last resort of
`main`, warnings, a closed pipe). (Issue 9.) Its options: negative numbers are values, and --lanes is the option
(--chunk its former name, still accepted with a deprecation line).

The CLI runs in this process (`jaxetc.cli.main(argv)`, captured by capsys) except where a process is the point
(signals, a kill, memory limits, a closed pipe).
"""

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import jaxetc

from .helpers import cli, design_doc, refused, strict_json, write

U = np.finfo(float).eps / 2  # unit roundoff of float64
Z0 = [3.0, 1.0, -2.0, 5.0, 0.5, -1.0]


def _spawn(argv, cwd, env=None):
    env = {**os.environ, **(env or {})}
    return subprocess.Popen(
        [sys.executable, "-m", "jaxetc", *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )


def _wait_for(p, predicate, timeout):
    """Read the process's stderr until `predicate(text)` holds; return the text so far."""
    os.set_blocking(p.stderr.fileno(), False)
    text, t0 = b"", time.time()
    while time.time() - t0 < timeout and p.poll() is None:
        chunk = p.stderr.read()
        if chunk:
            text += chunk
            if predicate(text.decode(errors="replace")):
                break
        time.sleep(0.05)
    return text.decode(errors="replace")


def _children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _busy(pid):
    """Alive and not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _stop_and_check(p, sig, code, seen, children=()):
    t0 = time.time()
    p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail("did not stop within 30 s")
    took = time.time() - t0
    err = seen + err.decode(errors="replace")
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and "|" not in ln]
    assert p.returncode == code, (p.returncode, err[-2000:])
    assert took < 5.0, took
    # one line; an evaluate --out adds where its chunks are and that rerunning resumes
    assert [ln.split(";")[0] for ln in lines] == [
        "jaxetc: interrupted" if sig == signal.SIGINT else "jaxetc: terminated"
    ], err[-2000:]
    time.sleep(1.0)
    assert not [c for c in children if _busy(c)], "worker processes left running"


@pytest.mark.slow
@pytest.mark.parametrize("sig,code,when", [(signal.SIGINT, 130, "compiling"), (signal.SIGTERM, 143, "running")])
def test_signals_stop_an_evaluation_within_seconds(tmp_path, sig, code, when):
    """SIGINT while XLA compiles (a fresh compilation cache; it used to crash at exit with a segmentation fault),
    SIGTERM while the kernel runs: exit 130 / 143 within seconds, one line, nothing left behind."""
    fresh = {"JAXETC_CACHE_DIR": str(tmp_path / "cache")} if when == "compiling" else {}
    p = _spawn(["evaluate", "paper-21a", "--samples", "200000", "--horizon", "20", "--out", "ev"], tmp_path, env=fresh)
    running = re.compile(r"\|\s*(?!0\.00/)[\d.]+k?/200k")  # conditions done: the kernel runs
    seen = _wait_for(
        p,
        (lambda t: "compiling the kernel" in t) if when == "compiling" else (lambda t: running.search(t) is not None),
        120,
    )
    assert p.poll() is None, seen
    _stop_and_check(p, sig, code, seen)
    assert not (tmp_path / "ev").exists()  # the old set (none) is kept; the staging folder stays for a resume


def test_sigint_stops_a_sweep_and_its_workers(tmp_path):
    p = _spawn(
        [
            "sweep",
            "donkers2012",
            "--grid",
            "1,0,0,{1e-2..1e4:8}",
            "--samples",
            "200",
            "--horizon",
            "10",
            "--workers",
            "2",
            "--out",
            "sw",
        ],
        tmp_path,
    )
    t0, kids = time.time(), []
    seen = ""
    while time.time() - t0 < 60 and len(kids) < 2 and p.poll() is None:
        seen += _wait_for(p, lambda t: True, 0.5)
        kids = [c for c in _children(p.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text(errors="replace")]
    assert len(kids) == 2, seen
    time.sleep(2.0)  # the workers are busy with their first points
    _stop_and_check(p, signal.SIGINT, 130, seen, kids)


def test_signal_during_imports_is_held_then_raised(monkeypatch):
    """A signal that lands while jaxlib or cvxpy initialise is held and raised once the imports are done (an
    exception in the middle of a C extension's initialisation crashed the interpreter)."""
    import importlib

    from jaxetc import cli as C

    done = []

    def slow_import(name):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(100):  # bytecode runs: the handler would have fired in here
            time.sleep(0.001)
        done.append(name)

    monkeypatch.setattr(importlib, "import_module", slow_import)
    with pytest.raises(KeyboardInterrupt):
        C.shielded_import("a", "b")
    assert done == ["a", "b"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_signal_swallowed_by_a_gc_callback_is_delivered_again():
    """JAX registers a garbage-collector callback: a Ctrl-C whose handler runs inside it is "ignored" (printed
    as an unraisable exception, with a traceback, and the run went on). `main` delivers it again."""
    from jaxetc import cli as C

    class Unraisable:
        exc_value = KeyboardInterrupt()

    C._redeliver(Unraisable())
    with pytest.raises(KeyboardInterrupt):
        for _ in range(200):
            time.sleep(0.01)
    C._redeliver(type("U", (), {"exc_value": ValueError("x")})())  # anything else: nothing, silently


def test_interrupt_in_process_returns_130(monkeypatch, capsys):
    from jaxetc.cli import design as D

    def interrupted(a):
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "cmd_design", interrupted)
    rc, out, err = cli(capsys, "design", "donkers2012")
    assert rc == 130 and err.strip() == "jaxetc: interrupted"


def test_progress_from_the_start(capsys):
    rc, out, err = cli(capsys, "evaluate", "paper-21a", "--samples", "20", "--horizon", "0.2")
    assert rc == 0 and "compiling the kernel" in err and "20 conditions" in err


def test_a_status_is_cleared_when_the_bar_moves(capsys):
    """ "compiling the kernel" stayed on the bar for the whole first chunk (seconds to minutes of running)."""
    from jaxetc.progress import Progress

    bar = Progress(10, "x")
    bar.status("compiling the kernel")
    bar.update_to(0)  # a slice that finished no condition yet
    assert bar.bar.postfix == "compiling the kernel"
    bar.update_to(3)
    assert not bar.bar.postfix
    bar.close()
    assert "compiling the kernel" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# 3. tracebacks and panics


class PanicException(BaseException):
    """What a Rust panic in Clarabel arrives as (pyo3's PanicException derives from BaseException)."""


def test_solver_panic_is_a_one_line_error(monkeypatch, capsys):
    import cvxpy as cp

    def panic(self, *a, **k):
        raise PanicException("attempt to subtract with overflow\nnote: run with RUST_BACKTRACE=1")

    p = jaxetc.donkers2012()
    jaxetc.codesign(p, (1, 1, 1, 1))  # the cached problem now holds this solve's values
    monkeypatch.setattr(cp.Problem, "solve", panic)
    # not the previous solve's values passed off as this one's (a certified design for other weights)
    with pytest.raises(jaxetc.SolverError, match="PanicException: attempt to subtract with overflow") as e:
        jaxetc.codesign(p, (1, 0, 0, 1e4))
    assert "\n" not in str(e.value)
    refused(capsys, "design", "donkers2012", match="Clarabel did not return a solution .*PanicException")
    refused(capsys, "emulate", "donkers2012", "--controller", "paper-21a", match="PanicException")


@pytest.mark.parametrize(
    "argv",
    [
        ["design", "donkers2012", "--time-scale", "1e-12"],
        ["design", "donkers2012", "--time-scale", "1e12"],
        ["emulate", "donkers2012", "--controller", "paper-21a", "--time-scale", "1e-12"],
        ["emulate", "donkers2012", "--controller", "paper-21a", "--eps1", "1e-12", "--time-scale", "1e-12"],
        ["design", "donkers2012", "--time-scale", "1e-13"],
    ],
)
def test_extreme_time_scales_are_one_line_errors(capsys, argv):
    refused(capsys, *argv)


def test_plant_entries_that_overflow_the_working_frame(tmp_path, capsys):
    p = {"A": [[0, 1e300], [-1e300, 1e300]], "B": [[0], [1e300]], "C": [[1e300, 1e300]]}
    refused(capsys, "design", write(tmp_path / "p.json", p))  # not "Plant.A: expected finite entries"
    from jaxetc.design.trigger import working_plant

    with pytest.raises(jaxetc.InputError, match="overflow float64 once balanced"):
        working_plant(jaxetc.Plant(p["A"], p["B"], p["C"]), np.array([2.0**600, 1.0]), 1.0)


def test_huge_gamma_T_or_period_are_one_line_errors(tmp_path, capsys):
    for trig, match in (
        ({"gamma": 1e300, "eps1": 0.03}, r"trigger\.gamma"),
        ({"T": 1e300}, r"trigger\.T: the flow over the dwell time .* overflows float64"),
        ({"kind": "petc", "h": 1e300}, r"trigger\.h: the flow over a step of 1e\+300 s overflows float64"),
    ):
        doc = write(tmp_path / "d.json", design_doc(**trig))
        refused(capsys, "simulate", doc, "--z0", "1,0,0,0,0,0", "--horizon", "1", "--allow-uncertified", match=match)
    refused(capsys, "simulate", "paper-21a", "--mode", "petc", "--h", "1e300", "--z0", "1,0,0,0,0,0", match="--h")
    refused(capsys, "evaluate", "paper-21a", "--mode", "periodic", "--h", "1e300", "--allow-uncertified", match="--h")


def test_api_huge_sampling_period_is_an_input_error():
    from jaxetc.sim.system import HybridSystem

    with pytest.raises(jaxetc.InputError):
        HybridSystem.from_design(jaxetc.load_design("paper-21a"), mode="petc", h=1e300)


def _z0_files(tmp):
    np.save(tmp / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp / "3d.npy", np.ones((2, 6, 1)))
    np.save(tmp / "none.npy", np.ones((0, 6)))
    np.save(tmp / "ok.npy", np.ones((2, 6)))
    (tmp / "trunc.npy").write_bytes((tmp / "ok.npy").read_bytes()[:60])
    files = {
        "empty.csv": "",
        "blank.csv": "\n\n",
        "header.csv": "a,b,c,d,e,f\n1,2,3,4,5,6\n",
        "nan.csv": "1,2,3,4,5,nan\n",
        "ragged.csv": "1,2,3,4,5,6\n1,2\n",
        "cols.csv": "1,2,3\n",
        "bool.csv": "true,false,1,1,1,1\n",
    }
    for k, v in files.items():
        (tmp / k).write_text(v)
    return list(files) + ["obj.npy", "3d.npy", "none.npy", "trunc.npy", "missing.csv", "."]


def test_z0_file_errors_name_the_argument(tmp_path, capsys):
    for name in _z0_files(tmp_path):
        refused(
            capsys,
            "evaluate",
            "paper-21a",
            "--z0-file",
            tmp_path / name,
            "--horizon",
            "0.5",
            "--quiet",
            match="^jaxetc: error: --z0-file: ",
        )


@pytest.mark.parametrize("content", ["{bad", "[1, 2]", "", None])
def test_malformed_sweep_json_in_the_output_folder(tmp_path, capsys, content):
    d = tmp_path / "sw"
    d.mkdir()
    if content is None:
        (d / "sweep.json").mkdir()
    else:
        (d / "sweep.json").write_text(content)
    refused(
        capsys,
        "sweep",
        "donkers2012",
        "--weights",
        "1,1,1,1",
        "--out",
        d,
        "--quiet",
        match=r"--out: .*sweep\.json is not a sweep's description",
    )


@pytest.mark.parametrize(
    "exc",
    [
        KeyError("x"),
        RuntimeError("two\nlines"),
        PanicException("rust"),
        RecursionError(),
        MemoryError(),
        ZeroDivisionError("float division by zero"),
        OverflowError("big"),
    ],
)
def test_main_catches_what_escapes_in_one_line(monkeypatch, capsys, exc):
    from jaxetc.cli import design as D

    def boom(a):
        raise exc

    monkeypatch.setattr(D, "cmd_design", boom)
    refused(capsys, "design", "donkers2012")


def test_warnings_are_not_leaked_and_filters_are_restored(monkeypatch, capsys):
    from jaxetc.cli import design as D

    def noisy(a):
        warnings.warn("a library's warning", stacklevel=1)
        np.log(np.zeros(1))  # NumPy: divide by zero
        return 0

    monkeypatch.setattr(D, "cmd_design", noisy)
    before = list(warnings.filters)
    rc, out, err = cli(capsys, "design", "donkers2012")
    assert rc == 0 and err == ""
    assert warnings.filters == before


def test_closed_pipe_is_silent(tmp_path):
    p = subprocess.Popen(
        [sys.executable, "-m", "jaxetc", "simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--json"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    p.stdout.read(10)
    p.stdout.close()  # `| head -c 10`
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    assert p.returncode == 141 and err == "", err


def test_negative_numbers_are_values_not_options(capsys):
    from jaxetc.cli import build_parser

    a = build_parser().parse_args(["tune", "paper-21a", "--max-decay-rate", "-1e-2"])
    assert a.max_decay_rate == -0.01
    rc, out, err = cli(capsys, "simulate", "paper-21a", "--z0", "-1,0.5e-3,-.5,0,0,0", "--horizon", "0.1", "--json")
    assert rc == 0 and strict_json(out)["n_events"] > 0
    refused(capsys, "simulate", "paper-21a", "--z0", "-x", match="--z0: expected one argument")


def test_lanes_is_the_option_and_chunk_its_former_name(capsys):
    from .helpers import cli

    rc, _, err = cli(capsys, "evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet", "--chunk", "4")
    assert rc == 0 and "--chunk is deprecated, use --lanes" in err
    rc, _, err = cli(capsys, "evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet", "--lanes", "4")
    assert rc == 0 and err == ""


@pytest.mark.parametrize("bar", [False, True])
def test_a_swallowed_interrupt_still_ends_the_process(bar):
    """The watchdog of `jaxetc.cli`: a Ctrl-C caught on its way (here by the command itself, as a library's
    callback could) still ends the process, with one line and exit 130, within WATCHDOG_S seconds; on a line
    of its own where a progress bar was on the screen (a CI run saw it glued to the bar's line)."""
    from jaxetc.cli import WATCHDOG_S

    script = textwrap.dedent(f"""
        import sys, time
        import jaxetc.cli.design as D
        def swallow(a):
            if {bar}:  # the bar's line is the last on the screen, with no newline after it
                from jaxetc.progress import Progress
                bars = [Progress(10, "work")]
                bars[0].status("compiling the kernel")
            else:
                print("ready", file=sys.stderr, flush=True)
            while True:
                try:
                    time.sleep(100)
                except KeyboardInterrupt:
                    pass
        D.cmd_design = swallow
        from jaxetc.cli import main
        sys.argv = ["jaxetc", "design", "donkers2012"]
        sys.exit(main())
    """)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen = _wait_for(p, lambda t: ("compiling the kernel]" if bar else "ready") in t, 60)
    assert p.poll() is None, seen
    t0 = time.time()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=WATCHDOG_S + 30)
    took = time.time() - t0
    assert p.returncode == 130 and took < WATCHDOG_S + 2.0, (p.returncode, took)
    if bar:
        err = seen.encode() + err
        lines = [ln for ln in err.decode().replace("\r", "\n").splitlines() if ln.strip() and "|" not in ln]
        assert lines == ["jaxetc: interrupted"], err
        return
    assert err.decode().strip().splitlines() == ["jaxetc: interrupted"]
