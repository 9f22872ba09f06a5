"""Bad input gets a clear one-line error, through the API and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

import jaxetc
from jaxetc.cli import main

GOOD = dict(A=[[0, 1], [-2, 3]], B=[[0], [1]], C=[[-1, 4]])


@pytest.mark.parametrize(
    "A,B,C,match",
    [
        ([[0, 1, 2], [1, 2, 3]], [[0], [1]], [[1, 0, 0]], "square"),
        ([[0, 1], [-2, 3]], [[0], [1], [2]], [[-1, 4]], "Plant.B"),
        ([[0, 1], [-2, 3]], [[0], [1]], [[-1, 4, 5]], "Plant.C"),
        ([[0, np.nan], [-2, 3]], [[0], [1]], [[-1, 4]], "finite"),
        ([[0, np.inf], [-2, 3]], [[0], [1]], [[-1, 4]], "finite"),
        ([[0, 1j], [-2, 3]], [[0], [1]], [[-1, 4]], "complex"),
        ([["a", "b"], ["c", "d"]], [[0], [1]], [[-1, 4]], "real"),
        ([[]], [[0], [1]], [[-1, 4]], "empty|non-empty"),
        ([0, 1], [[0], [1]], [[-1, 4]], "2-D"),
        ([[0, 1], [2]], [[0], [1]], [[-1, 4]], "ragged|real"),
    ],
)
def test_plant_validation(A, B, C, match):
    with pytest.raises(jaxetc.InputError, match=match):
        jaxetc.Plant(A, B, C)


def test_not_stabilisable_names_eigenvalue():
    p = jaxetc.Plant([[1.0, 0.0], [0.0, -1.0]], [[0.0], [1.0]], [[1.0, 1.0]])
    with pytest.raises(jaxetc.NotStabilizableError, match=r"not stabilisable.*eigenvalue 1"):
        jaxetc.codesign(p)


def test_not_detectable_names_eigenvalue():
    p = jaxetc.Plant([[2.0, 0.0], [0.0, -1.0]], [[1.0], [1.0]], [[0.0, 1.0]])
    with pytest.raises(jaxetc.NotStabilizableError, match=r"not detectable.*eigenvalue 2"):
        jaxetc.codesign(p)


@pytest.mark.parametrize("w", [(-1, 1, 1, 1), (0, 0, 0, 0), (1, 1), (1, float("nan"), 1, 1), ("a", 1, 1)])
def test_bad_weights(w, paper_plant):
    with pytest.raises(jaxetc.InputError, match="weights"):
        jaxetc.codesign(paper_plant, w)


def test_controller_of_wrong_order(paper_plant):
    c = jaxetc.Controller([[-1.0]], [[1.0]], [[1.0]])
    with pytest.raises(jaxetc.InputError, match="order 2"):
        jaxetc.emulate(paper_plant, c)


def test_state_space_objects_are_accepted():
    class SS:  # what python-control's StateSpace looks like
        A = np.array(GOOD["A"], float)
        B = np.array(GOOD["B"], float)
        C = np.array(GOOD["C"], float)
        D = np.zeros((1, 1))

    p = jaxetc.Plant(SS())
    assert p.n == 2
    SS.D = np.ones((1, 1))
    with pytest.raises(jaxetc.InputError, match="nonzero D"):
        jaxetc.Plant(SS())


def run_cli(args, tmp_path):
    """Run the CLI in a subprocess: checks the exit code and that no traceback is printed."""
    r = subprocess.run([sys.executable, "-m", "jaxetc", *args], capture_output=True, text=True, cwd=tmp_path)
    return r


@pytest.mark.parametrize(
    "plant,args,match",
    [
        ({"A": [[0, 1]], "B": [[0]], "C": [[1]]}, [], "square"),
        ({"A": [[0, 1], [-2, 3]], "B": [[0], [1]]}, [], "'A', 'B', 'C'"),
        (GOOD, ["--weights", "1,-1,1,1"], "weights"),
        (GOOD, ["--weights", "0,0,0,0"], "weights"),
        (GOOD, ["--weights", "1,x"], "--weights"),
        (GOOD, ["--time-scale", "-1"], "time-scale"),
        ({"A": [[1, 0], [0, -1]], "B": [[0], [1]], "C": [[1, 1]]}, [], "stabilisable"),
    ],
)
def test_cli_design_errors(tmp_path, plant, args, match):
    f = tmp_path / "plant.json"
    f.write_text(json.dumps(plant))
    r = run_cli(["design", str(f), *args], tmp_path)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert match in r.stderr


def test_cli_not_json_and_missing(tmp_path):
    f = tmp_path / "p.json"
    f.write_text("{not json")
    for arg in (str(f), str(tmp_path / "missing.json"), "no-such-example"):
        r = run_cli(["design", arg], tmp_path)
        assert r.returncode != 0 and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_cli_design_json_and_out_is_not_overwritten(tmp_path):
    out = tmp_path / "d.json"
    r = run_cli(["design", "donkers2012", "--weights", "1,0,0,1e4", "--json", "--out", str(out)], tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["certificate"]["certified"] is True
    assert json.loads(out.read_text()) == doc
    before = out.read_text()
    r = run_cli(["design", "donkers2012", "--out", str(out)], tmp_path)
    assert r.returncode != 0 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert out.read_text() == before
    # emulate reads the design document's controller
    r = run_cli(["emulate", "donkers2012", "--controller", str(out), "--eps1", "2.4", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    e = json.loads(r.stdout)
    assert e["method"] == "emulation" and e["certificate"]["certified"]
    assert e["trigger"]["mu"] < doc["trigger"]["mu"]
    # the readable summaries, for every kind of design document
    for args in (["emulate", "donkers2012", "--controller", str(out)], ["design", "donkers2012", "--polish"]):
        r = run_cli(args, tmp_path)
        assert r.returncode == 0 and "CERTIFIED" in r.stdout and "Traceback" not in r.stderr, r.stderr
    r = run_cli(["emulate", "donkers2012", "--controller", str(out), "--time-scale", "auto"], tmp_path)
    assert r.returncode != 0 and "--time-scale" in r.stderr and "Traceback" not in r.stderr


def test_cli_emulate_wrong_order(tmp_path):
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"A": [[-1]], "B": [[1]], "C": [[1]]}))
    r = run_cli(["emulate", "donkers2012", "--controller", str(c)], tmp_path)
    assert r.returncode != 0 and "order 2" in r.stderr and "Traceback" not in r.stderr


def test_main_in_process_returns_nonzero(capsys):
    assert main(["design", "donkers2012", "--weights", "1,1"]) != 0
    assert main(["design"]) != 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
