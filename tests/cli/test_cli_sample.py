"""``pgm sample``: frequencies against exact probabilities, JSON shape, errors."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import pytest

from pgm.cli import main
from pgm.grammar import Grammar, enumerate_trees
from pgm.testing import assert_discrete_gof
from pgm.tree import Tree

FAILURE = 1e-3

GRAMMARS = {
    "gr21": ("START -> A [1.0]\nA -> a b [0.7]\n  | a A b [0.3]\n", 12, lambda s: True),
    "gr51": ("# GR 5.1 (c-productions cAb and aAc)\nSTART -> A [1.0]\n"
             "A -> a A b [0.25] | c A b [0.25] | a A c [0.25] | a b [0.25]\n", 9, lambda s: True),
    "ambiguous": ("S -> S S [0.3] | a [0.5] | b [0.2]\n", 11, lambda s: 2 * len(s) - 1 <= 11),
}


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def exact_sentence_probs(grammar, budget, complete_if):
    probs = defaultdict(float)
    for tree, lp in enumerate_trees(grammar, budget):
        probs[tree.leaves()] += math.exp(lp)
    return {s: p for s, p in probs.items() if complete_if(s)}


@pytest.mark.parametrize("name", sorted(GRAMMARS))
def test_sample_frequencies_match_exact_probabilities(name, tmp_path, capsys):
    text, budget, complete_if = GRAMMARS[name]
    path = tmp_path / f"{name}.txt"
    path.write_text(text)
    grammar = Grammar.from_text(text)
    code, out, _ = run_cli(capsys, "sample", str(path), "-n", "4000", "--seed", "3", "--json")
    assert code == 0
    result = json.loads(out)
    samples = result["samples"]
    assert len(samples) == 4000
    for s in samples[:500]:
        tree = Tree.from_string(s["tree"])
        assert list(tree.leaves()) == s["sentence"]
        assert s["log_probability"] == pytest.approx(tree.log_prob(grammar), abs=1e-12)
    exact = exact_sentence_probs(grammar, budget, complete_if)
    assert_discrete_gof([tuple(s["sentence"]) for s in samples], exact, FAILURE)


def test_seed_reproducible_and_human_output(tmp_path, capsys):
    path = tmp_path / "g.txt"
    path.write_text(GRAMMARS["gr51"][0])
    _, a, _ = run_cli(capsys, "sample", str(path), "-n", "20", "--seed", "5", "--json")
    _, b, _ = run_cli(capsys, "sample", str(path), "-n", "20", "--seed", "5", "--json")
    _, c, _ = run_cli(capsys, "sample", str(path), "-n", "20", "--seed", "6", "--json")
    assert a == b and a != c
    code, human, _ = run_cli(capsys, "sample", str(path), "-n", "20", "--seed", "5")
    assert code == 0
    lines = human.rstrip("\n").split("\n")
    assert lines == [" ".join(s["sentence"]) for s in json.loads(a)["samples"]]


def test_pyro_method(tmp_path, capsys):
    path = tmp_path / "g.txt"
    path.write_text(GRAMMARS["ambiguous"][0])
    code, out, _ = run_cli(capsys, "sample", str(path), "-n", "30", "--seed", "1", "--json", "--method", "pyro")
    assert code == 0
    result = json.loads(out)
    assert result["method"] == "pyro" and len(result["samples"]) == 30
    grammar = Grammar.from_text(GRAMMARS["ambiguous"][0])
    for s in result["samples"]:
        tree = Tree.from_string(s["tree"])
        assert list(tree.leaves()) == s["sentence"]
        assert s["log_probability"] == pytest.approx(tree.log_prob(grammar), abs=1e-12)


@pytest.mark.parametrize("text, where, words", [
    ("START -> A [1.0]\nA -> a b [0.7] | a A b [0.2]\n", ":2:", "sum"),
    ("START -> A\n\nA a b\n", ":3:", "expected"),
])
def test_bad_grammar_file_is_one_line_exit_2(text, where, words, tmp_path, capsys):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    code, out, err = run_cli(capsys, "sample", str(path), "-n", "3", "--json")
    assert code == 2 and out == ""
    assert err.count("\n") == 1
    assert f"{path}{where}" in err and words in err


def test_missing_file_and_runaway_grammar(tmp_path, capsys):
    code, out, err = run_cli(capsys, "sample", str(tmp_path / "nope.txt"), "--json")
    assert code == 2 and out == "" and err.count("\n") == 1 and "nope.txt" in err
    path = tmp_path / "runaway.txt"
    path.write_text("S -> S S [0.7] | a [0.3]\n")
    code, out, err = run_cli(capsys, "sample", str(path), "-n", "200", "--max-depth", "15", "--json")
    assert code == 2 and out == "" and err.count("\n") == 1 and "--max-depth 15" in err
    code, _, err = run_cli(capsys, "sample", str(path), "-n", "-1")
    assert code == 2 and "-n" in err
