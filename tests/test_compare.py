"""`compare`: each row is the run of its rule alone on the same initial conditions (common random numbers), bit for
bit; bad rule specs are one-line errors before any work."""

from __future__ import annotations

import csv
import json

import pytest

import jaxetc
from jaxetc.studies.compare import compare, parse_rule

from .helpers import cli, refused

KW = dict(samples=48, horizon=4.0, seed=3, radius=25.0)


@pytest.mark.slow
def test_each_row_is_its_rule_alone():
    specs = ["rule14", "petc:h=0.01", "periodic", "decentralized:sigma=1e-3:eps=1e-3", "dynamic:lam=0.1:theta=1"]
    res = compare("paper-21b", specs, **KW)
    dyn = jaxetc.load_design("paper-21b").with_trigger(kind="dynamic", lam=0.1, theta=1.0)
    alone = [
        jaxetc.monte_carlo("paper-21b", **KW),
        jaxetc.monte_carlo("paper-21b", mode="petc", h=0.01, **KW),
        jaxetc.monte_carlo("paper-21b", mode="periodic", **KW),
        jaxetc.monte_carlo("paper-21b", mode="decentralized", sigma=1e-3, eps=1e-3, **KW),
        jaxetc.monte_carlo(dyn, **KW),
    ]
    for row, r in zip(res.rows, alone):
        assert row["tau_avg"] == r.tau_avg and row["tau_min"] == r.tau_min, row["rule"]
        assert row["cost"] == r.summary("cost")["mean"] and row["decay_rate"] == r.summary("decay_rate")["mean"]
        assert row["samples"] == r.samples == 48
    d = jaxetc.load_design("paper-21b")
    assert [r["guarantee"] for r in res.rows] == ["holds", "not covered", "holds", "not covered", "holds"]
    assert [r["T"] for r in res.rows] == [d.T, 0.01, d.T, 0.0, d.T]
    assert res.rows[4]["tau_avg"] > res.rows[0]["tau_avg"]  # the dynamic rule transmits less than rule (14)


@pytest.mark.slow
def test_the_command_writes_its_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    rc, text, err = cli(
        capsys,
        "compare",
        "paper-21b",
        "--rules",
        "rule14,petc:h=0.01",
        "--samples",
        "48",
        "--horizon",
        "4",
        "--seed",
        "3",
        "--quiet",
        "--out",
        out,
    )
    assert rc == 0, err
    with open(out / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["rule"] for r in rows] == ["rule14", "petc:h=0.01"]
    assert float(rows[0]["tau_avg"]) == jaxetc.monte_carlo("paper-21b", **KW).tau_avg
    assert json.loads((out / "compare.json").read_text())["samples"] == 48 and (out / "compare.png").is_file()


@pytest.mark.parametrize(
    "spec, match",
    [
        ("nonesuch", r"--rules: expected one of rule14"),
        ("petc:h", r"expected key=value"),
        ("petc:h=abc", r"--rules petc:h"),
        ("rule14:gamma=3", r"'gamma' is not a parameter"),
        ("", r"expected at least one rule"),
        ("dynamic:lam=0.1:foo=1", r"the rule dynamic has no parameter 'foo'"),
        ("dynamic:lam=-1:theta=1", r"trigger.lam: expected a positive rate"),
        # the built-in rules name their parameters too: a T the decentralized rule would ignore is refused
        ("decentralized:T=0.005", r"the rule decentralized has no parameter 'T' \(expected sigma, eps, h\)"),
        ("rule14:foo=1", r"the rule rule14 has no parameter 'foo' \(expected T, h\)"),
        ("petc:T=0.01", r"the rule petc has no parameter 'T' \(expected h\)"),
        ("decentralized:sigma=-1", r"trigger.sigma: expected one or two numbers >= 0"),
    ],
)
def test_bad_specs(capsys, spec, match):
    refused(capsys, "compare", "paper-21b", "--rules", spec, "--samples", "8", match=match)


def test_mode_names_the_rules_parameters(capsys):
    """`--mode` checks a built-in rule's parameters when the command line is parsed (a pair's default included), and
    `--loss` on a rule that can take neither a dwell time nor a period says so rather than asking for one."""
    from jaxetc.cli import args as A

    assert A.mode("decentralized") == "decentralized"
    assert A.mode("decentralized:sigma=0.002") == "decentralized:sigma=0.002"
    refused(capsys, "evaluate", "paper-21b", "--mode", "decentralized:T=0.005", "--samples", 4,
            match=r"argument --mode: the rule decentralized has no parameter 'T'")  # fmt: skip
    refused(capsys, "evaluate", "paper-21b", "--mode", "decentralized:sigma=-1", "--samples", 4,
            match=r"argument --mode: decentralized:sigma: expected one or two numbers >= 0")  # fmt: skip
    refused(capsys, "evaluate", "paper-21b", "--mode", "decentralized", "--loss", 0.2, "--samples", 4,
            match=r"--loss: the rule decentralized has neither .* it takes neither: use a rule with one")  # fmt: skip


def test_parse_rule():
    assert parse_rule("continuous") == ("rule14", {})
    assert parse_rule("decentralized:sigma=1e-3:eps=2e-3") == ("decentralized", {"sigma": 1e-3, "eps": 2e-3})
