"""`pgm parse`, `pgm fit` and the grammar stage of `pgm demo`."""

import json
import math

import pytest

from pgm.cli import main
from pgm.grammar import Grammar
from pgm.tree import Tree
from pgm.sim.demos import TICTACTOE_GRAMMAR

GR47 = TICTACTOE_GRAMMAR


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture
def gr47(tmp_path):
    p = tmp_path / "gr47.txt"
    p.write_text(GR47)
    return p


def test_parse_json(capsys, gr47, tmp_path):
    words = "pick_far close place_left open home".split()
    rc, out, err = run(capsys, "parse", gr47, *words, "--json", "--kbest", "3", "--plot", tmp_path / "t.png")
    assert rc == 0
    res = json.loads(out)
    g = Grammar.from_text(GR47)
    want = g.prob("MOVE", ("pick_far", "TO")) * g.prob("TO", ("LEFT", "home"))
    assert res["probability"] == pytest.approx(want, rel=1e-12)
    assert round(res["probability"], 3) == 0.282
    assert res["log_probability"] == pytest.approx(math.log(want), rel=1e-12)
    assert res["n_trees"] == 1 and res["infinite_trees"] is False
    tree = Tree.from_string(res["viterbi"]["tree"])
    assert tree.leaves() == tuple(words)
    assert res["viterbi"]["probability"] == pytest.approx(want)
    assert res["prefix_probability"] == pytest.approx(want)  # no sentence extends this one
    assert [k["probability"] for k in res["kbest"]] == pytest.approx([want])
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_parse_ambiguous_and_human(capsys, tmp_path):
    p = tmp_path / "g.txt"
    p.write_text("S -> S S [0.4] | a [0.6]\n")
    rc, out, _ = run(capsys, "parse", p, "a", "a", "a", "a", "--json", "--kbest", "10")
    res = json.loads(out)
    assert res["n_trees"] == 5 and len(res["kbest"]) == 5
    probs = [k["probability"] for k in res["kbest"]]
    assert probs == sorted(probs, reverse=True)
    assert sum(probs) == pytest.approx(res["probability"], rel=1e-12)
    rc, out, _ = run(capsys, "parse", p, "a", "a")
    assert rc == 0 and "probability" in out and "(S (S a) (S a))" in out


def test_parse_unit_cycle_infinite_trees(capsys, tmp_path):
    p = tmp_path / "g.txt"
    p.write_text("S -> A [0.5] | a [0.5]\nA -> S [0.5] | b [0.5]\n")
    rc, out, _ = run(capsys, "parse", p, "a", "--json")
    res = json.loads(out)
    assert rc == 0 and res["n_trees"] is None and res["infinite_trees"] is True
    assert res["probability"] == pytest.approx(2 / 3)


def test_parse_unparsable(capsys, gr47):
    rc, out, _ = run(capsys, "parse", gr47, "close", "open", "--json")
    res = json.loads(out)
    assert rc == 0 and res["probability"] == 0.0 and res["log_probability"] is None
    assert res["viterbi"] is None and res["n_trees"] == 0 and res["prefix_probability"] == 0.0


@pytest.mark.parametrize("argv,needle", [
    (["pick_far", "zzz"], "'zzz'"),
    (["pick_far", "--kbest", "-1"], "kbest"),
])
def test_parse_bad_input_one_line(capsys, gr47, argv, needle):
    rc, out, err = run(capsys, "parse", gr47, *argv, "--json")
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and needle in err


def test_parse_sentences_file_in_one_batch(capsys, gr47, tmp_path):
    """``--sentences``: every line scored and Viterbi-parsed, equal to one sentence at a time."""
    from pgm.parse import earley

    lines = ["pick_far close place_left open home", "pick_near close place_right open home",
             "pick_far home", "pick_far close place_left open home"]
    f = tmp_path / "s.txt"
    f.write_text("# turns\n" + "\n".join(lines) + "\n")
    rc, out, err = run(capsys, "parse", gr47, "--sentences", f, "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["n_sentences"] == 4 and [" ".join(r["sentence"]) for r in res["sentences"]] == lines
    g = Grammar.from_text(GR47)
    for line, r in zip(lines, res["sentences"]):
        forest = earley(g, line.split())
        ref = forest.viterbi()
        if ref is None:
            assert r["viterbi"] is None and r["probability"] == 0.0 and r["log_probability"] is None
            continue
        assert r["log_probability"] == pytest.approx(forest.log_inside(), rel=1e-12)
        assert Tree.from_string(r["viterbi"]["tree"]) == ref[0]
    rc, out, _ = run(capsys, "parse", gr47, "--sentences", f)
    assert rc == 0 and "(no parse)" in out and out.count("\n") == 4


from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402


@settings(max_examples=20, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # capsys is read out each call
@given(st.lists(st.lists(st.sampled_from(["pick_far", "home", "zz", "open"]), min_size=1, max_size=4),
                min_size=1, max_size=5), st.booleans())
def test_parse_sentences_bad_input_is_one_line(tmp_path_factory, capsys, sents, with_word):
    d = tmp_path_factory.mktemp("s")
    g = d / "g.txt"
    g.write_text(GR47)
    f = d / "s.txt"
    f.write_text("\n".join(" ".join(s) for s in sents) + "\n")
    argv = ["parse", g] + (["home"] if with_word else []) + ["--sentences", f]
    rc, out, err = run(capsys, *argv)
    if with_word:
        assert rc == 2 and "--sentences" in err and err.count("\n") == 1
    elif any("zz" in s for s in sents):
        assert rc == 2 and "'zz'" in err and err.count("\n") == 1
    else:
        assert rc == 0 and err == ""


def test_bad_grammar_files_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("S -> a [0.5] | b [0.2]\n")
    rc, out, err = run(capsys, "parse", bad, "a", "--json")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "sum" in err
    rc, out, err = run(capsys, "parse", tmp_path / "missing.txt", "a", "--json")
    assert rc == 2 and err.count("\n") == 1 and "missing.txt" in err
    seqs = tmp_path / "s.txt"
    seqs.write_text("a\n")
    rc, out, err = run(capsys, "fit", bad, seqs, "--json")
    assert rc == 2 and err.count("\n") == 1


def test_fit_json_and_human(capsys, gr47, tmp_path):
    seqs = tmp_path / "seq.txt"
    seqs.write_text("# three tic-tac-toe turns\n"
                    "pick_far close place_left open home\n"
                    "pick_near close place_right open home\n"
                    "pick_near close place_right open home  # again\n")
    rc, out, _ = run(capsys, "fit", gr47, seqs, "--json", "--plot", tmp_path / "em.png")
    assert rc == 0
    res = json.loads(out)
    fitted = Grammar.from_text(res["grammar"])
    assert fitted.prob("MOVE", ("pick_near", "TO")) == pytest.approx(2 / 3)
    assert fitted.prob("TO", ("RIGHT", "home")) == pytest.approx(2 / 3)
    h = res["history"]
    assert all(b >= a - 1e-12 for a, b in zip(h, h[1:])) and h[-1] == res["log_likelihood"]
    assert res["log_likelihood"] == pytest.approx(math.log(1 / 3 * 1 / 3) + 2 * math.log(2 / 3 * 2 / 3))
    assert (tmp_path / "em.png").exists()
    rc, out, _ = run(capsys, "fit", gr47, seqs, "--iterations", "5")
    assert rc == 0 and "pick_near" in out and "log-likelihood" in out


@pytest.mark.parametrize("line,needle", [("pick_far home", "cannot produce"), ("pick_far zz", "'zz'")])
def test_fit_bad_sequences(capsys, gr47, tmp_path, line, needle):
    seqs = tmp_path / "seq.txt"
    seqs.write_text(line + "\n")
    rc, out, err = run(capsys, "fit", gr47, seqs, "--json")
    assert rc == 2 and out == "" and err.count("\n") == 1 and needle in err


@pytest.mark.slow
def test_demo_stage_quick(capsys, tmp_path):
    rc, out, _ = run(capsys, "demo", "--quick", "--only", "parse", "--out", tmp_path / "rep", "--json")
    assert rc == 0
    stage = json.loads(out)["stages"][0]
    assert set(stage["figures"]) == {"parsing-tree.png", "parsing-em.png"}
    for f in stage["figures"]:
        assert (tmp_path / "rep" / f).stat().st_size > 1000
    res = stage["results"]
    assert res["P(pick_far close place_left open home | GR 4.7) (thesis 0.282)"] == 0.282
    errors = [v for k, v in res.items() if "max |p_fit - p_true|" in k]
    assert len(errors) == 3 and max(errors) < 0.08


def test_tree_plot_draws_figure_4_7_elements(tmp_path):
    from matplotlib.patches import Circle, Rectangle

    from pgm.parse import earley
    from pgm.treeplot import plot_tree

    g = Grammar.from_text(GR47)
    tree, _ = earley(g, "pick_far close place_left open home".split()).viterbi()
    fig = plot_tree(tree, g, path=tmp_path / "t.png")
    ax = fig.axes[0]
    squares = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_linestyle() in ("-", "solid")]
    dashed = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_linestyle() in ("--", "dashed")]
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(squares) == len(tree) == 4          # one square per nonterminal
    assert len(dashed) == 4                         # one dashed box per production used
    assert len(circles) == 2 * len(tree.leaves())   # terminals in the tree and in the sequence
    texts = {t.get_text() for t in ax.texts}
    assert {"0.60", "0.47", "1.00"} <= texts and {"MOVE", "TO", "LEFT"} <= texts
    assert ax.lines  # the solid separating line


@pytest.mark.parametrize("text", ["S -> a S [0.5] | a [0.5]", "S -> S a [0.5] | a [0.5]", "S -> S S [0.5] | a [0.5]"])
def test_parse_2000_words_left_right_recursive_and_refuses_an_ambiguous_one(capsys, tmp_path, text):
    """The memory check extrapolates the chart of the first words: linear for left and right
    recursion (they parse, print the tree and the prefix probability), cubic for S -> S S (a
    one-line refusal instead of gigabytes)."""
    g = tmp_path / "g.txt"
    g.write_text(text + "\n")
    rc, out, err = run(capsys, "parse", g, *(["a"] * 2000), "--json")
    if "S S" in text:
        assert rc == 2 and "GiB" in err and err.count("\n") == 1
        return
    assert rc == 0, err
    res = json.loads(out)
    assert res["log_probability"] == pytest.approx(2000 * math.log(0.5), rel=1e-12)
    assert res["n_trees"] == 1
    tree = Tree.from_string(res["viterbi"]["tree"])
    assert tree.leaves() == ("a",) * 2000 and tree.height == 2000
    assert res["prefix_probability"] == 0.0  # 0.5^1999 underflows, as a probability
