"""The batched chart (pgm.cky) builds the very forests Earley builds, for whole corpora at once.

Oracles: the per-sentence Earley forests (node keys and edges compared as sets, and every pass
on them), brute-force enumeration of all trees of tiny grammars, and NLTK's ViterbiParser on
the benchmark sentences (trees and probabilities)."""

from __future__ import annotations

import math
import random
from collections import Counter, defaultdict

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pgm import Grammar
from pgm.errors import UnknownTerminalError
from pgm.grammar import enumerate_trees
from pgm.parse import CompiledCorpus, compile_forests, viterbi_corpus

BATCH, EARLEY = 0, math.inf  # batch_min: every bucket batched / none


def _edges_by_sentence(corpus: CompiledCorpus):
    """Per distinct sentence: the multiset of edges (head key, child keys, production)."""
    hg, keys = corpus.hypergraph, corpus._keys
    owner = hg.forest_of_node
    name = (lambda r: keys[r] if r > 0 else r)
    out = defaultdict(Counter)
    rows = corpus._rows
    for h, a, b, p in zip(np.asarray(hg._head_in).tolist(), corpus._raw1, corpus._raw2,
                          np.asarray(hg._prod_in).tolist()):
        out[int(rows[owner[h]])][(keys[h], name(a), name(b), p)] += 1
    return out


def _random_pcfg(rng: random.Random, cyclic: bool) -> Grammar:
    """Long right-hand sides mixing terminals and nonterminals, unit productions (cycles when
    ``cyclic``), left and right recursion."""
    n = rng.randint(2, 4)
    nts = [f"X{i}" for i in range(n)]
    terms = ["a", "b", "c"][: rng.randint(2, 3)]
    prods = []
    for i, a in enumerate(nts):
        rhss = {(rng.choice(terms),)}
        for _ in range(rng.randint(1, 4)):
            m = rng.choice([1, 2, 2, 3, 4])
            if m == 1:
                pool = nts if cyclic else nts[i + 1:]
                if pool:
                    rhss.add((rng.choice(pool),))
            else:
                rhss.add(tuple(rng.choice(nts + terms) for _ in range(m)))
        rhss.discard((a,))
        w = [rng.random() + 0.3 for _ in rhss]
        prods += [(a, r, x / sum(w)) for r, x in zip(sorted(rhss), w)]
    return Grammar(prods, normalize=True)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), cyclic=st.booleans())
def test_batched_forests_equal_earley_forests(seed, cyclic):
    rng = random.Random(seed)
    g = _random_pcfg(rng, cyclic)
    sents = [tuple(rng.choice(g.terminals) for _ in range(rng.randint(1, 7))) for _ in range(14)]
    sents += sents[:3]  # duplicates count
    try:
        ours = compile_forests(g, sents, batch_min=BATCH)
        ref = compile_forests(g, sents, batch_min=EARLEY)
    except Exception as e:  # a unit cycle of probability one is refused alike by both
        with pytest.raises(type(e)):
            compile_forests(g, sents, batch_min=EARLEY)
        return
    assert ours.sentences == ref.sentences
    np.testing.assert_array_equal(ours.parsable, ref.parsable)
    assert _edges_by_sentence(ours) == _edges_by_sentence(ref)  # the same packed forests
    lp = ours._log_probs
    np.testing.assert_allclose(ours.log_likelihoods(lp), ref.log_likelihoods(lp), rtol=1e-12)
    ll_a, c_a = ours.e_step(lp)
    ll_b, c_b = ref.e_step(lp)
    assert ll_a == pytest.approx(ll_b, rel=1e-12) or ll_a == ll_b == -math.inf
    np.testing.assert_allclose(c_a, c_b, rtol=1e-10, atol=1e-12)
    for a, b in zip(ours.viterbi(), ref.viterbi()):
        assert (a is None) == (b is None)
        if a is not None:
            assert a[1] == pytest.approx(b[1], rel=1e-12)
            assert a[0].log_prob(g) == pytest.approx(a[1], rel=1e-12)


def test_batched_passes_equal_brute_force_enumeration():
    """A finite ambiguous grammar: every tree is enumerable, so the sum and the max over the
    trees of each sentence are exact oracles."""
    g = Grammar.from_text("""S -> A B [0.3] | B A [0.2] | A A B [0.1] | C [0.4]
                             A -> a [0.5] | a b [0.3] | B [0.2]
                             B -> b [0.6] | a [0.4]
                             C -> A b [0.7] | a a a [0.3]""")
    by_sentence = defaultdict(list)
    total = 0.0
    for tree, lp in enumerate_trees(g, 12):
        by_sentence[tree.leaves()].append((tree, lp))
        total += math.exp(lp)
    assert total == pytest.approx(1.0, abs=1e-12)  # the enumeration is complete
    sents = sorted(by_sentence) + [("b", "b", "b", "b")]
    corpus = compile_forests(g, sents, batch_min=BATCH)
    ll = corpus.log_likelihoods(corpus._log_probs)
    vit = corpus.viterbi()
    for s, got, best in zip(corpus.sentences, ll, vit):
        trees = by_sentence.get(s, [])
        if not trees:
            assert got == -math.inf and best is None
            continue
        assert got == pytest.approx(math.log(sum(math.exp(lp) for _, lp in trees)), rel=1e-12)
        top = max(lp for _, lp in trees)
        assert best[1] == pytest.approx(top, rel=1e-12)
        assert best[0] in [t for t, lp in trees if math.isclose(lp, top, rel_tol=1e-12)]


def test_viterbi_corpus_equals_nltk_on_the_benchmark_sentences():
    import sys
    from pathlib import Path

    import nltk
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from viterbi import GR47, GR48, GR51, TICTACTOE, TOOLBOX  # the benchmark's own inputs

    from pgm.compiled import sample
    from pgm.tree import Tree

    g51 = Grammar.from_text(GR51)
    batch = sample(g51, 60, generator=torch.Generator().manual_seed(0), max_length=30, on_limit="truncate")
    s51 = [batch.sentence(i) for i in range(60) if not bool(batch.truncated[i])]
    for text, sents in ((GR51, s51), (GR47, TICTACTOE), (GR48, TOOLBOX[:1])):  # 40 words: the Earley side of the corpus
        g = Grammar.from_text(text)
        parser = nltk.ViterbiParser(g.to_nltk())
        ours = viterbi_corpus(g, sents, batch_min=BATCH)
        assert len(ours) == len(sents)
        for s, res in dict(zip(map(tuple, sents), ours)).items():  # NLTK once per distinct sentence
            ref = next(iter(parser.parse(list(s))))
            assert res[1] == pytest.approx(math.log(ref.prob()), rel=1e-12)
            assert res[0] == Tree.from_nltk(ref)


def test_batched_corpus_drives_inside_outside_and_scores_unparsable_sentences():
    from pgm.inference import InsideOutside

    g = Grammar.from_text("S -> S S [0.3] | a [0.4] | b [0.3]")
    corpus = [tuple("ab"[(i * 7 + k) % 3 % 2] for k in range(1 + i % 5)) for i in range(60)]
    a = InsideOutside(max_iterations=5).fit(g, corpus)
    cc = compile_forests(g, corpus, batch_min=BATCH)
    ref = compile_forests(g, corpus, batch_min=EARLEY)
    assert cc.e_step(cc._log_probs)[0] == pytest.approx(ref.e_step(ref._log_probs)[0], rel=1e-12)
    assert a.history["log_likelihood"] == sorted(a.history["log_likelihood"])  # EM never decreases
    h = Grammar.from_text("S -> a b [1.0]")
    ll = compile_forests(h, [("a", "b"), ("b", "a"), ("a",), ()], batch_min=BATCH).log_likelihoods(np.zeros(1))
    assert ll.tolist() == [0.0, -math.inf, -math.inf, -math.inf]


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.lists(st.lists(st.sampled_from(["a", "b", "zz", "a b"]), min_size=1, max_size=5), min_size=1, max_size=8))
def test_a_batch_with_an_unknown_symbol_names_it(sents):
    g = Grammar.from_text("S -> S S [0.4] | a [0.3] | b [0.3]")
    bad = sorted({w for s in sents for w in s if w not in ("a", "b")})
    if not bad:
        assert len(viterbi_corpus(g, sents, batch_min=BATCH)) == len(sents)
        return
    with pytest.raises(UnknownTerminalError) as err:
        compile_forests(g, sents, batch_min=BATCH)
    assert any(repr(w) in str(err.value) for w in bad)


def test_zero_probability_productions_kept_and_huge_unit_closures_fall_back_to_earley():
    g = Grammar.from_text("S -> S S [0.5] | a [0.5] | a b [0.0] | A [0.0]\nA -> b [1.0]")
    sents = [("a", "b"), ("a", "a", "b"), ("b",), ("a", "a")] * 5
    for keep in (False, True):
        ours = compile_forests(g, sents, keep_zero=keep, batch_min=BATCH)
        ref = compile_forests(g, sents, keep_zero=keep, batch_min=EARLEY)
        assert _edges_by_sentence(ours) == _edges_by_sentence(ref)
        assert ours.parsable.tolist() == [keep, keep, keep, True]
    n = 2000  # a unit chain whose closure has ~2,000,000 pairs: no dense chart, Earley instead
    chain = Grammar.from_text("\n".join(f"N{i} -> N{i + 1} [1.0]" for i in range(n)) + f"\nN{n} -> a [1.0]\n")
    from pgm.parse import _binarized, _compiled

    assert not _binarized(_compiled(chain)).usable
    cc = compile_forests(chain, [("a",)] * 30, batch_min=BATCH)
    assert cc.log_likelihoods(np.zeros(n + 1)).tolist() == [0.0]


@pytest.mark.parametrize("text", [
    "S -> a S [0.3] | a S b [0.2] | S S [0.1] | a [0.4]",   # ambiguous right recursion
    "S -> a B [0.5] | b [0.5]\nB -> S [0.6] | b S [0.4]",    # chains through a unit step
    "S -> A [1.0]\nA -> a A [0.4] | B [0.3] | a [0.3]\nB -> b A [0.5] | b [0.5]",
])
def test_leo_chains_give_the_full_forests_on_every_short_string(text):
    """Earley with Leo's chains against the batched chart (which has no chains), on every
    string of length <= 6: the same nodes and edges."""
    import itertools

    g = Grammar.from_text(text)
    sents = [s for n in range(1, 7) for s in itertools.product("ab", repeat=n)]
    ours = compile_forests(g, sents, batch_min=EARLEY)
    ref = compile_forests(g, sents, batch_min=BATCH)
    assert ours.parsable.any()
    assert _edges_by_sentence(ours) == _edges_by_sentence(ref)
    from pgm.parse import _Chart, _compiled

    cg = _compiled(g)
    hits = sum(len(h) for s in sents[-64:] for h in _Chart(cg, cg.codes(s)).leo_hits)  # all of length 6
    assert hits > 0 or "S S" in text  # the chains really fire (S S makes them ambiguous)
