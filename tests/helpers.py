"""Helpers shared by the test modules: the CLI run in-process, its refusals, strict JSON, documents."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from jaxetc.cli import main
from jaxetc.examples import paper_design

PLANT = {"A": [[0, 1], [-2, 3]], "B": [[0], [1]], "C": [[-1, 4]]}


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def refused(capsys, *argv, match=None):
    """The command is refused: exit 2, one line on stderr (matching `match`), no traceback."""
    rc, out, err = cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert rc == 2, (rc, out[-300:], err[-600:])
    assert len(lines) == 1 and lines[0].startswith("jaxetc: error: "), err
    assert "Traceback" not in err
    if match is not None:
        assert re.search(match, lines[0]), lines[0]
    return lines[0]


def strict_json(text):
    """JSON that must not hold NaN or infinities (not JSON)."""

    def bad(token):
        raise AssertionError(f"{token} in a JSON output")

    return json.loads(text, parse_constant=bad)


def write(path, obj):
    Path(path).write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return str(path)


def design_doc(name="paper-21a", **trigger):
    d = paper_design(name)
    d["trigger"].update(trigger)
    return d


LOC_TOL = 1e-12  # the kernel's convergence tolerance of one localisation (s; its contract is 1e-10 s)


def event_time_bound(times, loc_tol=LOC_TOL):
    """Bound on the difference of the k-th transmission time of two runs that each localise every
    transmission to `loc_tol`: the errors of k intervals add up (2 k loc_tol), and so does the
    rounding of the k additions that form t_k (k u t_k per run)."""
    k = np.arange(1, len(times) + 1)
    return 2 * k * (loc_tol + np.finfo(float).eps / 2 * np.abs(times))
