"""A short fuzz test of the command line (issue 9): seeded random malformed documents and arguments.

Every case is malformed by construction (a mutation chosen among those the documents' and options' checks
must refuse), so each must give: exit code 2, exactly one line on stderr, no traceback, nothing on stdout, and
no file of the working folder created, changed or removed. The cases run in this process
(`jaxetc.cli.main`, captured at the file-descriptor level); a few of them again as processes.
"""

import copy
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxetc.cli import main
from jaxetc.examples import paper_design

SEED = 20261214
N_DOCUMENTS = 36
N_ARGUMENTS = 36
N_PROCESSES = 4

PLANT = {"A": [[0, 1], [-2, 3]], "B": [[0], [1]], "C": [[-1, 4]]}
NAN, INF = float("nan"), float("inf")

# values that no matrix field accepts
BAD_MATRICES = [
    [[True]],
    "A",
    5,
    [],
    [[]],
    [[1, 2], [3]],
    [[None, 0], [0, 0]],
    [["1", "0"], ["0", "1"]],
    [[INF, 0], [0, 1]],
    [[NAN, 0], [0, 1]],
    {"a": 1},
    [[[1]]],
    None,
]
# values that no number field of a trigger accepts (gamma, eps1 and T are numbers; eps1 > 0; gamma, T >= 0)
BAD_NUMBERS = [True, False, "1", None, -1.0, NAN, INF, [], {}, [1.0]]
MUTATIONS = {
    # where -> (values, the commands that read that part of a design document)
    "plant.A": (BAD_MATRICES + [[[1, 2, 3]]], "plant"),
    "plant.B": (BAD_MATRICES + [[[0], [1], [2]]], "plant"),
    "plant.C": (BAD_MATRICES + [[[1, 2, 3]]], "plant"),
    "plant.D": ([[[1]], 0.5, [[0, 0]], [[True]], "0", NAN], "plant"),
    "plant.dt": ([0.1, True, False, "0", NAN, -1], "plant"),
    "plant.E": ([[[1]]], "plant"),
    "controller.A": (BAD_MATRICES + [[[1]]], "controller"),
    "controller.B": (BAD_MATRICES, "controller"),
    "controller.C": (BAD_MATRICES, "controller"),
    "controller.D": ([[[2]], 1.0], "controller"),
    "controller.dt": ([0.5, True], "controller"),
    "trigger.gamma": (BAD_NUMBERS + [1e301], "trigger"),
    "trigger.eps1": (BAD_NUMBERS + [0.0], "trigger"),
    "trigger.T": (BAD_NUMBERS, "trigger"),
    "trigger.mu": ([1.0, -1.0, True, "x"], "trigger"),
    "trigger.kind": (["x", 3, True, None, ""], "trigger"),
    "trigger.h": ([0.0, -1.0, True, "0.1", NAN, []], "trigger-h"),
    "trigger.sigma": (["0.1", [True], [-1.0], [1, 2, 3], {}], "trigger-dh"),
    "cost": (
        ["x", 5, {"Q": -1.0}, {"Q": [[1, 2], [3, 4]]}, {"Z": 1}, {"R": [[True]]}, {"Q": [[1, 0], [0, NAN]]}],
        "trigger",
    ),
    "certificate": (["x", 5, [], {"certified": "yes"}, {}], "trigger"),
    "lmi": ([5, "x", []], "trigger"),
    "method": ([5, None, []], "trigger"),
}
DELETIONS = [
    ("plant", "plant"),
    ("plant.A", "plant"),
    ("controller", "controller"),
    ("controller.C", "controller"),
    ("trigger", "trigger"),
    ("trigger.eps1", "trigger"),
    ("trigger.gamma", "trigger"),
]
# whole-file corruptions, refused by every reader
CORRUPT = [
    b"",
    b"{",
    b"[1, 2, 3]",
    b"42",
    b'"a string"',
    b"null",
    b"\xff\xfe\x00garbage",
    b"[" * 100_000,
    b'{"plant": 1e999999}',
    b'{"plant": {"A": [[0, 1], [-2, 3]]}}',
]

ARGS_FOR = {  # the commands that read each part of a design document, with their other (valid) arguments
    "plant": [
        ["design", "{doc}"],
        ["sweep", "{doc}", "--weights", "1,1,1,1", "--samples", "4", "--quiet", "--out", "sw"],
        ["simulate", "{doc}", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
    ],
    "controller": [
        ["emulate", "donkers2012", "--controller", "{doc}"],
        ["evaluate", "{doc}", "--samples", "4", "--horizon", "0.1", "--quiet"],
    ],
    "trigger": [
        ["simulate", "{doc}", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
        ["evaluate", "{doc}", "--samples", "4", "--horizon", "0.1", "--quiet", "--out", "ev"],
        ["tune", "{doc}", "--samples", "4", "--horizon", "0.1", "--eps1-grid", "rel:1:1:1", "--quiet"],
    ],
}

BASE = {
    "design": ["design", "donkers2012"],
    "emulate": ["emulate", "donkers2012", "--controller", "paper-21a"],
    "simulate": ["simulate", "paper-21a", "--z0", "1,0,0,0,0,0", "--horizon", "0.1"],
    "evaluate": ["evaluate", "paper-21a", "--samples", "4", "--horizon", "0.1", "--quiet"],
    "tune": ["tune", "paper-21a", "--samples", "4", "--horizon", "0.1", "--eps1-grid", "rel:1:1:1", "--quiet"],
    "sweep": [
        "sweep",
        "donkers2012",
        "--weights",
        "1,1,1,1",
        "--samples",
        "4",
        "--horizon",
        "0.1",
        "--quiet",
        "--out",
        "sw",
    ],
}
POSITIVE = ["0", "-1", "-0.0", "nan", "inf", "-inf", "abc", "", "1e400", "0x10", "1,2", "true", "--", "1e-400"]
INTEGER = ["0", "-1", "1.5", "1e30", "abc", "", "nan", "inf", "1e400", "2**10", "1__0.5", "--"]
OPTIONS = {  # option -> (its bad values, the commands that have it)
    "--horizon": (POSITIVE, ["simulate", "evaluate", "tune", "sweep"]),
    "--h": (POSITIVE, ["simulate", "evaluate"]),
    "--radius": (POSITIVE, ["evaluate", "tune", "sweep"]),
    "--dt": (POSITIVE, ["simulate"]),
    "--max-cost-ratio": (POSITIVE, ["tune"]),
    "--eps1": (POSITIVE, ["emulate"]),
    "--samples": (INTEGER + ["1e300"], ["evaluate", "tune", "sweep"]),
    "--max-events": (INTEGER + ["1e12"], ["simulate"]),
    "--max-steps": (INTEGER + ["1e12"], ["simulate", "evaluate"]),
    "--first-events": ([x for x in INTEGER if x != "0"] + ["1e8"], ["evaluate"]),
    "--lanes": (INTEGER, ["evaluate"]),
    "--chunk-size": (INTEGER, ["evaluate"]),
    "--devices": (INTEGER + ["99"], ["evaluate"]),
    "--seed": ([x for x in INTEGER if x != "0"] + ["1e19"], ["evaluate", "tune", "sweep"]),
    "--workers": (INTEGER + ["1e9"], ["sweep"]),
    "--mode": (["foo", "", "CONTINUOUS", "petc "], ["simulate", "evaluate"]),
    "--dtype": (["float16", "int", ""], ["simulate", "evaluate"]),
    "--criterion": (["x", "tau"], ["tune"]),
    "--weights": (["1,-1,1,1", "0,0,0,0", "1,1", "a,b,c,d", "nan,1,1,1", "1e13,1,1,1", "1,1,1,1,1", ""], ["design"]),
    "--emulation-weights": (["1", "-1,1", "0,0", "a,1", "inf,1"], ["emulate"]),
    "--time-scale": (["0", "-1", "1e13", "1e-13", "abc", "nan"], ["design", "emulate"]),
    "--t-safety": (["0", "1", "2", "-0.5", "nan"], ["design", "emulate"]),
    "--dh-sigma": (["-1", "1,2,3", "a", "nan", ""], ["simulate", "evaluate"]),
    "--dh-eps": (["-1", "1,2,3", "inf"], ["simulate", "evaluate"]),
    "--z0": (["1,2", "a,b,c,d,e,f", "nan,0,0,0,0,0", "", "1,0,0,0,0,inf", "1e400,0,0,0,0,0"], ["simulate"]),
    "--eps1-grid": (["log:1:2", "rel:0:1:3", "x", "log:1:2:0", "log:1:2:1e9", ",,", "-1,2"], ["tune"]),
    "--grid": (["{1..2}", "1,0,0,{0..1:3}", "1,0,0,{1..2:0}", "1,0,0,1", "{1..2:2},{1..2:2},1,1"], ["sweep"]),
    "--time-scales": (["0", "auto", "1e13", "a", ",,"], ["sweep"]),
    "--cost-q": (["-1", "nan", "inf", "x"], ["simulate", "evaluate", "tune", "sweep"]),
    "--out": (["/dev/null", "", "dir/", "nodir/x", "fifo", "dir"], ["design", "emulate", "tune"]),
    "--out ": (["/dev/null", "", "nodir/x", "fifo", "empty.csv", "foreign"], ["evaluate", "sweep"]),  # a folder
    "--plot": (["/dev/null", "dir/", "fifo", "dir"], ["simulate", "tune"]),
    "--csv": (["/dev/null", "fifo", "dir"], ["simulate"]),
    "--z0-file": (["", "missing.csv", "dir", "empty.csv"], ["evaluate"]),
    "--cluster": (["bogus", "local:0", "local:x", "tcp://"], ["evaluate"]),
}


def _set(doc, where, value):
    *keys, last = where.split(".")
    d = doc
    for k in keys:
        d = d[k]
    d[last] = value


def _delete(doc, where):
    *keys, last = where.split(".")
    d = doc
    for k in keys:
        d = d[k]
    del d[last]


def documents(rng):
    """(bytes of a malformed document, the commands that must refuse it), N_DOCUMENTS of them."""
    cases = []
    where = sorted(MUTATIONS)
    while len(cases) < N_DOCUMENTS:
        r = rng.random()
        doc = paper_design("paper-21a")
        if r < 0.7:
            w = where[rng.integers(len(where))]
            values, part = MUTATIONS[w]
            value = values[rng.integers(len(values))]
            if part == "trigger-h":
                doc["trigger"]["kind"] = "petc"
                part = "trigger"
            elif part == "trigger-dh":
                doc["trigger"] = {"kind": "decentralized"}
                part = "trigger"
            _set(doc, w, copy.deepcopy(value))
            text = json.dumps(doc).encode()
        elif r < 0.85:
            w, part = DELETIONS[rng.integers(len(DELETIONS))]
            _delete(doc, w)
            text = json.dumps(doc).encode()
        else:
            text, part = CORRUPT[rng.integers(len(CORRUPT))], "any"
            if rng.random() < 0.3:  # a truncated document
                full = json.dumps(doc).encode()
                text, part = full[: int(rng.integers(1, len(full) - 1))], "any"
        pool = [a for p in ARGS_FOR for a in ARGS_FOR[p]] if part == "any" else ARGS_FOR[part]
        argv = pool[rng.integers(len(pool))]
        cases.append((text, argv, f"{part}: {text[:80]!r}"))
    return cases


def arguments(rng):
    """(argv with one malformed option, description), N_ARGUMENTS of them."""
    cases = []
    names = sorted(OPTIONS)
    while len(cases) < N_ARGUMENTS:
        opt = names[rng.integers(len(names))]
        values, commands = OPTIONS[opt]
        value = values[rng.integers(len(values))]
        cmd = commands[rng.integers(len(commands))]
        argv = list(BASE[cmd])
        if opt.strip() in ("--out", "--plot", "--csv"):
            argv += [opt.strip(), value, "--force"]
        else:
            argv += [opt, value]  # given twice (--z0, --horizon, --out): the last one counts
        cases.append((argv, f"{opt} {value!r} ({cmd})"))
    return cases


def _snapshot(root):
    out = {}
    for p in sorted(Path(root).rglob("*"), key=str):
        st = os.lstat(p)
        out[str(p.relative_to(root))] = (
            st.st_mode,
            st.st_size,
            st.st_mtime_ns,
            hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_fifo() else None,
        )
    return out


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "dir").mkdir()
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("not jaxetc's")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _check(rc, out, err, what):
    lines = err.strip().splitlines()
    assert rc == 2, f"{what}: exit {rc}\n{err[-800:]}"
    assert len(lines) == 1 and lines[0].startswith("jaxetc: error: "), f"{what}: stderr {err[-800:]!r}"
    assert "Traceback" not in err and "Exception ignored" not in err, what
    assert out == "", f"{what}: stdout {out[:300]!r}"


def test_fuzz_malformed_documents_and_arguments(workdir, capfd):
    rng = np.random.default_rng(SEED)
    cases = []
    for i, (text, argv, what) in enumerate(documents(rng)):
        name = f"doc{i}.json"
        (workdir / name).write_bytes(text)
        cases.append(([a.replace("{doc}", name) for a in argv], f"document {what} -> {argv[0]}"))
    cases += arguments(rng)
    before = _snapshot(workdir)
    for argv, what in cases:
        rc = main(argv)
        out, err = capfd.readouterr()
        _check(rc, out, err, f"{what}: jaxetc {' '.join(argv)}")
        assert _snapshot(workdir) == before, f"{what}: the working folder changed"
    # a few of them as processes: the whole path from the console script, interpreter exit included
    for k in rng.choice(len(cases), N_PROCESSES, replace=False):
        argv, what = cases[int(k)]
        r = subprocess.run(
            [sys.executable, "-m", "jaxetc", *argv], cwd=workdir, capture_output=True, text=True, timeout=120
        )
        _check(r.returncode, r.stdout, r.stderr, f"{what} (process)")
    assert _snapshot(workdir) == before
