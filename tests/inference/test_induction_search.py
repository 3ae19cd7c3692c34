"""The data-driven search (inference/search.py) and the corpus families (pgm/corpora.py)."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.corpora import FAMILY_NAMES, induction_families
from pgm.grammar import Grammar, least_general_grammar
from pgm.inference.induction import GrammarMH, GrammarScorer
from pgm.inference.search import DataDrivenSearch, chunk_candidates, neighbours
from pgm.inference.tasks import held_out_scores
from pgm.models.grammar_prior import MDLPrior
from pgm.parse import log_probability


def produces_all(g, seqs):
    return bool((log_probability(g, seqs) > -math.inf).all())


def test_every_family_reference_produces_its_corpus_and_held_out_sequences():
    fams = induction_families()
    assert tuple(fams) == FAMILY_NAMES
    for f in fams.values():
        assert produces_all(f.reference, list(f.sequences)), f.name
        assert not set(f.held_out) & set(f.sequences), f.name
        if f.held_out:
            assert produces_all(f.reference, list(f.held_out)), f.name
            assert not produces_all(least_general_grammar(f.sequences), list(f.held_out))


words = st.lists(st.lists(st.sampled_from("abc"), min_size=1, max_size=5).map(tuple), min_size=1, max_size=4)


@settings(max_examples=25, deadline=None)
@given(words)
def test_every_compound_rewrite_keeps_every_sequence(seqs):
    """The rewrites only generalise: each neighbour of the least-general grammar, and each
    neighbour of those, still produces every sequence."""
    g = least_general_grammar(seqs)
    level1 = [h for _, h in neighbours(g)]
    for h in level1:
        assert produces_all(h, seqs), h.to_text()
    for h in level1[:3]:
        for _, h2 in neighbours(h):
            assert produces_all(h2, seqs), h2.to_text()


def test_chunk_candidates_are_repeated_and_bounded():
    g = Grammar.from_text("S -> a b c a b | c a b d")
    cands = chunk_candidates(g)
    assert ("a", "b") in cands and ("c", "a", "b") in cands
    assert all(len(c) >= 2 for c in cands)
    long = Grammar.from_text("S -> " + " ".join(f"t{i % 7}" for i in range(300)))
    assert all(len(c) <= 8 for c in chunk_candidates(long)) and len(chunk_candidates(long)) <= 40


def test_search_reaches_the_recursive_grammar_the_thesis_chain_misses():
    f = induction_families()["repeat"]
    prior = MDLPrior()
    scorer = GrammarScorer(f.sequences, prior)
    ref = scorer.score(f.reference).log_posterior
    res = DataDrivenSearch(prior, polish_steps=0, progress_bar=False).fit(f.sequences, scorer=scorer)
    assert res.log_posterior >= ref - 1e-6
    recursive = [a for a in res.grammar.nonterminals if any(a in p.rhs for p in res.grammar.rules[a])]
    assert recursive
    assert produces_all(res.grammar, list(f.held_out))     # one more repetition than shown
    mh = GrammarMH(prior, steps=60, progress_bar=False).fit(f.sequences, seed=0, scorer=scorer)
    assert mh.log_posterior < ref - 1.0


def test_held_out_scores_match_the_parser_and_zero_probability_is_none():
    g = Grammar.from_text("S -> a S [0.5] | a [0.5]")
    out = held_out_scores(g, [("a", "a"), ("a",), ("b",), ("a", "b")])
    assert out["held_out_log_probabilities"][:2] == pytest.approx([2 * math.log(0.5), math.log(0.5)])
    assert out["held_out_log_probabilities"][2:] == [None, None]
    assert out["held_out_log_likelihood"] is None and out["held_out_produced"] == 2 and out["held_out_n"] == 4
    assert held_out_scores(g, [("a",)])["held_out_log_likelihood"] == pytest.approx(math.log(0.5))


def test_names_describe_what_a_nonterminal_produces():
    from pgm.inference.naming import readable_names

    fams = induction_families()
    named = {name: readable_names(f.reference) for name, f in fams.items()}
    for name, g in named.items():
        assert Grammar.from_text(g.to_text()) == g
        assert g.isomorphic(fams[name].reference)
    assert "A_B_REPEAT" in named["repeat"].nonterminals                  # R -> a b R | a b
    assert {"X1_OR_X2", "Y1_OR_Y2", "Z1_OR_Z2"} <= set(named["factor"].nonterminals)
    assert {"P_OR_Q", "U_P_OR_Q_V", "U_P_OR_Q_V_REPEAT"} <= set(named["nested"].nonterminals)
    # B -> b C | C, C -> c D, D -> d e | e: optional b, then c, optional d, then e
    assert {"OPT_B_C_OPT_D_E", "C_OPT_D_E", "OPT_D_E"} == set(named["optional"].nonterminals) - {"START"}
    long = readable_names(Grammar.from_text("S -> T T\nT -> take_board close_board give_board open_board home"))
    assert "TAKE_BOARD_ETC_HOME" in long.nonterminals                    # elided, and says so
    # a recursion whose base differs from the repeated block, and its left-recursive mirror
    assert readable_names(Grammar.from_text("S -> s N2 e\nN2 -> b a N2 | b")).nonterminals == ("S", "B_A_REPEAT_THEN_B")
    assert readable_names(Grammar.from_text("S -> N2 e\nN2 -> N2 a | b")).nonterminals == ("S", "B_THEN_A_REPEAT")
    # alternatives of several words, and a mutual recursion named by its shortest yield
    assert "ALT_A_OR_B_C_OR_E" in readable_names(Grammar.from_text("S -> N1 N1\nN1 -> a | b c | e")).nonterminals
    assert set(readable_names(Grammar.from_text("S -> A\nA -> a B | c\nB -> b A | d")).nonterminals) == \
        {"S", "LIKE_C", "LIKE_D"}


def test_acceptance_summary_accounts_for_every_proposal():
    from pgm.inference.induction import acceptance_summary
    from pgm.models.grammar_prior import GrammarPoissonPrior
    from pgm.sim.demos import TICTACTOE_TURNS

    turns = [t for t, c in TICTACTOE_TURNS for _ in range(c)]
    res = GrammarMH(GrammarPoissonPrior(5, 2, 3), steps=40, temperature=0.5, progress_bar=False).fit(turns, seed=3)
    s = acceptance_summary(res.history)
    kinds = ("accepted", "no_move", "zero_likelihood", "no_reverse", "uphill_rejected", "downhill_rejected")
    assert s["total"]["proposed"] == 40 == sum(s["total"][k] for k in kinds)
    assert s["total"]["accepted"] == res.accepted
    assert sum(row["proposed"] for row in s["by_op"].values()) == 40
    for r in res.history:   # an uphill move whose proposal ratio does not penalise it is always taken
        if r.op and r.log_posterior >= r.current_log_posterior and r.log_q_reverse >= r.log_q_forward > -math.inf:
            assert r.accepted


def test_patience_three_crosses_the_valley_to_the_factored_optional_grammar():
    """On the `optional` family under the MDL prior the flat grammar (every demonstration one START
    production) is the first improvement; the rewrites after it lower the posterior for two rounds
    before factoring `a ... e` out and turning the optional `d` into recursion pays.  The default
    patience (3) gets there, within 1 nat of a hand-written factored grammar or better; patience 2
    stops below it.  The oracle grammar is scored by the same scorer, no number is copied."""
    fam = induction_families()["optional"]
    scorer = GrammarScorer(fam.sequences, MDLPrior())
    factored = scorer.score(Grammar.from_text("START -> a X e\nX -> X d | b c | c")).log_posterior
    flat = scorer.score(Grammar.from_text("START -> " + " | ".join(" ".join(s) for s in set(fam.sequences))))
    assert factored > flat.log_posterior + 5.0     # the structure is worth finding
    default = DataDrivenSearch(MDLPrior(), polish_steps=0, progress_bar=False).fit(fam.sequences, scorer=scorer)
    assert default.log_posterior >= factored - 1.0 and produces_all(default.grammar, list(fam.sequences))
    short = DataDrivenSearch(MDLPrior(), patience=2, polish_steps=0, progress_bar=False).fit(fam.sequences,
                                                                                           scorer=scorer)
    assert short.log_posterior < factored - 1.0
    # the search's default scorer (the chain's incremental one) finds the same grammar with the same score
    again = DataDrivenSearch(MDLPrior(), polish_steps=0, progress_bar=False).fit(fam.sequences)
    assert again.log_posterior == pytest.approx(default.log_posterior, abs=1e-9)
    assert again.grammar.to_text() == default.grammar.to_text()
