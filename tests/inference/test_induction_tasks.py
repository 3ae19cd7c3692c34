"""Grammar induction on the thesis' tasks (§4.7): scores, search results, baselines."""

import functools
import math
from collections import Counter

import pytest

from inference.induction import (BeamSearch, GrammarMH, GrammarScorer, prune_unused, readable_names)
from models.grammar_prior import GrammarPoissonPrior
from pgm.grammar import Grammar, Production, least_general_grammar
from pgm.parse import log_probability

TTT = ([("pick_far", "close", "place_right", "open", "home")] * 5
       + [("pick_near", "close", "place_right", "open", "home")] * 3
       + [("pick_far", "close", "place_left", "open", "home")] * 4
       + [("pick_near", "close", "place_left", "open", "home")] * 3)

G47 = Grammar.from_text("""
START -> MOVE [1.0]
MOVE -> pick_near TO [0.4] | pick_far TO [0.6]
TO -> LEFT home [0.47] | RIGHT home [0.53]
LEFT -> close place_left open [1.0]
RIGHT -> close place_right open [1.0]
""")


def structure(g):
    return Grammar([Production(p.lhs, p.rhs, 1.0) for p in g.productions], g.start, normalize=True)


def size(g):
    return sum(len(p.rhs) for p in g.productions)


def language(g, max_len=12):
    """Every sentence of positive probability up to ``max_len`` symbols (brute force)."""
    out = set()

    def expand(form):
        if len(form) > max_len:
            return
        for i, s in enumerate(form):
            if s in g.rules:
                for p in g.rules[s]:
                    if p.prob > 0:
                        expand(form[:i] + p.rhs + form[i + 1:])
                return
        out.add(form)

    expand((g.start,))
    return out


def yields(g):
    """Nonterminal -> its single sentence, for nonterminals that produce exactly one."""
    out = {}
    for a in g.nonterminals:
        lang = language(Grammar([Production(p.lhs, p.rhs, p.prob) for p in g.productions], a, normalize=True), 60)
        if len(lang) == 1:
            out[a] = next(iter(lang))
    return out


# --- scores ---------------------------------------------------------------------------------
def test_inside_outside_parameters_of_gr46_are_relative_frequencies():
    sc = GrammarScorer(TTT, GrammarPoissonPrior(5, 2, 3))
    g, ll = sc.fitted(least_general_grammar(TTT))
    c = Counter(TTT)
    for p in g.rules["START"]:
        seq = g.rules[p.rhs[0]][0].rhs
        assert p.prob == pytest.approx(c[seq] / 15, abs=1e-9)
    assert ll == pytest.approx(sum(n * math.log(n / 15) for n in c.values()), abs=1e-9)


def test_worked_check_through_the_scorer():
    """THESIS-NOTES: GR 4.7 has about 2.3× the posterior of GR 4.6 (inside-outside parameters)."""
    sc = GrammarScorer(TTT, GrammarPoissonPrior(5, 2, 3))
    s46, s47 = sc.score(least_general_grammar(TTT)), sc.score(G47)
    assert math.exp(s47.log_posterior - s46.log_posterior) == pytest.approx(2.3, abs=0.1)
    # the cache is keyed by structure: a renamed copy costs no new evaluation
    n = sc.evaluations
    renamed = Grammar([Production({"MOVE": "M", "TO": "T"}.get(p.lhs, p.lhs),
                                  tuple({"MOVE": "M", "TO": "T"}.get(s, s) for s in p.rhs), p.prob)
                       for p in G47.productions], "START")
    assert sc.score(renamed).log_posterior == pytest.approx(s47.log_posterior, abs=1e-12)
    assert sc.evaluations == n


def test_mh_result_is_consistent_with_its_history():
    res = GrammarMH(GrammarPoissonPrior(5, 2, 3), steps=60).fit(TTT, seed=2)
    assert len(res.history) == 60 and res.steps == 60
    assert res.accepted == sum(r.accepted for r in res.history)
    assert res.log_posterior >= res.initial.log_posterior
    assert bool((log_probability(res.grammar, TTT) > -math.inf).all())
    assert res.log_likelihood == pytest.approx(float(log_probability(res.grammar, TTT).sum()), abs=1e-6)
    # the chain's current posterior changes only on accepted steps
    prev = res.initial.log_posterior
    for r in res.history:
        if not r.accepted:
            assert r.current_log_posterior == prev
        else:
            assert r.current_log_posterior == r.log_posterior
        prev = r.current_log_posterior


def test_prune_unused_keeps_the_likelihood():
    g = Grammar.from_text("S -> A [1.0] | B [0.0]\nA -> a b [1.0]\nB -> b [1.0]")
    p = prune_unused(g)
    assert set(p.nonterminals) == {"S", "A"}
    assert float(log_probability(p, [("a", "b")])[0]) == pytest.approx(0.0)


def test_readable_names_are_unique_and_parseable():
    g = readable_names(G47)
    assert g.start == "START" and len(set(g.nonterminals)) == len(g.nonterminals)
    assert "CLOSE_PLACE_LEFT_OPEN" in g.nonterminals and "CLOSE_PLACE_RIGHT_OPEN" in g.nonterminals
    assert "PICK_NEAR_OR_PICK_FAR" in g.nonterminals
    assert Grammar.from_text(g.to_text()) == g
    assert structure(g).isomorphic(structure(G47))


def test_beam_search_improves_on_the_least_general_grammar():
    res = BeamSearch(GrammarPoissonPrior(5, 2, 3), width=2, max_evaluations=150).fit(TTT)
    assert res.log_posterior > res.initial.log_posterior
    assert bool((log_probability(res.grammar, TTT) > -math.inf).all())


# --- the thesis' tasks on the simulated demonstrations --------------------------------------
@functools.lru_cache(maxsize=None)
def _task(name):
    from pgm.cli.induce import load_induction_task

    return load_induction_task(name, seed=0)


def tictactoe_success(res, task):
    """GR 4.7 up to names, or a grammar of GR 4.7's fit (same likelihood) that produces exactly the
    four observed turns and is smaller or scores at least as well under the same posterior."""
    sc = GrammarScorer(task.sequences, GrammarPoissonPrior(5, 2, 3))
    ref = sc.score(G47)
    g = res.grammar
    if language(g) != set(task.sequences):
        return False
    if structure(g).isomorphic(structure(G47)):
        return True
    return (abs(res.log_likelihood - ref.log_likelihood) < 1e-6
            and (size(g) <= size(G47) or res.log_posterior >= ref.log_posterior - 1e-9))


@pytest.mark.slow
def test_tictactoe_finds_gr47_or_an_equal_fit_smaller_grammar_in_most_seeds():
    from pgm.cli.induce import induce

    task = _task("tictactoe")
    assert len(task.sequences) == 15 and len(set(task.sequences)) == 4
    wins = []
    for seed in range(5):
        res, _ = induce(task, task.primitive_connectivity.connectivity, seed=seed)
        wins.append(tictactoe_success(res, task))
    print("tictactoe success per seed:", wins)
    assert sum(wins) >= 3, wins


BOARD = ("take_board", "close_board", "give_board", "open_board", "home")
SCREW = ("take_screw", "close_screw", "give_screw", "open_screw", "home")


@pytest.mark.slow
def test_toolbox_abstracts_board_and_screw_turns():
    from pgm.cli.induce import induce

    task = _task("toolbox")
    assert len(task.sequences) == 3 and all(len(s) == 40 for s in task.sequences)
    found = []
    for seed in range(2):
        res, _ = induce(task, task.primitive_connectivity.connectivity, seed=seed)
        assert bool((log_probability(res.grammar, task.sequences) > -math.inf).all())
        ys = set(yields(res.grammar).values())
        found.append(BOARD in ys and SCREW in ys)
    print("toolbox abstraction per seed:", found)
    assert any(found), found
