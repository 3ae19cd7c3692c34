"""Grammar MH never crashes on the thesis corpora, under any prior, and never loses a sequence.

The crash of issue 15: a proposal that cannot parse the data (log-likelihood −inf) was pruned
(:func:`prune_unused` drops its unreachable rules, and with them a terminal of the corpus) and
re-scored, and the re-scoring raised ``UnknownTerminalError``.
"""

import math

import pytest

from pgm.grammar import Grammar
from pgm.inference.induction import GrammarMH, GrammarScorer, Score, prune_unused
from pgm.models.grammar_prior import PRIOR_NAMES, AvgPoissonPrior, make_prior
from pgm.parse import log_probability
from pgm.sim.demos import TICTACTOE_TURNS, TOOLBOX_ORDERS

TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]
_PART = {"S": "screw", "B": "board"}
TOOLBOX = [tuple(x for c in order for x in (f"take_{_PART[c]}", f"close_{_PART[c]}", f"give_{_PART[c]}",
                                              f"open_{_PART[c]}", "home")) for order in TOOLBOX_ORDERS]

# the proposal at which GrammarMH(AvgPoissonPrior()).fit(TTT, seed=2) crashed: N3, the only rule
# set producing place_left, is unreachable, so no turn with place_left has a tree
UNPARSABLE = Grammar.from_text("""
START -> N2 | N4 N7 | N1 N7 | N1 home
N2 -> N8 home | place_right open | N8
N3 -> place_left open | N4 | N2 N3
N1 -> N2 | pick_near close
N7 -> N2 home
N4 -> pick_far close
N8 -> close N2 | pick_near N2
""")


def test_the_crashing_proposal_scores_minus_infinity_and_is_not_pruned():
    scorer = GrammarScorer(TTT, AvgPoissonPrior())
    sc = scorer.score(UNPARSABLE)
    assert sc.log_likelihood == -math.inf
    pruned = prune_unused(sc.grammar)
    assert "place_left" not in pruned.terminals          # what made the re-scoring raise
    assert scorer.score(pruned).log_likelihood == -math.inf   # now a score, not an exception
    assert GrammarMH._pruned(scorer, sc) is sc


def test_a_grammar_missing_an_observed_terminal_has_likelihood_zero():
    g = Grammar.from_text("START -> pick_near close place_right open home")
    for name in PRIOR_NAMES:
        sc = GrammarScorer(TTT, make_prior(name)).score(g)
        assert sc.log_likelihood == -math.inf and sc.log_posterior == -math.inf


def _chains(corpus, prior_name, steps, seeds=50):
    """Short hot chains (T = 3 wanders far from the start) from 50 seeds, one shared cache."""
    mh = GrammarMH(make_prior(prior_name), steps=steps, temperature=3.0, progress_bar=False,
                   keep_grammars=False)
    scorer = mh.scorer(corpus)
    for seed in range(seeds):
        res = mh.fit(corpus, seed=seed, scorer=scorer)
        assert res.steps == steps and len(res.history) == steps
        for g in (res.grammar, res.map.grammar):
            lp = log_probability(g, corpus)
            assert bool((lp > -math.inf).all()), (prior_name, seed, g.to_text())
        assert math.isfinite(res.log_posterior)


@pytest.mark.slow
@pytest.mark.parametrize("prior_name", PRIOR_NAMES)
def test_every_prior_and_50_seeds_run_to_the_end_and_keep_every_sequence(prior_name):
    _chains(TTT, prior_name, steps=5)
    _chains(TOOLBOX, prior_name, steps=2)
