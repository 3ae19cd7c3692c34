"""The compiled (vectorised) sampler against brute-force tree enumeration.

Exact sentence probabilities come from enumerating every tree with at most ``BUDGET``
productions and summing per sentence.  Only sentences all of whose trees fit in the budget are
listed (for the grammars below the sentence length fixes the number of productions); the
remaining mass, known exactly as one minus the listed mass, forms the lumped "other" bin.
"""

from __future__ import annotations

import math
from collections import defaultdict

import pytest
import torch

from pgm.models.anbn import anbn_grammar
from pgm.compiled import log_prob_counts, sample
from pgm.errors import DataError, RecursionLimitError
from pgm.grammar import Grammar, derivation_from_tree, enumerate_trees
from pgm.testing import assert_discrete_gof

FAILURE = 1e-3  # per-test false-alarm rate of the chi-square tests

GR_2_1 = Grammar.from_text("START -> A [1.0]\nA -> a b [0.7] | a A b [0.3]")
# GR 5.1 with the c-productions of THESIS-NOTES: cAb and aAc.
GR_5_1 = anbn_grammar()
# Ambiguous: a sentence of length L has Catalan(L-1) trees, each with 2L-1 productions.
AMBIGUOUS = Grammar.from_text("S -> S S [0.3] | a [0.5] | b [0.2]")
# Terminals between and after nonterminals, a unit production, two levels.
MIXED = Grammar.from_text("""
    START -> x B y C z [0.5] | C [0.3] | B B w [0.2]
    B -> b [0.6] | u C v [0.4]
    C -> c [0.7] | c c [0.3]
""")


def exact_sentence_probs(grammar: Grammar, budget: int, complete_if) -> dict[tuple, float]:
    """Sum π(T) over enumerated trees per sentence; keep sentences for which ``complete_if``."""
    probs: dict[tuple, float] = defaultdict(float)
    for tree, lp in enumerate_trees(grammar, budget):
        probs[tree.leaves()] += math.exp(lp)
    return {s: p for s, p in probs.items() if complete_if(s)}


def test_enumeration_oracle_matches_closed_form_of_gr_2_1():
    # P(a^n b^n) = 0.7 * 0.3^(n-1): checks the oracle itself.
    exact = exact_sentence_probs(GR_2_1, 12, lambda s: True)
    assert len(exact) == 11
    for n in range(1, 12):
        assert exact[("a",) * n + ("b",) * n] == pytest.approx(0.7 * 0.3 ** (n - 1), rel=1e-12)


@pytest.mark.parametrize("grammar, budget, complete_if", [
    (GR_2_1, 12, lambda s: True),
    (GR_5_1, 9, lambda s: True),
    (AMBIGUOUS, 11, lambda s: 2 * len(s) - 1 <= 11),
    (MIXED, 6, lambda s: True),
])
def test_sentence_frequencies_match_exact_probabilities(grammar, budget, complete_if):
    exact = exact_sentence_probs(grammar, budget, complete_if)
    batch = sample(grammar, 8000, generator=torch.Generator().manual_seed(1))
    assert not batch.truncated.any()
    assert_discrete_gof(batch.sentences_as_tuples(), exact, FAILURE)


def test_gr_5_1_has_average_length_8():
    batch = sample(GR_5_1, 20000, generator=torch.Generator().manual_seed(2))
    lengths = batch.lengths.to(torch.float64)
    # Length 2K with K ~ Geometric(1/4) on {1, 2, ...}: mean 8, variance 4 * 12 = 48.
    se = math.sqrt(48 / 20000)
    assert abs(lengths.mean().item() - 8.0) < 4 * se


@pytest.mark.parametrize("grammar", [GR_5_1, AMBIGUOUS, MIXED])
def test_batch_fields_agree_with_the_trees(grammar):
    batch = sample(grammar, 1000, generator=torch.Generator().manual_seed(3))
    assert batch.counts.dtype == torch.long and batch.log_prob.dtype == torch.float64
    lp_counts = log_prob_counts(grammar, batch.counts)
    for i in range(len(batch)):
        tree = batch.tree(i)
        assert tree.leaves() == batch.sentence(i)
        assert int(batch.lengths[i]) == len(tree.leaves())
        d = batch.derivations[i]
        assert derivation_from_tree(grammar, tree) == d[d >= 0].tolist()
        assert batch.log_prob[i].item() == pytest.approx(tree.log_prob(grammar), abs=1e-12)
        assert lp_counts[i].item() == pytest.approx(tree.log_prob(grammar), abs=1e-12)
    # Padding is -1 beyond each sentence / derivation.
    mask = torch.arange(batch.sentences.shape[1]) >= batch.lengths[:, None]
    assert (batch.sentences[mask] == -1).all() and (batch.sentences[~mask] >= 0).all()
    assert batch.counts.sum(1).tolist() == (batch.derivations >= 0).sum(1).tolist()


def test_every_tree_of_the_enumeration_can_be_scored_and_is_sampled_at_its_rate():
    # Tree-level (not only sentence-level) agreement on the ambiguous grammar.
    trees = {str(t): math.exp(lp) for t, lp in enumerate_trees(AMBIGUOUS, 7)}
    batch = sample(AMBIGUOUS, 8000, generator=torch.Generator().manual_seed(4))
    assert_discrete_gof([str(batch.tree(i)) for i in range(len(batch))], trees, FAILURE)


def test_per_sample_probabilities():
    # Two policies in one batch: rows alternate between them.
    p1 = GR_2_1.prob_tensor()
    p2 = torch.tensor([1.0, 0.2, 0.8], dtype=torch.float64)
    n = 10000
    probs = torch.stack([p1, p2]).repeat(n // 2, 1)
    batch = sample(GR_2_1, n, probs=probs, generator=torch.Generator().manual_seed(5))
    sents = batch.sentences_as_tuples()
    g2 = GR_2_1.with_probs(p2)
    for grammar, rows in ((GR_2_1, range(0, n, 2)), (g2, range(1, n, 2))):
        exact = exact_sentence_probs(grammar, 30, lambda s: True)
        assert_discrete_gof([sents[i] for i in rows], exact, FAILURE)
    expected = log_prob_counts(probs, batch.counts)
    assert torch.allclose(batch.log_prob, expected, atol=1e-12)
    # Unnormalised rows are normalised per left-hand side.
    b2 = sample(GR_2_1, 10, probs=p2 * 3, generator=torch.Generator().manual_seed(6))
    b3 = sample(GR_2_1, 10, probs=p2, generator=torch.Generator().manual_seed(6))
    assert torch.equal(b2.derivations, b3.derivations)
    assert torch.allclose(b2.log_prob, b3.log_prob, atol=1e-12)


def test_zero_probability_productions_are_never_drawn():
    g = Grammar.from_text("START -> A [1.0]\nA -> a A b [0.0] | c A b [0.5] | a A c [0.0] | a b [0.5]")
    batch = sample(g, 5000, generator=torch.Generator().manual_seed(7))
    assert (batch.counts[:, 1] == 0).all() and (batch.counts[:, 3] == 0).all()
    assert torch.isfinite(batch.log_prob).all()


def test_log_prob_counts_gradient_is_the_score_function():
    probs = GR_5_1.prob_tensor().clone().requires_grad_(True)
    batch = sample(GR_5_1, 50, generator=torch.Generator().manual_seed(8))
    lp = log_prob_counts(probs, batch.counts)
    lp.sum().backward()
    # d/dp_r Σ_i c_ir log p_r = Σ_i c_ir / p_r (eq. 5.9 before the simplex parametrisation).
    expected = batch.counts.sum(0).to(torch.float64) / probs.detach()
    assert torch.allclose(probs.grad, expected)
    # A used production of probability zero gives -inf, an unused one contributes nothing.
    assert log_prob_counts(torch.tensor([1.0, 0.0]), torch.tensor([[1, 1], [2, 0]])).tolist() == [-math.inf, 0.0]


def test_reproducible_with_a_generator():
    a = sample(GR_5_1, 500, generator=torch.Generator().manual_seed(9))
    b = sample(GR_5_1, 500, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a.derivations, b.derivations) and torch.equal(a.sentences, b.sentences)


def test_the_first_samples_do_not_depend_on_n():
    """Issue 17's convention: the same generator state gives the same first samples whatever
    ``n`` (also later samples of a big batch, and with per-sample probabilities); the caller's
    generator advances by the same amount for every ``n``."""
    BLOCK = 4096  # any batch size: a tree depends only on the seed and its index

    def run(n, probs=None):
        gen = torch.Generator().manual_seed(11)
        out = sample(MIXED, n, probs=probs, generator=gen)
        return out, torch.rand(1, generator=gen)

    small, after_small = run(3)
    big, after_big = run(BLOCK + 40)
    assert torch.equal(after_small, after_big)
    for i in range(3):
        assert small.tree(i) == big.tree(i)
    second, _ = run(BLOCK + 5)
    for i in range(BLOCK, BLOCK + 5):
        assert second.tree(i) == big.tree(i)
        assert second.sentence(i) == big.sentence(i)
    rows = MIXED.prob_tensor(torch.float64).clone().repeat(BLOCK + 40, 1)
    rows[:, 0] = 0.9  # START -> x B y C z favoured in every row
    a, _ = run(7, rows[:7])
    b, _ = run(BLOCK + 40, rows)
    assert all(a.tree(i) == b.tree(i) for i in range(7))
    torch.testing.assert_close(a.log_prob, b.log_prob[:7])
    # a different seed does give different samples (the streams are really seeded)
    other = sample(MIXED, 50, generator=torch.Generator().manual_seed(12))
    assert any(other.tree(i) != big.tree(i) for i in range(50))


# -- the depth guard ---------------------------------------------------------------------------------

SUPERCRITICAL = Grammar.from_text("S -> S S [0.6] | a [0.4]")  # P(finite tree) = 2/3


def prob_height_at_most(d: int) -> float:
    q = 0.0
    for _ in range(d):
        q = 0.4 + 0.6 * q * q
    return q


def test_depth_guard_raises():
    with pytest.raises(RecursionLimitError, match="max_depth=12"):
        sample(SUPERCRITICAL, 2000, max_depth=12, generator=torch.Generator().manual_seed(10))


def test_depth_guard_truncates_at_the_exact_rate():
    d = 6
    batch = sample(SUPERCRITICAL, 8000, max_depth=d, on_limit="truncate",
                   generator=torch.Generator().manual_seed(11))
    p_trunc = 1.0 - prob_height_at_most(d)
    assert_discrete_gof(batch.truncated.tolist(), {True: p_trunc, False: 1.0 - p_trunc}, FAILURE)
    ok = ~batch.truncated
    for i in torch.nonzero(batch.truncated).squeeze(1)[:200].tolist():
        tree = batch.tree(i)  # partial: unexpanded nonterminals stay as leaves
        assert "S" in tree.leaves()
        assert tuple(x for x in tree.leaves() if x != "S") == batch.sentence(i)
        assert batch.log_prob[i].item() == pytest.approx(
            sum(math.log(SUPERCRITICAL.productions[j].prob) for j in batch.derivations[i] if j >= 0))
    for i in torch.nonzero(ok).squeeze(1)[:200].tolist():
        assert batch.tree(i).height <= d and "S" not in batch.tree(i).leaves()


def test_length_guard():
    with pytest.raises(RecursionLimitError, match="max_length=3"):
        sample(GR_2_1, 2000, max_length=3, generator=torch.Generator().manual_seed(12))
    batch = sample(GR_2_1, 8000, max_length=3, on_limit="truncate", generator=torch.Generator().manual_seed(12))
    # Only a b (length 2) fits; a a b b overflows when its second A-production is drawn.
    assert_discrete_gof(batch.truncated.tolist(), {False: 0.7, True: 0.3}, FAILURE)
    assert (batch.lengths[~batch.truncated] == 2).all()


def test_bad_arguments():
    with pytest.raises(DataError, match="shape"):
        sample(GR_2_1, 4, probs=torch.ones(2, dtype=torch.float64))
    with pytest.raises(DataError, match="shape"):
        sample(GR_2_1, 4, probs=torch.ones(5, 3, dtype=torch.float64))
    with pytest.raises(DataError, match="non-negative"):
        sample(GR_2_1, 4, probs=torch.tensor([1.0, -0.1, 1.1], dtype=torch.float64))
    with pytest.raises(DataError, match="positive"):
        sample(GR_2_1, 4, probs=torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    with pytest.raises(DataError, match="on_limit"):
        sample(GR_2_1, 4, on_limit="ignore")
    assert len(sample(GR_2_1, 0)) == 0


def test_thread_setting_is_restored():
    before = torch.get_num_threads()
    sample(GR_5_1, 100, generator=torch.Generator().manual_seed(13))
    assert torch.get_num_threads() == before
    with pytest.raises(DataError):
        sample(GR_5_1, 10, on_limit="nope")
    assert torch.get_num_threads() == before
    # Same draws whatever the thread setting.
    a = sample(GR_5_1, 300, generator=torch.Generator().manual_seed(14))
    b = sample(GR_5_1, 300, generator=torch.Generator().manual_seed(14), num_threads=None)
    assert torch.equal(a.derivations, b.derivations)


def test_sampler_reads_the_shared_parameter_form():
    from pgm.compiled import _tables
    from pgm.grammar import production_probs

    raw = torch.tensor([2.0, 1.0, 3.0, 4.0, 1.0, 1.0, 5.0, 2.0][: len(MIXED.productions)], dtype=torch.float64)
    raw = torch.cat([raw, torch.ones(len(MIXED.productions) - raw.numel(), dtype=torch.float64)])
    batch = sample(MIXED, 200, probs=raw, generator=torch.Generator().manual_seed(2), on_limit="truncate")
    assert torch.allclose(batch.log_prob, log_prob_counts(production_probs(MIXED, raw), batch.counts), atol=1e-12)
    tab = _tables(MIXED)
    assert torch.equal(tab.prod_of, MIXED.index.prods) and torch.equal(tab.lhs, MIXED.index.lhs)


# -- level-by-level sampling against the stack machine ------------------------------------------

def stack_machine(grammar, n, seed_gen, probs=None, **kw):
    """All ``n`` trees drawn by the depth-first stack machine with the sampler's node keys."""
    from pgm.compiled import _G, _cum_columns, _stack_sample, _tables
    from pgm.grammar import production_probs

    tab = _tables(grammar)
    seed = int(torch.randint(0, 2**63 - 1, (1,), generator=seed_gen))
    pr = production_probs(grammar, probs, batch=n)
    cols, K = _cum_columns(tab, pr)
    keys = torch.arange(n) * _G + seed
    opts = {"max_depth": 200, "max_length": 10_000, "on_limit": "truncate"} | kw
    return _stack_sample(tab, n, grammar.nonterminal_index[grammar.start], keys, cols, K, pr.dim() == 2,
                         opts["max_depth"], opts["max_length"], opts["on_limit"])


def same_as_stack_machine(batch, ref):
    der, sent, lengths, trunc = ref

    def fit(t, w):
        return torch.nn.functional.pad(t, (0, w - t.shape[1]), value=-1)

    w = max(der.shape[1], batch.derivations.shape[1])
    assert torch.equal(fit(batch.derivations, w), fit(der, w))
    w = max(sent.shape[1], batch.sentences.shape[1])
    assert torch.equal(fit(batch.sentences, w), fit(sent, w))
    assert torch.equal(batch.lengths, lengths) and torch.equal(batch.truncated, trunc)
    counts = torch.zeros(len(batch), batch.counts.shape[1] + 1, dtype=torch.long)
    counts.scatter_add_(1, der + 1, torch.ones_like(der))
    assert torch.equal(batch.counts, counts[:, 1:])


@pytest.mark.parametrize("grammar", [GR_5_1, AMBIGUOUS, MIXED, GR_2_1])
def test_level_sampler_draws_the_stack_machines_trees(grammar):
    """Both samplers follow the same node keys, so they draw the same trees: the level-by-level
    layout (pre-order derivations, sentence positions) is checked against depth-first order."""
    batch = sample(grammar, 1000, generator=torch.Generator().manual_seed(21))
    same_as_stack_machine(batch, stack_machine(grammar, 1000, torch.Generator().manual_seed(21)))
    rows = grammar.prob_tensor(torch.float64).repeat(300, 1)
    rows[:150] = torch.rand(150, rows.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    # random rows can make a grammar supercritical: a length guard keeps their trees small
    batch = sample(grammar, 300, probs=rows, generator=torch.Generator().manual_seed(22), on_limit="truncate",
                   max_length=60)
    same_as_stack_machine(batch, stack_machine(grammar, 300, torch.Generator().manual_seed(22), probs=rows,
                                               max_length=60))


def test_guarded_and_oversized_trees_are_finished_identically(monkeypatch):
    """Trees that hit a guard, or grow past NODE_CAP nodes, are handed to the stack machine:
    the result is the same batch as the stack machine's own (truncated prefixes included)."""
    import pgm.compiled as compiled

    for kw in ({"max_depth": 5}, {"max_length": 7}):
        batch = sample(SUPERCRITICAL, 1500, on_limit="truncate", generator=torch.Generator().manual_seed(23), **kw)
        assert batch.truncated.any() and not batch.truncated.all()
        same_as_stack_machine(batch, stack_machine(SUPERCRITICAL, 1500, torch.Generator().manual_seed(23), **kw))
    full = sample(AMBIGUOUS, 1500, generator=torch.Generator().manual_seed(24))
    monkeypatch.setattr(compiled, "NODE_CAP", 4)
    capped = sample(AMBIGUOUS, 1500, generator=torch.Generator().manual_seed(24))
    assert (full.counts.sum(1) > 4).any()
    for name in ("derivations", "sentences", "lengths", "counts", "log_prob"):
        assert torch.equal(getattr(full, name), getattr(capped, name)), name


# -- the level sampler's guide table, row runs and the scorer's fast path ---------------------------

from hypothesis import given, settings, strategies as st  # noqa: E402


@st.composite
def _small_grammars(draw):
    """Random small grammars: up to four nonterminals, one to four productions each, right-hand
    sides of up to four symbols (terminals and nonterminals mixed, so rank > 0 children occur),
    probabilities from a coarse set with zeros (a zero row entry, ties of thresholds)."""
    from pgm.grammar import Production

    nts = ["S"] + [f"N{i}" for i in range(draw(st.integers(0, 3)))]
    syms = nts + ["a", "b"]
    prods = {}
    for a in nts:
        for j in range(draw(st.integers(1, 4))):
            rhs = tuple(draw(st.lists(st.sampled_from(syms), min_size=1, max_size=4)))
            p = draw(st.sampled_from([0.0, 0.1, 0.25, 0.5, 1.0, 0.3, 0.7])) if j else 1.0
            prods[(a, rhs)] = p
        if all(x in nts for x in max((r for (b, r) in prods if b == a), key=len)):
            prods[(a, ("a",))] = 0.4   # every nonterminal can end
    return Grammar([Production(a, rhs, p) for (a, rhs), p in prods.items()], "S", normalize=True)


@settings(max_examples=60, deadline=None)
@given(g=_small_grammars(), seed=st.integers(0, 2**31), n=st.integers(1, 300),
       rows=st.sampled_from(["shared", "runs", "each"]), entries=st.sampled_from([1 << 15, 1 << 9, 1 << 4]))
def test_level_sampler_draws_the_stack_machines_trees_on_random_grammars(g, seed, n, rows, entries):
    """The level sampler (guide table lookups, column comparisons inside a bucket that holds a
    threshold, the plain column path when the table would be too large — ``entries`` forces all
    three) draws the stack machine's trees, and with per-sample rows given in runs (one row of
    thresholds per run) the same trees and log-probabilities as the stack machine with one row
    per tree."""
    import pgm.compiled as compiled
    from pgm.grammar import production_probs

    probs = None
    P = len(g.productions)
    gen = torch.Generator().manual_seed(seed)
    if rows != "shared":
        distinct = torch.rand(4 if rows == "runs" else n, P, dtype=torch.float64, generator=gen)
        distinct[distinct < 0.2] = 0.0
        lhs = g.index.lhs.tolist()
        distinct[:, [lhs.index(a) for a in set(lhs)]] += 0.5   # a positive entry per nonterminal
        probs = distinct.repeat_interleave(-(-n // 4), 0)[:n] if rows == "runs" else distinct
    kw = {"max_depth": 12, "max_length": 30}
    old = compiled.GUIDE_ENTRIES
    compiled.GUIDE_ENTRIES = entries
    try:
        batch = sample(g, n, probs=probs, generator=torch.Generator().manual_seed(seed), on_limit="truncate", **kw)
    finally:
        compiled.GUIDE_ENTRIES = old
    same_as_stack_machine(batch, stack_machine(g, n, torch.Generator().manual_seed(seed), probs=probs, **kw))
    full = production_probs(g, probs, batch=n)
    assert torch.equal(batch.log_prob, log_prob_counts(full, batch.counts))


@settings(max_examples=80, deadline=None)
@given(probs=st.lists(st.sampled_from([0.0, 1e-300, 1e-9, 0.1, 0.2, 0.25, 0.3, 1 / 3, 0.5, 0.7, 1.0]),
                      min_size=2, max_size=9),
       b=st.integers(6, 12), seed=st.integers(0, 2**31))
def test_the_guide_table_gives_the_column_count_or_defers(probs, b, seed):
    """Every guide entry is the draw of every r in its bucket (checked at the bucket's ends, at
    each threshold and next to it, and at random points), or -1 when some r in it would draw
    differently."""
    import numpy as np
    import pgm.compiled as compiled

    from pgm.grammar import Production

    if sum(probs) == 0:
        return
    g = Grammar([Production("S", (f"a{j}",), p) for j, p in enumerate(probs)], "S", normalize=True)
    tab = compiled._tables(g)
    cols, K = compiled._cum_columns(tab, g.prob_tensor(torch.float64))
    cols = [c.numpy() for c in cols]
    lt = compiled._level_tables(tab)
    old = compiled.GUIDE_ENTRIES
    compiled.GUIDE_ENTRIES = cols[0].size << b if cols else 1
    try:
        out = compiled._guide(cols, K, tab.V + 1, lt.prod_flat)
    finally:
        compiled.GUIDE_ENTRIES = old
    if not cols:
        assert out is None
        return
    guide, bb = out
    assert bb == b
    sh = 53 - b
    rng = np.random.default_rng(seed)
    thr = np.stack(cols, 1)
    for row in range(cols[0].size):
        pts = np.concatenate([thr[row], thr[row] - 1, thr[row] + 1, rng.integers(0, 1 << 53, 200),
                              np.arange(1 << b) << sh, ((np.arange(1 << b) + 1) << sh) - 1])
        pts = pts[(pts >= 0) & (pts < (1 << 53))]
        draw = lt.prod_flat[row % (tab.V + 1) * K + (thr[row][None, :] > pts[:, None]).sum(1)]
        entry = guide[(row << b) + (pts >> sh)]
        assert ((entry == draw) | (entry == -1)).all()
        for bucket in np.unique(pts >> sh)[:50]:   # -1 only where the bucket really splits
            if guide[(row << b) + bucket] == -1:
                lo, hi = bucket << sh, ((bucket + 1) << sh) - 1
                assert ((thr[row] > lo) & (thr[row] <= hi)).any()


@settings(max_examples=100, deadline=None)
@given(n=st.integers(0, 6), P=st.integers(1, 5), seed=st.integers(0, 2**31), zeros=st.booleans(),
       shapes=st.sampled_from(["nP,P", "nP,nP", "P,nP", "P,P"]))
def test_log_prob_counts_is_the_masked_sum(n, P, seed, zeros, shapes):
    """``log_prob_counts`` is Σ_r where(c_r > 0, c_r log p_r, 0) to the bit (sign of zero
    included): the fast path for finite log-probabilities and the masked one otherwise."""
    gen = torch.Generator().manual_seed(seed)
    cs, ps = shapes.split(",")
    counts = torch.randint(-1, 4, (n, P) if cs == "nP" else (P,), generator=gen)
    probs = torch.rand((n, P) if ps == "nP" else (P,), dtype=torch.float64, generator=gen)
    probs[torch.rand(probs.shape, generator=gen) < 0.3] = 1.0
    if zeros:
        probs[torch.rand(probs.shape, generator=gen) < 0.3] = 0.0
    c = counts.to(torch.float64)
    want = torch.where(counts > 0, c * probs.log(), torch.zeros((), dtype=torch.float64)).sum(-1)
    got = log_prob_counts(probs, counts)
    assert torch.equal(got, want) or (got.isnan() == want.isnan()).all()
    assert torch.equal(torch.signbit(got), torch.signbit(want))
