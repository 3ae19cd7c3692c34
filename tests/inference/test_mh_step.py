"""One Metropolis-Hastings move (pgm.inference.mh_step): GrammarMH.fit is a loop over it, the
run-time round-trip check passes on the real operators and catches a broken inverse, and a
torch.Generator (or a seed) makes a chain reproducible whatever ran before."""

from __future__ import annotations

import math
import random

import pytest
import torch

from pgm.grammar import least_general_grammar
from pgm.inference import GrammarMH, mh_step
from pgm.inference.induction import GrammarScorer, InvolutionCheckError, geometric_schedule
from pgm.inference.operators import OPERATORS, ProposalSpace, inverse_choice
from pgm.models.grammar_prior import GrammarPoissonPrior

SEQS = [("a", "b", "c", "d"), ("a", "b", "c", "d"), ("a", "c", "b", "d"), ("b", "a", "c", "d"),
        ("a", "b", "d"), ("a", "b", "c", "c", "d")]
PRIOR = GrammarPoissonPrior(5, 2, 3)


def _columns(history):
    cols = history.as_columns()
    cols.pop("grammar")
    return cols


@pytest.mark.parametrize("exact", [False, True])
def test_fit_is_a_loop_over_mh_step(exact):
    steps = 40
    mh = GrammarMH(PRIOR, steps=steps, exact=exact, progress_bar=False)
    res = mh.fit(SEQS, seed=4)

    scorer = GrammarScorer(SEQS, PRIOR)
    space = ProposalSpace({op: 1.0 for op in OPERATORS})
    gen = torch.Generator().manual_seed(4)
    state = scorer.score(least_general_grammar(SEQS))
    schedule = geometric_schedule(0.3, 0.02, steps)
    ops, accepted, current, proposed = [], [], [], []
    for i in range(steps):
        new_state, st = mh_step(state, scorer, space, gen, temperature=schedule(i), exact=exact)
        assert (new_state is st.proposed) == st.accepted or st.move is None
        assert st.accepted or new_state is state
        ops.append(st.op)
        accepted.append(st.accepted)
        proposed.append(st.proposed.log_posterior if st.proposed else state.log_posterior)
        state = new_state
        current.append(state.log_posterior)
    cols = _columns(res.history)
    assert cols["op"] == ops and cols["accepted"] == accepted
    assert cols["current_log_posterior"] == current and cols["log_posterior"] == proposed
    assert res.accepted == sum(accepted)


def _perturbed_inverse(old, move, space):
    """The real inverse choice with its operator's argument moved to the next element of the
    domain: the inverse program then undoes a different move."""
    data = inverse_choice(old, move, space)
    if data is None:
        return None
    data = dict(data)
    for site in ("merge.pair", "split.nonterminal", "chunk.sequence", "insert.nonterminal"):
        if site in data:
            n = space.domains(move.grammar).size(site.split(".")[0])
            data[site] = torch.tensor((int(data[site]) + 1) % n)
    return data


@pytest.mark.parametrize("exact", [False, True])
def test_check_passes_on_many_random_moves(exact):
    rnd = random.Random(7)
    gen = torch.Generator().manual_seed(7)
    space = ProposalSpace({op: 1.0 for op in OPERATORS})
    moves = 0
    for trial in range(4):
        seqs = [tuple(rnd.choice("abcd") for _ in range(rnd.randint(2, 5))) for _ in range(rnd.randint(3, 6))]
        scorer = GrammarScorer(seqs, PRIOR, likelihood=False, parameters="uniform")
        state = scorer.score(least_general_grammar(seqs))
        for _ in range(120):
            state, st = mh_step(state, scorer, space, gen, temperature=2.0, exact=exact, check=True)
            moves += st.move is not None
    assert moves >= 400


def test_check_passes_with_inside_outside_scores():
    res = GrammarMH(PRIOR, steps=60, progress_bar=False).fit(SEQS, seed=1, check=True)
    assert res.accepted > 0 and len(res.history) == 60


@pytest.mark.parametrize("exact", [False, True])
def test_check_raises_on_a_broken_inverse(exact):
    gen = torch.Generator().manual_seed(0)
    space = ProposalSpace({op: 1.0 for op in OPERATORS})
    scorer = GrammarScorer(SEQS, PRIOR, likelihood=False, parameters="uniform")
    state = scorer.score(least_general_grammar(SEQS))
    # Without the check the broken inverse goes unnoticed: the chain just runs.
    s = state
    for _ in range(30):
        s, _ = mh_step(s, scorer, space, torch.Generator().manual_seed(1), temperature=2.0, exact=exact,
                       inverse=_perturbed_inverse)
    with pytest.raises(InvolutionCheckError):
        for _ in range(200):
            state, _ = mh_step(state, scorer, space, gen, temperature=2.0, exact=exact, check=True,
                               inverse=_perturbed_inverse)


def _summary(res):
    return res.grammar.to_text(), res.log_posterior, res.accepted, _columns(res.history)


def test_a_seed_gives_the_same_chain_whatever_ran_before():
    mh = GrammarMH(PRIOR, steps=30, progress_bar=False)
    torch.manual_seed(123)
    a = _summary(mh.fit(SEQS, seed=5))
    torch.rand(1000)  # consume the global stream
    before = torch.get_rng_state()
    b = _summary(mh.fit(SEQS, seed=5))
    assert torch.equal(torch.get_rng_state(), before)  # the run leaves the global state alone
    assert a == b
    c = _summary(mh.fit(SEQS, generator=torch.Generator().manual_seed(5)))
    assert c == a
    # One generator is one stream: a second run continues it (and differs).
    gen = torch.Generator().manual_seed(5)
    first = _summary(mh.fit(SEQS, generator=gen))
    second = _summary(mh.fit(SEQS, generator=gen))
    assert first == a and second[3]["op"] != first[3]["op"]


def test_mh_step_without_applicable_operator_keeps_the_state():
    # Only merge allowed, and the least-general grammar of one sequence has nothing to merge.
    seqs = [("a", "b")]
    scorer = GrammarScorer(seqs, PRIOR, likelihood=False, parameters="uniform")
    space = ProposalSpace({"merge": 1.0})
    state = scorer.score(least_general_grammar(seqs))
    new, st = mh_step(state, scorer, space, torch.Generator().manual_seed(0), check=True)
    assert new is state and st.move is None and not st.accepted and st.log_alpha == -math.inf


def test_fits_shared_between_scorers_leave_the_chain_and_its_budget_unchanged():
    """Scorers of one corpus share their inside-outside fits (pgm.inference.induction._SHARED_FITS):
    a chain run after another one on the same corpus makes the same moves with the same scores,
    counts the same evaluations (a per-scorer search budget), and every shared score equals a
    fit made from scratch (cache off)."""
    from pgm.inference.induction import clear_shared_fits

    clear_shared_fits()
    mh = GrammarMH(PRIOR, steps=25, progress_bar=False)
    first_scorer, second_scorer = GrammarScorer(SEQS, PRIOR), GrammarScorer(SEQS, PRIOR)
    first = mh.fit(SEQS, seed=7, scorer=first_scorer)
    second = mh.fit(SEQS, seed=7, scorer=second_scorer)      # every fit comes from the first run
    assert _columns(first.history) == _columns(second.history)
    assert first_scorer.evaluations == second_scorer.evaluations > 1
    fresh = GrammarScorer(SEQS, PRIOR, cache=False)
    for rec in second.history:
        if rec.grammar is not None:
            assert fresh.score(rec.grammar).log_likelihood == pytest.approx(rec.log_likelihood, abs=1e-9)
    other = GrammarScorer(SEQS[:-1], PRIOR)                   # another corpus shares nothing
    other.score(least_general_grammar(SEQS[:-1]))
    assert other.evaluations == 1 and other._shared is not first_scorer._shared


def test_canonical_form_is_kept_on_the_grammar_and_returns_fresh_labels():
    from pgm.grammar import Grammar, canonical_form

    g = Grammar.from_text("S -> A B | B A\nA -> a\nB -> b")
    key, labels = canonical_form(g)
    labels["A"] = 99
    again = canonical_form(g)
    assert again[0] == key and again[1]["A"] != 99
    renamed = Grammar.from_text("S -> Y X | X Y\nY -> a\nX -> b")
    assert canonical_form(renamed)[0] == key


@pytest.mark.parametrize("exact", [False, True])
def test_the_compiled_chain_with_its_memos_is_the_traced_chain_without_them(monkeypatch, exact):
    """mh_step's compiled proposals (with the move memo) and the scorer's per-object Score memo
    give the chain that the traced Pyro program gives with a scorer that remembers nothing:
    the same operators, acceptances, scores and log q, float for float."""
    import pgm.inference.induction as ind
    from pgm.inference.operators import generator_as_global_rng, propose_traced

    from pgm.sim.demos import TICTACTOE_TURNS

    seqs = [t for t, c in TICTACTOE_TURNS for _ in range(c)]
    steps = 60

    def chain(scorer):
        res = GrammarMH(PRIOR, steps=steps, exact=exact, progress_bar=False).fit(seqs, seed=3, scorer=scorer)
        return [(r.op, r.accepted, r.log_posterior, r.log_q_forward, r.log_q_reverse, r.current_log_posterior)
                for r in res.history], res.map.log_posterior

    memo = GrammarScorer(seqs, PRIOR)
    fast = chain(memo)
    assert len(memo._scores) < steps      # some proposals were repeats, answered by the memos

    def traced(grammar, space, generator=None):
        with generator_as_global_rng(generator):
            return propose_traced(grammar, space)

    monkeypatch.setattr(ind, "propose_compiled", traced)
    slow = chain(GrammarScorer(seqs, PRIOR, cache=False))
    assert fast == slow
    assert sum(r[1] for r in fast[0]) > 5 and len({r[0] for r in fast[0]}) >= 3


class _CollectorWatch(GrammarScorer):
    """Records whether the cyclic collector ran enabled during each score; raises on request."""

    def __init__(self, *a, fail_after=None, **kw):
        super().__init__(*a, **kw)
        self.enabled, self.fail_after = [], fail_after

    def score(self, grammar, prior=None):
        import gc

        self.enabled.append(gc.isenabled())
        if self.fail_after is not None and len(self.enabled) > self.fail_after:
            raise RuntimeError("scorer failure")
        return super().score(grammar, prior)


def test_the_chain_pauses_the_cyclic_collector_and_restores_its_state():
    import gc

    import pgm.inference.induction as ind

    mh = GrammarMH(PRIOR, steps=15, progress_bar=False)
    assert gc.isenabled()
    sc = _CollectorWatch(SEQS, PRIOR)
    mh.fit(SEQS, seed=0, scorer=sc)
    assert gc.isenabled() and sc.enabled and not any(sc.enabled)
    sc = _CollectorWatch(SEQS, PRIOR, fail_after=5)
    with pytest.raises(RuntimeError, match="scorer failure"):
        mh.fit(SEQS, seed=0, scorer=sc)
    assert gc.isenabled()                       # restored on the way out of an exception
    gc.disable()
    try:                                        # a caller's paused collector stays paused
        mh.fit(SEQS, seed=0, scorer=_CollectorWatch(SEQS, PRIOR))
        assert not gc.isenabled()
    finally:
        gc.enable()
    old, ind.PAUSE_COLLECTOR = ind.PAUSE_COLLECTOR, False
    try:                                        # the switch
        sc = _CollectorWatch(SEQS, PRIOR)
        mh.fit(SEQS, seed=0, scorer=sc)
        assert all(sc.enabled)
    finally:
        ind.PAUSE_COLLECTOR = old


def test_chains_make_no_reference_cycles():
    """What makes the pause safe: with the collector off, chains of both scorers on tic-tac-toe,
    the toolbox and the induction families leave no unreachable object behind (all they drop is
    freed by reference counting)."""
    import gc

    from pgm.corpora import induction_families
    from pgm.inference.incremental import IncrementalScorer
    from pgm.sim.tasks import load_induction_task

    cases = []
    for name in ("tictactoe", "toolbox"):
        t = load_induction_task(name, seed=0)
        cases.append((list(t.sequences), t.weights, t.primitive_connectivity.connectivity))
    cases += [(list(fam.sequences), None, None) for fam in list(induction_families().values())[:3]]
    gc.collect()
    gc.disable()
    try:
        for k, (seqs, weights, conn) in enumerate(cases):
            kw = {} if conn is None else {"connectivity": conn}
            mh = GrammarMH(PRIOR, steps=60, weights=weights, progress_bar=False, **kw)
            for cls in (IncrementalScorer, GrammarScorer):
                mh.fit(seqs, seed=k, scorer=cls(seqs, PRIOR))
                assert gc.collect() == 0, (k, cls.__name__)
    finally:
        gc.enable()
