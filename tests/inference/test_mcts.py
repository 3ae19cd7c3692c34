"""Monte Carlo tree search over grammar rewrites (inference/mcts.py)."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.corpora import induction_families
from pgm.errors import ConfigError
from pgm.grammar import canonical_form, least_general_grammar
from pgm.inference.induction import GrammarScorer
from pgm.inference.mcts import MCTSearch
from pgm.models.grammar_prior import GrammarPoissonPrior, MDLPrior
from pgm.parse import log_probability


def test_mcts_finds_the_recursive_reference_grammar_and_a_seed_repeats_the_search():
    """On the repeat family (s (a b)^k e, k = 1..4) the compact recursive grammar is the best
    known one under the MDL prior; three rewrites (chunk, repeat, insert) lead there from GR 4.6."""
    fam = induction_families()["repeat"]
    scorer = GrammarScorer(fam.sequences, MDLPrior())
    search = MCTSearch(MDLPrior(), iterations=4, progress_bar=False)
    res = search.fit(fam.sequences, seed=0, scorer=scorer)
    assert canonical_form(res.map.grammar)[0] == canonical_form(fam.reference)[0]
    assert res.map.log_posterior == pytest.approx(scorer.score(fam.reference).log_posterior, abs=1e-6)
    assert res.log_posterior >= res.map.log_posterior - 1.0          # the Occam window
    assert res.method == "mcts" and res.steps == 4 and len(res.history) == 4
    again = search.fit(fam.sequences, seed=0, scorer=scorer)          # cached scores: cheap
    assert again.grammar.to_text() == res.grammar.to_text()
    assert [r.log_posterior for r in again.history] == [r.log_posterior for r in res.history]


corpora = st.lists(st.lists(st.sampled_from("abc"), min_size=1, max_size=5).map(tuple), min_size=1, max_size=4)


@settings(max_examples=8, deadline=None)
@given(corpora, st.integers(0, 3))
def test_best_grammar_is_never_below_the_start_and_keeps_every_sequence(seqs, seed):
    prior = GrammarPoissonPrior(3, 2, 3)
    scorer = GrammarScorer(seqs, prior)
    start = scorer.score(least_general_grammar(seqs)).log_posterior
    res = MCTSearch(prior, iterations=2, rollout_depth=1, progress_bar=False).fit(seqs, seed=seed, scorer=scorer)
    assert res.map.log_posterior >= start - 1e-9
    assert res.log_posterior >= res.map.log_posterior - 1.0 - 1e-9
    assert bool((log_probability(res.grammar, list(seqs)) > -math.inf).all())
    for rec in res.history:                                          # the trace never goes down
        assert rec.current_log_posterior >= start - 1e-9


def test_mcts_factorises_three_independent_choices():
    """The factor family (go X m Y n Z stop, seven of the eight combinations shown): under MDL
    the reference (three two-way nonterminals) is the best known grammar; it takes three
    abstractions after inserting the demonstrations."""
    fam = induction_families()["factor"]
    scorer = GrammarScorer(fam.sequences, MDLPrior())
    res = MCTSearch(MDLPrior(), iterations=8, progress_bar=False).fit(fam.sequences, seed=0, scorer=scorer)
    assert canonical_form(res.map.grammar)[0] == canonical_form(fam.reference)[0]


def test_a_time_limit_alone_bounds_the_search():
    fam = induction_families()["repeat"]
    res = MCTSearch(MDLPrior(), iterations=None, time_limit=0.05, progress_bar=False).fit(fam.sequences, seed=1)
    assert res.steps == len(res.history) and res.map.log_posterior >= res.initial.log_posterior


bad = st.one_of(
    st.fixed_dictionaries({"iterations": st.one_of(st.integers(max_value=0), st.floats(), st.just(True))}),
    st.fixed_dictionaries({"time_limit": st.one_of(st.floats(max_value=0), st.just(math.inf), st.just(math.nan),
                                                   st.text(max_size=2))}),
    st.fixed_dictionaries({"rollout_depth": st.one_of(st.integers(max_value=-1), st.floats())}),
    st.fixed_dictionaries({"exploration": st.one_of(st.floats(max_value=-1e-9), st.just(math.inf))}),
    st.fixed_dictionaries({"iterations": st.none()}),               # and no time limit: no budget
    st.fixed_dictionaries({"backup": st.text(max_size=4).filter(lambda t: t not in ("max", "mean"))}),
)


@settings(max_examples=40, deadline=None)
@given(bad)
def test_bad_settings_are_config_errors_naming_the_setting(kwargs):
    with pytest.raises(ConfigError) as e:
        MCTSearch(MDLPrior(), **kwargs)
    name = next(iter(kwargs)).replace("_", " ")
    assert name.split()[0] in str(e.value) or "budget" in str(e.value)
