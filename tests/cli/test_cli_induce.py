"""``pgm induce`` end to end on small data (in-process)."""

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.cli import main
from pgm.grammar import Grammar
from pgm.parse import log_probability

TURNS = """# four tic-tac-toe turns
pick_far close place_right open home
pick_near close place_right open home
pick_far close place_left open home   # a comment
pick_near close place_left open home

pick_far close place_right open home
"""


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def turns(tmp_path):
    p = tmp_path / "turns.txt"
    p.write_text(TURNS)
    return p


def test_induce_data_json_shape(capsys, turns, tmp_path):
    png = tmp_path / "ind.png"
    code, out, err = run_cli(capsys, "induce", "--data", str(turns), "--method", "mh", "--steps", "40", "--seed",
                             "3", "--json", "--plot", str(png))
    assert code == 0, err
    res = json.loads(out)
    for key in ("grammar", "log_posterior", "best_step", "accepted", "steps", "prior", "pretty"):
        assert key in res
    assert res["steps"] == 40 and 0 <= res["accepted"] <= 40 and 0 <= res["best_step"] <= 40
    g = Grammar.from_text(res["grammar"])
    seqs = [tuple(line.split("#")[0].split()) for line in TURNS.splitlines() if line.split("#")[0].strip()]
    ll = log_probability(g, seqs)
    assert bool((ll > float("-inf")).all())          # the best grammar still produces every demonstration
    assert res["log_likelihood"] == pytest.approx(float(ll.sum()), abs=1e-6)
    assert len(res["history"]["op"]) == 40
    assert png.stat().st_size > 10_000


def test_induce_is_reproducible_and_beam_runs(capsys, turns):
    a = json.loads(run_cli(capsys, "induce", "--data", str(turns), "--steps", "8", "--seed", "5", "--json")[1])
    b = json.loads(run_cli(capsys, "induce", "--data", str(turns), "--steps", "8", "--seed", "5", "--json")[1])
    assert a["grammar"] == b["grammar"] and a["history"] == b["history"]
    code, out, err = run_cli(capsys, "induce", "--data", str(turns), "--method", "beam", "--seed", "0", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["method"] == "beam" and res["log_posterior"] >= res["initial_log_posterior"]


def test_induce_occam_window_and_chains(capsys, turns):
    from pgm.models.grammar_prior import description_length

    mh = ("induce", "--data", str(turns), "--method", "mh")
    m = json.loads(run_cli(capsys, *mh, "--steps", "40", "--seed", "1", "--occam-window", "0", "--json")[1])
    assert m["log_posterior"] == pytest.approx(m["map_log_posterior"], abs=1e-12)
    o = json.loads(run_cli(capsys, *mh, "--steps", "40", "--seed", "1", "--json")[1])
    assert o["map_log_posterior"] == pytest.approx(m["map_log_posterior"], abs=1e-12)   # same chain
    assert o["map_log_posterior"] - 1.0 <= o["log_posterior"] <= o["map_log_posterior"]
    assert (description_length(Grammar.from_text(o["grammar"]))
            <= description_length(Grammar.from_text(m["grammar"])) + 1e-9)
    c = json.loads(run_cli(capsys, *mh, "--steps", "20", "--chains", "3", "--seed", "1", "--json")[1])
    assert c["steps"] == 60 and len(c["history"]["op"]) == 60
    code, out, err = run_cli(capsys, *mh, "--steps", "10", "--init", "beam", "--occam-window", "0", "--json")
    assert code == 0, err
    bi = json.loads(out)
    beam = json.loads(run_cli(capsys, "induce", "--data", str(turns), "--method", "beam", "--json")[1])
    assert bi["init"] == "beam" and bi["initial_log_posterior"] == pytest.approx(beam["log_posterior"], abs=1e-9)
    assert bi["log_posterior"] >= beam["log_posterior"] - 1e-9
    for bad in (("--chains", "0"), ("--occam-window", "-1")):
        code, out, err = run_cli(capsys, *mh, "--steps", "5", *bad)
        assert code == 2 and err.strip()


@pytest.mark.parametrize("prior", ["mdl", "poisson-mdl", "avg-poisson"])
def test_induce_other_priors(capsys, turns, prior):
    code, out, err = run_cli(capsys, "induce", "--data", str(turns), "--prior", prior, "--steps", "5", "--json")
    assert code == 0, err
    assert json.loads(out)["prior"] == prior


def test_induce_odd_but_valid_sequences(capsys, tmp_path):
    p = tmp_path / "odd.txt"
    p.write_text("START N1 a->b\nx\nx\n'q' [r] N1\nDEMO1 DEMO1 DEMO1 x\n")
    code, out, err = run_cli(capsys, "induce", "--data", str(p), "--steps", "30", "--json")
    assert code == 0, err
    g = Grammar.from_text(json.loads(out)["grammar"])
    seqs = [tuple(line.split()) for line in p.read_text().splitlines()]
    assert bool((log_probability(g, seqs) > float("-inf")).all())


def test_induce_single_short_sequence(capsys, tmp_path):
    p = tmp_path / "one.txt"
    p.write_text("a\n")
    code, out, err = run_cli(capsys, "induce", "--data", str(p), "--steps", "5", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["accepted"] == 0 and Grammar.from_text(res["grammar"]).terminals == ("a",)


@pytest.mark.parametrize("argv, needle", [
    (["--data", "/nonexistent/x.txt"], "x.txt"),
    (["--task", "chess"], "unknown induction task"),
    (["--data", "EMPTY", "--steps", "-1"], "steps"),
    (["--data", "EMPTY"], "no sequences"),
    (["--data", "TURNS", "--eta-length", "0"], "eta-length"),
    (["--data", "TURNS", "--weights", "merge=1,jump=2"], "operator"),
    (["--data", "TURNS", "--t0", "-1"], "temperature"),
])
def test_induce_bad_input_exits_2_with_one_line(capsys, tmp_path, turns, argv, needle):
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n\n")
    argv = [str(empty) if a == "EMPTY" else str(turns) if a == "TURNS" else a for a in argv]
    code, out, err = run_cli(capsys, "induce", *argv, "--json")
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_induce_library_names_must_match(capsys, tmp_path, turns):
    import torch

    from pgm.io import save_library
    from pgm.promp import Library, ProMP

    z = torch.linspace(0, 1, 30, dtype=torch.float64)[:, None]
    prim = ProMP.fit([z * (1 + 0.1 * k) for k in range(5)], n_basis=5)
    lib = Library((prim, prim), names=("pick_far", "close"))
    path = tmp_path / "lib.json"
    save_library(path, lib)
    code, out, err = run_cli(capsys, "induce", "--data", str(turns), "--library", str(path), "--json")
    # one line naming the sequence's terminal that the library lacks
    assert code == 2 and "'place_right'" in err and "library" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_demo_stage_quick(tmp_path):
    from pgm.cli.demo import DemoContext
    from pgm.cli.induce import demo_stage

    ctx = DemoContext(out=tmp_path, seed=0, quick=True)
    res = demo_stage(ctx)
    assert res["n_sequences"] == 15 and res["steps"] == 150
    assert (tmp_path / "induction_tictactoe.png").stat().st_size > 10_000
    assert (tmp_path / "induction_connectivity.png").stat().st_size > 10_000
    g = ctx.shared["induced_grammar"]
    from pgm.sim.demos import make_demos, sequences

    assert bool((log_probability(g, sequences(make_demos("tictactoe", seed=0))) > float("-inf")).all())


# --- pgm fit --prior: the score induction maximises, for any grammar ---------------------------
def test_fit_prior_reports_the_mdl_score_by_hand(capsys, tmp_path):
    g = tmp_path / "g.txt"
    g.write_text("START -> a b [0.5] | a [0.5]\n")
    s = tmp_path / "s.txt"
    s.write_text("a b\na\na\n")
    code, out, err = run_cli(capsys, "fit", str(g), str(s), "--prior", "mdl", "--json")
    assert code == 0, err
    res = json.loads(out)
    # 2 terminals + 1 nonterminal, productions of lengths 2 and 1: (1+2 + 1+1) log2(3) bits;
    # the Dirichlet(1) density of a two-production rule is log(1!) = 0
    import math
    assert res["log_prior"] == pytest.approx(-5 * math.log2(3), abs=1e-12)
    assert res["log_likelihood"] == pytest.approx(math.log(1 / 3) + 2 * math.log(2 / 3), abs=1e-9)
    assert res["log_posterior"] == pytest.approx(res["log_prior"] + res["log_likelihood"], abs=1e-12)


def test_fit_prior_holds_a_grammar_against_the_induced_one(capsys, turns, tmp_path):
    code, out, err = run_cli(capsys, "induce", "--data", str(turns), "--prior", "mdl", "--steps", "30",
                             "--seed", "1", "--json")
    assert code == 0, err
    ind = json.loads(out)
    g = tmp_path / "induced.txt"
    g.write_text(ind["grammar"])
    code, out, err = run_cli(capsys, "fit", str(g), str(turns), "--prior", "mdl", "--json")
    assert code == 0, err
    fit = json.loads(out)
    # the MDL prior depends on the structure only; EM from induction's estimate cannot lose likelihood
    assert fit["log_prior"] == pytest.approx(ind["log_prior"], abs=1e-9)
    assert fit["log_likelihood"] >= ind["log_likelihood"] - 1e-6
    assert fit["log_likelihood"] == pytest.approx(ind["log_likelihood"], abs=1e-3)
    code, out, err = run_cli(capsys, "fit", str(g), str(turns), "--prior", "mdl", "--eta-length", "-1", "--json")
    assert code == 2 and "eta-length" in err and out == ""


# a block repeated one to three times: the corpus whose compact grammar is one recursive rule
BLOCKS = "s a b e\ns a b a b e\ns a b a b e\ns a b a b a b e\n"


def _blocks(tmp_path, held="s a b a b a b a b e\nq e\n"):
    """The BLOCKS corpus and a held-out file (one block more than shown; a sequence with an unknown terminal)."""
    data, held_path = tmp_path / "blocks.txt", tmp_path / "held.txt"
    data.write_text(BLOCKS)
    held_path.write_text(held)
    return data, held_path


def test_induce_held_out_reports_the_log_likelihood_of_left_out_sequences(capsys, tmp_path):
    data, held = _blocks(tmp_path)
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--method", "search", "--prior", "mdl",
                             "--steps", "0", "--held-out", str(held), "--seed", "0", "--json")
    assert code == 0, err
    res = json.loads(out)
    g = Grammar.from_text(res["grammar"])
    lp = float(log_probability(g, [("s", "a", "b", "a", "b", "a", "b", "a", "b", "e")])[0])
    assert math.isfinite(lp)                        # the recursion produces one block more than shown
    assert res["held_out_log_probabilities"] == [pytest.approx(lp, abs=1e-9), None]   # q is unknown
    assert res["held_out_log_likelihood"] is None and res["held_out_produced"] == 1 and res["held_out_n"] == 2
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--held-out", str(tmp_path / "missing.txt"),
                             "--json")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1


def test_induce_mcts_recovers_the_recursion_and_generalises(capsys, tmp_path):
    data, held = _blocks(tmp_path, "s a b a b a b a b e\n")
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--method", "mcts", "--prior", "mdl",
                             "--steps", "4", "--held-out", str(held), "--seed", "0", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["method"] == "mcts" and res["steps"] == 4 and len(res["history"]["op"]) == 4
    assert res["map_log_posterior"] >= res["initial_log_posterior"]
    assert res["held_out_produced"] == 1 and math.isfinite(res["held_out_log_likelihood"])


@settings(max_examples=10, deadline=None)
@given(st.one_of(
    st.tuples(st.just("--time-limit"), st.sampled_from(["0", "-2", "nan", "inf", "-inf", "1e-400"]),
              st.sampled_from(["mcts"])),
    st.tuples(st.just("--time-limit"), st.sampled_from(["1", "0.5"]), st.sampled_from(["mh", "beam", "search"])),
    st.tuples(st.just("--steps"), st.sampled_from(["0", "-1", "-30"]), st.just("mcts")),
    st.tuples(st.just("--time-limit"), st.sampled_from(["soon", "1s", ""]), st.just("mcts")),
))
def test_induce_mcts_bad_budget_exits_2_with_one_line(flag_value_method):
    """A bad MCTS budget (or --time-limit without --method mcts) is one line on stderr, exit 2."""
    import contextlib
    import io

    flag, value, method = flag_value_method
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()) as out:
        code = main(["induce", "--data", "/nonexistent/never-read.txt", "--method", method, f"{flag}={value}",
                     "--json"])
    assert code == 2 and out.getvalue() == ""
    assert len(err.getvalue().strip().splitlines()) == 1
    assert flag.lstrip("-") in err.getvalue() or "argument" in err.getvalue()


def test_default_method_with_data_is_the_search_and_reaches_the_compact_grammar(capsys, tmp_path):
    """A user's plain `pgm induce --data` runs the data-driven search: on the repeated-block corpus
    under the MDL prior it reports a grammar within 1 nat of the recursive reference (scored by
    `pgm fit --prior`), which the thesis chain's default run stays far below (docs/induction-search.md)."""
    data, _ = _blocks(tmp_path)
    ref = tmp_path / "ref.txt"
    ref.write_text("START -> s R e\nR -> a b R | a b\n")
    code, out, err = run_cli(capsys, "fit", str(ref), str(data), "--prior", "mdl", "--json")
    assert code == 0, err
    reference = json.loads(out)["log_posterior"]
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--prior", "mdl", "--steps", "0", "--seed", "0",
                             "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["method"] == "search" and res["init"] is None
    assert res["log_posterior"] >= reference - 1.0
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--steps", "3", "--chains", "1", "--json")
    assert code == 0, err
    assert json.loads(out)["method"] == "mh"          # a chain option alone selects the thesis chain


@settings(max_examples=8, deadline=None)
@given(st.sampled_from([("--chains", "2"), ("--chains", "1"), ("--init", "lgg"), ("--init", "beam")]),
       st.sampled_from([("--method", "search"), ("--method", "beam"), ("--method", "mcts")]))
def test_chain_options_with_another_method_exit_2_with_one_line(option, method):
    """--chains and --init configure the thesis chain only (alone they select it): with another
    method they are refused in one line naming the option, before any file is read."""
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()) as out:
        code = main(["induce", "--data", "/nonexistent/never-read.txt", *method, *option, "--json"])
    assert code == 2 and out.getvalue() == ""
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and option[0] in lines[0] and "--method mh" in lines[0]


def test_text_output_reports_the_held_out_sequences(capsys, tmp_path):
    data, held = _blocks(tmp_path)
    code, out, err = run_cli(capsys, "induce", "--data", str(data), "--prior", "mdl", "--steps", "0",
                             "--held-out", str(held), "--seed", "0")
    assert code == 0, err
    assert out.startswith("best grammar (search:")
    assert "held-out: 1 of 2 sequences produced, log-likelihood -inf" in out     # q is not a known terminal
