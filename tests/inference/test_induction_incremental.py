"""The incremental induction scorer (inference/incremental.py) against the full re-parse, and
the arithmetic merge domain (operators.MergePairs) against the enumerated one."""

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pgm.inference.operators as ops
from pgm.grammar import Grammar, least_general_grammar
from pgm.inference.incremental import IncrementalScorer, _CorpusBits, relevant_masks, symbol_sets
from pgm.inference.induction import GrammarMH, GrammarScorer, geometric_schedule
from pgm.models.grammar_prior import GrammarPoissonPrior, MDLPrior
from pgm.parse import compile_forests
from pgm.sim.demos import TICTACTOE_TURNS

TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]
REL = 1e-9


class Checked(IncrementalScorer):
    """Every fit also runs the full scorer's re-parse and must agree with it."""

    checks = 0

    def _fit(self, grammar):
        g, ll = super()._fit(grammar)
        g_ref, ll_ref = GrammarScorer._fit(self, grammar)
        if math.isfinite(ll_ref):
            assert math.isclose(ll, ll_ref, rel_tol=REL, abs_tol=REL), (ll, ll_ref, grammar.to_text())
            assert np.allclose(g.prob_tensor().numpy(), g_ref.prob_tensor().numpy(), rtol=0, atol=1e-7)
        else:
            assert ll == ll_ref
        Checked.checks += 1
        return g, ll


def _chain(seqs, prior, steps, seed, temperature=2.0, **kw):
    sc = Checked(seqs, prior, cache=False)
    mh = GrammarMH(prior, steps=steps, temperature=temperature, progress_bar=False, **kw)
    res = mh.fit(seqs, seed=seed, scorer=sc)
    return res, sc


@pytest.mark.parametrize("prior", [MDLPrior(), GrammarPoissonPrior(5, 2, 3)], ids=["mdl", "poisson"])
def test_every_step_of_a_tictactoe_chain_scores_as_the_full_reparse(prior):
    res, sc = _chain(TTT, prior, 60, seed=3)
    assert res.accepted >= 5 and sc.stats["fits"] >= 50
    assert sc.stats["kept"] > 0          # some forests were reused, not all re-parsed


def test_every_step_of_a_toolbox_chain_scores_as_the_full_reparse():
    from pgm.corpora import induction_families

    toolbox = [tuple(("take_screw close_screw give_screw open_screw home "
                      "take_board close_board give_board open_board home " * k).split()) for k in (2, 3, 4)]
    weights = {"merge": 1.0, "split": 1.0, "chunk": 2.0, "insert": 2.0}
    res, sc = _chain(toolbox, GrammarPoissonPrior(5, 2, 3), 30, seed=0, weights=weights)
    assert res.accepted >= 3
    for fam in induction_families().values():        # recursion, choices, optional parts, noise
        res, sc = _chain(list(fam.sequences), MDLPrior(), 25, seed=1)
        assert sc.stats["fits"] >= 10


_SEQS = st.lists(st.lists(st.sampled_from("abc"), min_size=1, max_size=5).map(tuple), min_size=1, max_size=5)


@settings(max_examples=12, deadline=None)
@given(_SEQS, st.integers(0, 2 ** 16))
def test_random_corpora_score_as_the_full_reparse_on_every_step(seqs, seed):
    seqs = seqs + seqs[:1]                    # a repeated sequence counts twice
    _chain(seqs, MDLPrior(), 20, seed=seed, temperature=5.0)


def _random_grammar(rng):
    nts = ["S", "A", "B", "C"]
    lines = []
    for a in nts:
        alts = {" ".join(rng.choice(nts[1:] + ["a", "b", "c"]) for _ in range(rng.randint(1, 3)))
                for _ in range(rng.randint(1, 3))}
        alts.add(" ".join(rng.choice("abc") for _ in range(rng.randint(1, 2))))   # productive
        lines.append(f"{a} -> " + " | ".join(sorted(alts)))
    return Grammar.from_text("\n".join(lines))


def test_every_production_some_tree_uses_is_relevant_to_its_sequence():
    """The soundness of the re-parse criterion: brute force over random grammars and sentences,
    a production with a positive expected count in a sentence's forest is relevant to it."""
    rng = random.Random(0)
    used_somewhere = 0
    for _ in range(60):
        g = _random_grammar(rng)
        terms = sorted(g.terminals)
        sents = [tuple(rng.choice(terms) for _ in range(rng.randint(1, 6))) for _ in range(6)]
        bits = _CorpusBits(sents)
        masks, viable = relevant_masks(g, bits, symbol_sets(g))
        for si, s in enumerate(sents):
            cc = compile_forests(g, [s], keep_zero=True)
            ll, counts = cc.e_step(np.log(g.prob_tensor().numpy()))
            if not math.isfinite(ll):
                continue
            for p, c in enumerate(counts):
                if c > 1e-12:
                    used_somewhere += 1
                    assert masks[p] >> si & 1, (g.to_text(), s, g.productions[p])
    assert used_somewhere > 50


def test_the_kept_forest_likelihood_is_the_sum_over_trees():
    """S -> S S [p] | a [q]: 'a a a' has two trees, each of probability p^2 q^3."""
    g = Grammar.from_text("S -> S S [0.5] | a [0.5]")
    sc = IncrementalScorer([("a", "a", "a"), ("a",)], MDLPrior())
    sc._update(g)
    e_step = sc._e_step(g)
    p, q = 0.3, 0.7
    ll, counts = e_step(np.log([p, q]))
    assert math.isclose(ll, math.log(2 * p ** 2 * q ** 3) + math.log(q), rel_tol=1e-12)
    # expected counts: 2 uses of S -> S S and 3 of S -> a in each tree, plus the one-word sentence
    assert np.allclose(counts, [2.0, 4.0])


def test_only_the_sequences_a_move_can_touch_are_reparsed():
    seqs = [("go", x, y, "stop") for x in ("a", "b", "c", "d") for y in ("e", "f", "g")]
    g = least_general_grammar(seqs)
    sc = IncrementalScorer(seqs, MDLPrior())
    sc.score(g)
    before = sc.stats["reparsed"]
    sc.score(ops.chunk(g, ("a", "e")))          # one sequence holds 'a e'
    assert sc.stats["reparsed"] - before == 1
    before = sc.stats["reparsed"]
    demo = [p.rhs[0] for p in g.rules[g.start]]
    merged, _ = ops.merge(g, demo[0], demo[1])  # two sequences' nonterminals merged
    sc.score(merged)
    assert sc.stats["reparsed"] - before <= 3   # those two (and the chunked one, back to base)


def _pairs_match(g, connectivity=ops.UNRESTRICTED):
    full = ops.domains(g, connectivity).merge
    keep, ops.ENUMERATED_PAIRS = ops.ENUMERATED_PAIRS, -1
    try:
        lazy = ops.domains(g, connectivity).merge
    finally:
        ops.ENUMERATED_PAIRS = keep
    assert isinstance(lazy, ops.MergePairs) and not isinstance(full, ops.MergePairs)
    assert len(lazy) == len(full) and list(lazy) == list(full)
    assert [lazy[i] for i in range(len(full))] == list(full)
    for i, pair in enumerate(full):
        assert pair in lazy and lazy.index(pair) == i
    for a in g.nonterminals:
        for b in g.nonterminals:
            assert ((a, b) in lazy) == ((a, b) in full)
    with pytest.raises(IndexError):
        lazy[len(full)]
    return len(full)


def test_the_arithmetic_merge_domain_is_the_enumerated_one():
    rng = random.Random(1)
    sizes = []
    for _ in range(80):
        n = rng.randint(2, 8)
        nts = [f"N{i}" for i in range(n)]
        lines = ["S -> " + " | ".join(sorted({" ".join(rng.sample(nts, rng.randint(1, 2))) for _ in range(3)}))]
        for a in nts:
            alts = {rng.choice(nts) if rng.random() < 0.3 else " ".join(rng.choice("abcd") for _ in range(2))
                    for _ in range(rng.randint(1, 3))}
            alts.add(rng.choice("abcd"))
            lines.append(f"{a} -> " + " | ".join(sorted(alts)))
        sizes.append(_pairs_match(Grammar.from_text("\n".join(lines))))
    assert max(sizes) >= 15
    from pgm.connectivity import Connectivity

    g = least_general_grammar(TTT)
    terms = sorted(g.terminals)
    conn = Connectivity({t: frozenset(terms[: 1 + i % len(terms)]) for i, t in enumerate(terms)})
    _pairs_match(g, conn)
    _pairs_match(ops.chunk(ops.chunk(g, TTT[0][:2]), TTT[0][2:4]), conn)


def test_a_large_corpus_chain_runs_with_kept_forests():
    """120 distinct sequences (480 in all): the lazy merge domain and the kept forests together;
    the incremental scores still match the full re-parse at a few steps."""
    rng = random.Random(2)
    distinct = sorted({("go",) + tuple(rng.choice(("a", "b", "c", "d")) + str(k) for k in range(4)) + ("stop",)
                       for _ in range(400)})[:120]
    seqs = [rng.choice(distinct) for _ in range(360)] + distinct
    keep, ops.ENUMERATED_PAIRS = ops.ENUMERATED_PAIRS, 1000
    try:
        res, sc = _chain(seqs, GrammarPoissonPrior(5, 2, 3), 6, seed=0, temperature=geometric_schedule(0.3, 0.02, 6))
    finally:
        ops.ENUMERATED_PAIRS = keep
    assert sc.stats["kept"] > sc.stats["reparsed"] - len(distinct)


def _variant(rng, base_lines):
    """``base_lines`` with one alternative dropped or one (possibly unit) alternative added."""
    lines = [list(alts) for alts in base_lines]
    k = rng.randrange(len(lines))
    if rng.random() < 0.4 and len(lines[k]) > 2:
        lines[k].pop(rng.randrange(1, len(lines[k])))
    else:
        sym = rng.choice(["A", "B", "C", "a", "b", "c"])
        lines[k].append(sym if rng.random() < 0.5 else f"{sym} {rng.choice('abcAB')}")
    return lines


def _grammar(lines):
    text = "\n".join(f"{a} -> " + " | ".join(dict.fromkeys(alts)) for a, alts in zip("SABC", lines))
    return Grammar.from_text(text)


def test_ambiguous_and_cyclic_forests_are_kept_exactly_across_grammar_changes():
    """Grammars with ambiguity and unit cycles (A -> B, B -> A), changed one alternative at a
    time: each fit equals the full re-parse, and the corpus keeps ambiguous and cyclic forests."""
    from pgm.parse import log_probability

    rng = random.Random(5)
    seen = {"ambiguous": 0, "cyclic": 0, "kept": 0}
    for _ in range(4):
        lines = [["A B", "S S", "a"], ["B", "a A", "a"], ["A", "b B", "b"], ["c", "A c"]]
        g = _grammar(lines)
        cand = [tuple(rng.choice("abc") for _ in range(rng.randint(1, 5))) for _ in range(40)]
        lp = log_probability(g, cand).numpy()
        seqs = [s for s, v in zip(cand, lp) if np.isfinite(v)][:5]
        sc = Checked(seqs, MDLPrior(), cache=False, io_iterations=6)   # a few EM passes: cycles are slow
        for _ in range(7):
            try:
                g = _grammar(lines)
            except Exception:          # an alternative dropped made a symbol unproductive
                lines = [["A B", "S S", "a"], ["B", "a A", "a"], ["A", "b B", "b"], ["c", "A c"]]
                continue
            sc.score(g)
            seen["ambiguous"] += sum(not f.tree for f in sc._forests)
            seen["cyclic"] += sum(bool(f.cyclic) for f in sc._forests)
            lines = _variant(rng, lines)
        seen["kept"] += sc.stats["kept"]
    assert seen["ambiguous"] > 15 and seen["cyclic"] > 5 and seen["kept"] > 10, seen


def test_the_chain_default_scorer_is_incremental_and_gives_the_full_scorers_chain():
    prior = GrammarPoissonPrior(5, 2, 3)
    mh = GrammarMH(prior, steps=40, temperature=1.0, progress_bar=False)
    assert isinstance(mh.scorer(TTT), IncrementalScorer)
    default = mh.fit(TTT, seed=4)
    full = mh.fit(TTT, seed=4, scorer=GrammarScorer(TTT, prior, cache=False))
    assert [r.accepted for r in default.history] == [r.accepted for r in full.history]
    assert np.allclose(default.history["log_posterior"], full.history["log_posterior"], rtol=REL, atol=REL)
    assert default.accepted >= 5


class RelevanceChecked(IncrementalScorer):
    """Every update's kept first/last/viable sets and masks equal the full fixed points (every
    fit updates: no counts derived through chunk and insert)."""

    checks = 0

    def _derived_counts(self, grammar):
        return None

    def _update(self, grammar):
        super()._update(grammar)
        rel = self._relevance
        sets = symbol_sets(grammar)
        masks, viable = relevant_masks(grammar, self._bits, sets)
        assert rel.sets == sets and rel.viable == viable
        assert [rel.mask[p.key] for p in grammar.productions] == masks
        assert rel.uses.keys() >= {x for p in grammar.productions for x in p.rhs}
        assert all(k in grammar.production_index for ks in rel.uses.values() for k in ks)
        # the operators read the grammar's first / last sets from the update (the same sets as
        # the fresh fixed point above, in the grammar's nonterminal order)
        assert grammar.__dict__["_symbol_sets"] is rel.sets
        first, last = ops.first_last_sets(grammar)
        assert (first, last) == ({a: sets[a][0] for a in grammar.rules}, {a: sets[a][1] for a in grammar.rules})
        assert list(first) == list(last) == list(grammar.nonterminals)
        # the E-step's running sums over one-tree forests equal a recount over all forests
        self._grow()
        users, count = np.zeros_like(self._tree_users), np.zeros_like(self._tree_count)
        for si, f in enumerate(self._forests):
            if f.tree and not f.dead:
                np.add.at(users, f.prods, 1)
                np.add.at(count, f.prods, self.counts[si])
        assert np.array_equal(users, self._tree_users) and np.array_equal(count, self._tree_count)
        assert self._ambiguous == {si for si, f in enumerate(self._forests) if not f.tree}
        assert self._n_dead == sum(f.dead for f in self._forests)
        RelevanceChecked.checks += 1


@pytest.mark.parametrize("prior", [MDLPrior(), GrammarPoissonPrior(5, 2, 3)], ids=["mdl", "poisson"])
def test_the_kept_relevance_sets_are_the_full_fixed_points_on_every_step(prior):
    """The incremental first/last/viable sets and masks (inference/incremental.py:_Relevance,
    its cached static parts) against :func:`symbol_sets` / :func:`relevant_masks` of the whole
    grammar with nothing cached, the first / last sets the operators read from the update
    against their own closure, and the E-step's
    running tree sums against a recount, on tic-tac-toe and the corpus families (merges, splits,
    chunks, inserts, recursion)."""
    from pgm.corpora import induction_families

    corpora = [TTT] + [list(fam.sequences) for fam in induction_families().values()]
    before = RelevanceChecked.checks
    for k, seqs in enumerate(corpora):
        sc = RelevanceChecked(seqs, prior, cache=False)
        GrammarMH(prior, steps=30, temperature=3.0, progress_bar=False).fit(seqs, seed=k, scorer=sc)
    assert RelevanceChecked.checks - before >= 150


def test_a_one_production_per_symbol_grammar_gets_the_charts_tree_without_a_chart():
    """_single_forest (expansion of the one derivable sentence) against the Earley chart's forest
    on random grammars with one production per nonterminal: same tree (its production
    multiset), or no tree, for the derivable sentence, its one-symbol edits and random ones."""
    from collections import Counter

    rng = random.Random(7)
    sc = IncrementalScorer([("a",)], MDLPrior())
    seen = Counter()
    for _ in range(150):
        nts = ["S", "A", "B", "C"][: rng.randint(1, 4)]
        rules = {}
        for i, a in enumerate(nts):      # only later nonterminals on the right: productive, acyclic
            rules[a] = tuple(rng.choice(nts[i + 1:] + ["a", "b", "c"]) if i + 1 < len(nts) and rng.random() < 0.5
                             else rng.choice("abc") for _ in range(rng.randint(1, 3)))
        g = Grammar.from_text("\n".join(f"{a} -> {' '.join(r)}" for a, r in rules.items()))
        keep = list(g.productions)
        reach = {p.lhs for p in keep}

        def expand(x):
            return [y for z in rules[x] for y in expand(z)] if x in rules else [x]

        sent = expand("S")
        cands = [tuple(sent), tuple(sent[:-1]) or ("a",), tuple(sent) + ("a",),
                 tuple(rng.choice("abc") for _ in range(len(sent)))]
        for s in cands:
            if not set(s) <= set(g.terminals):      # _parse rejects these before either
                continue
            fast = sc._single_forest(s, [p for p in keep if p.lhs in reach], "S")
            ref = sc._chart_forest(s, keep, "S", g.nonterminal_index)
            assert fast.dead == ref.dead and fast.tree and ref.tree
            if not ref.dead:
                assert Counter(fast.prods.tolist()) == Counter(ref.prods.tolist())
            seen[ref.dead] += 1
    assert seen[True] > 50 and seen[False] > 150, seen


class ChartOnly(IncrementalScorer):
    """Every restricted grammar with several productions per symbol goes to the chart (and memo)."""

    def _search_forest(self, s, by_lhs, start, budget=None):
        return None


def test_a_small_memo_evicts_its_oldest_half_and_the_chain_stays_the_same():
    """memo_size 1 (every parse evicts) against the default memo: the same chain to the last digit,
    and the memo's edge count matches the ambiguous forests it holds."""
    prior = MDLPrior()
    runs = []
    for size in (None, 1):
        sc = ChartOnly(TTT, prior, cache=False)
        if size:
            sc.memo_size = size
        res = GrammarMH(prior, steps=40, temperature=3.0, progress_bar=False).fit(TTT, seed=2, scorer=sc)
        assert sc._memo_edges == sum(f.head.shape[0] for f in sc._memo.values() if not f.tree)
        runs.append((res.history["log_posterior"], sc.stats["memo"]))
    assert runs[0][0] == runs[1][0] and runs[0][1] > runs[1][1]
    sc = IncrementalScorer(TTT, prior, cache=False)     # the top-down search: the same chain again
    res = GrammarMH(prior, steps=40, temperature=3.0, progress_bar=False).fit(TTT, seed=2, scorer=sc)
    assert res.history["log_posterior"] == runs[0][0]


def test_the_top_down_search_finds_the_one_tree_or_hands_over_to_the_chart():
    """_search_forest against the chart on random grammars with ambiguity, recursion and unit
    cycles: an ambiguous sentence is always handed over (None); otherwise the same tree (its
    production multiset) or no tree, unless the expansion budget ran out."""
    from collections import Counter

    rng = random.Random(11)
    sc = IncrementalScorer([("a",)], MDLPrior())
    seen = Counter()
    for _ in range(60):
        g = _random_grammar(rng)
        if rng.random() < 0.3:                                              # a unit cycle
            extra = "\n".join(line for line in ("A -> B", "B -> A") if line.split(" -> ")[1] not in
                              {" ".join(p.rhs) for p in g.rules[line[0]]})
            text = "\n".join(f"{p.lhs} -> {' '.join(p.rhs)}" for p in g.productions)
            g = Grammar.from_text(text + "\n" + extra) if extra else g
        by_lhs = {a: list(ps) for a, ps in g.rules.items()}
        terms = sorted(g.terminals)
        for _ in range(6):
            s = tuple(rng.choice(terms) for _ in range(rng.randint(1, 6)))
            seen[_search_against_chart(sc, g, by_lhs, s)] += 1
    assert seen["ambiguous"] > 20 and seen["tree"] > 20 and seen["dead"] > 20, seen


def _search_against_chart(sc, g, by_lhs, s) -> str:
    """Compare the top-down search's forest of ``s`` with the Earley chart's: None for every
    sentence with more than one tree, else the same deadness and, when live, the same production
    multiset (None is also allowed where the search gives up: its budget).  Returns which case
    it was ("ambiguous", "budget", "dead" or "tree")."""
    from collections import Counter

    ref = sc._chart_forest(s, list(g.productions), g.start, g.nonterminal_index)
    got = sc._search_forest(s, by_lhs, g.start)
    if not ref.tree:
        assert got is None
        return "ambiguous"
    if got is None:
        return "budget"
    assert got.dead == ref.dead, (g.to_text(), s)
    if not ref.dead:
        assert Counter(got.prods.tolist()) == Counter(ref.prods.tolist())
    return "dead" if ref.dead else "tree"


def _fixed_and_branching_grammar(rng):
    """Random grammars mixing nonterminals of one production over terminals and later
    nonterminals (each derives one sentence, or several through a branching one below) with
    branching, possibly recursive or unit ones: the search's fixed sentences and its branches."""
    nts = ["S", "A", "B", "C", "D"]
    lines = []
    for i, a in enumerate(nts):
        later = nts[i + 1:]
        if later and rng.random() < 0.5:
            rhs = [rng.choice(later) if rng.random() < 0.4 else rng.choice("abc") for _ in range(rng.randint(1, 4))]
            lines.append(f"{a} -> {' '.join(rhs)}")
            continue
        alts = {" ".join(rng.choice(nts + ["a", "b", "c"]) for _ in range(rng.randint(1, 3)))
                for _ in range(rng.randint(1, 3))}
        alts.add(" ".join(rng.choice("abc") for _ in range(rng.randint(1, 3))))     # productive
        lines.append(f"{a} -> " + " | ".join(sorted(alts)))
    return Grammar.from_text("\n".join(lines))


def _derive(g, rng, limit=12):
    out, stack = [], [g.start]
    while stack:
        x = stack.pop()
        if x not in g.nonterminal_index:
            out.append(x)
        else:
            rules = g.rules[x]
            p = rules[-1] if len(out) + len(stack) > limit else rng.choice(rules)   # the last: terminals only
            stack.extend(reversed(p.rhs))
        if len(out) > 3 * limit:
            return None
    return tuple(out)


def test_the_compiled_search_compares_fixed_sentences_and_finds_the_charts_tree():
    """The search over compiled rules (inference/incremental.py:_compile_search: one-sentence
    nonterminals and runs of words compared as slices) against the Earley chart: the same tree
    (production multiset) or no tree, None for every ambiguous sentence; on derivable sentences,
    their one-word edits and random ones."""
    from collections import Counter

    rng = random.Random(13)
    sc = IncrementalScorer([("a",)], MDLPrior())
    seen = Counter()
    for _ in range(120):
        g = _fixed_and_branching_grammar(rng)
        by_lhs = {a: list(ps) for a, ps in g.rules.items()}
        terms = sorted(g.terminals)
        for _ in range(4):
            s = _derive(g, rng)
            if s is None:
                continue
            k = rng.randrange(len(s))
            for cand in (s, s[:k] + (rng.choice(terms),) + s[k + 1:], tuple(rng.choice(terms) for _ in range(len(s)))):
                seen[_search_against_chart(sc, g, by_lhs, cand)] += 1
    assert seen["ambiguous"] > 30 and seen["tree"] > 100 and seen["dead"] > 100, seen


class TreeFitChecked(IncrementalScorer):
    """Every closed-form fit (all forests one tree) also runs inside-outside's EM loop over the
    kept forests' E-step and must give the same floats."""

    checks = 0

    def _tree_fit(self, grammar, fixed):
        from pgm.inference.incremental import _Parameters
        from pgm.inference.inside_outside import em

        params, ll = super()._tree_fit(grammar, fixed)
        self._update(grammar)       # (a fit from counts derived through a move parses nothing)
        res = em(_Parameters.uniform(grammar), self._e_step(grammar), max_iterations=self.io_iterations,
                 tol=self.io_tol)
        assert ll == res.log_likelihood and params.prob_list() == res.grammar.prob_list()
        TreeFitChecked.checks += 1
        return params, ll


def test_the_closed_form_fit_of_one_tree_forests_is_em_to_the_last_bit():
    from pgm.corpora import induction_families

    before = TreeFitChecked.checks
    corpora = [TTT] + [list(fam.sequences) for fam in induction_families().values()]
    for k, seqs in enumerate(corpora):
        sc = TreeFitChecked(seqs, GrammarPoissonPrior(5, 2, 3), cache=False)
        GrammarMH(sc.prior, steps=25, temperature=3.0, progress_bar=False).fit(seqs, seed=k, scorer=sc)
    assert TreeFitChecked.checks - before >= 100


def _bits_equal(a, b) -> bool:
    """Equal float64 arrays bit for bit (-inf included, the sign of zero too)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


@st.composite
def _acyclic_forests(draw):
    """Forests as ``IncrementalScorer._e_step`` joins them: node 0 the unit node, each forest's
    nodes contiguous with its root first, every edge's children later nodes of its forest (or
    0), production ids from -1 (none) up; log θ with some -inf entries and forest weights."""
    n_prods = draw(st.integers(1, 6))
    heads, c1s, c2s, prods, roots, owner = [], [], [], [], [], [-1]
    off = 1
    for k in range(draw(st.integers(1, 3))):
        m = draw(st.integers(1, 7))
        roots.append(off)
        owner.extend([k] * m)
        for i in range(off, off + m):
            later = st.sampled_from([0] + list(range(i + 1, off + m)))
            for _ in range(draw(st.integers(1 if i == off + m - 1 else 0, 3))):
                heads.append(i)
                c1s.append(draw(later))
                c2s.append(draw(later))
                prods.append(draw(st.integers(-1, n_prods - 1)))
        off += m
    theta = draw(st.lists(st.sampled_from([1.0, 0.5, 0.25, 0.3, 0.7, 0.1, 0.9, 0.0]),
                          min_size=n_prods, max_size=n_prods))
    weights = draw(st.lists(st.sampled_from([1.0, 2.0, 3.0, 7.0]), min_size=len(roots), max_size=len(roots)))
    return off, heads, c1s, c2s, prods, roots, owner, theta, weights


@settings(max_examples=300, deadline=None)
@given(_acyclic_forests())
def test_the_small_passes_are_the_hypergraph_passes_bit_for_bit(case):
    """``_SmallPasses`` (Python floats) against :class:`pgm.semiring.Hypergraph`'s NumPy level
    passes on random acyclic forests: every inside and outside value and every expected count
    equal to the last bit (unreachable nodes, -inf weights and roots of probability 0 included)."""
    from pgm.inference.incremental import _SmallPasses
    from pgm.semiring import Hypergraph

    n, heads, c1s, c2s, prods, roots, owner, theta, weights = case
    mk = lambda: Hypergraph(n, np.array(heads, dtype=np.int64), np.array(c1s, dtype=np.int64),  # noqa: E731
                            np.array(c2s, dtype=np.int64), np.array(prods, dtype=np.int64),
                            np.array(roots, dtype=np.int64), np.array(owner, dtype=np.int64), acyclic=True)
    hg, ref = mk(), mk()
    passes = _SmallPasses(hg)
    with np.errstate(divide="ignore"):
        log_theta = np.log(np.array(theta))
    lp = log_theta.tolist() + [0.0]
    w = ref.edge_weights(log_theta)
    ins_ref = ref.inside(w)
    ins = passes.inside(lp)
    assert _bits_equal(ins, ins_ref)
    out_ref = ref.outside(w, ins_ref)
    out = passes.outside(lp, ins)
    assert _bits_equal(out, out_ref)
    with np.errstate(invalid="ignore"):
        counts_ref = ref.expected_counts(w, ins_ref, out_ref, len(theta), np.array(weights))
    assert _bits_equal(passes.expected_counts(lp, ins, out, len(theta), weights), counts_ref)


class SmallPassChecked(IncrementalScorer):
    """Every E-step the small passes serve also runs through the Hypergraph's passes (the
    E-step with no small-pass limit) and must give the same floats."""

    checks = 0

    def _e_step(self, grammar):
        import pgm.inference.incremental as inc

        small = super()._e_step(grammar)
        limit, inc.SMALL_PASS_EDGES = inc.SMALL_PASS_EDGES, -1
        try:
            ref = super()._e_step(grammar)
        finally:
            inc.SMALL_PASS_EDGES = limit
        if small is None:
            assert ref is None
            return None

        def e_step(log_theta):
            ll, counts = small(log_theta)
            ll_ref, counts_ref = ref(log_theta)
            assert _bits_equal(ll, ll_ref) and _bits_equal(counts, counts_ref), grammar.to_text()
            SmallPassChecked.checks += 1
            return ll, counts
        return e_step


def test_the_em_fits_through_the_small_passes_are_the_hypergraphs_to_the_last_bit():
    """Fits that run inside-outside over ambiguous forests: tic-tac-toe chains with the
    benchmark's schedule, the induction families (recursion, choices), and an ambiguous grammar
    changed one alternative at a time: every E-step of every EM loop equal to the Hypergraph
    passes' bit for bit."""
    from pgm.corpora import induction_families
    from pgm.parse import log_probability

    before = SmallPassChecked.checks
    prior = GrammarPoissonPrior(5, 2, 3)
    for k, seqs in enumerate([TTT, TTT] + [list(fam.sequences) for fam in induction_families().values()]):
        sc = SmallPassChecked(seqs, prior, cache=False)
        GrammarMH(prior, steps=100, temperature=geometric_schedule(0.3, 0.02, 100),
                  progress_bar=False).fit(seqs, seed=k + 1, scorer=sc)
    assert SmallPassChecked.checks - before >= 300
    rng = random.Random(3)
    base = [["A B", "S S", "a"], ["a A", "a", "b"], ["b B", "b", "A A"], ["c", "A c"]]
    cand = [tuple(rng.choice("abc") for _ in range(rng.randint(1, 6))) for _ in range(60)]
    lp = log_probability(_grammar(base), cand).numpy()
    sc = SmallPassChecked([s for s, v in zip(cand, lp) if np.isfinite(v)][:6], MDLPrior(), cache=False)
    lines, before = base, SmallPassChecked.checks
    for _ in range(12):
        try:
            sc.score(_grammar(lines))
        except Exception:          # an alternative dropped made a symbol unproductive
            lines = base
        lines = _variant(rng, lines)
    assert SmallPassChecked.checks - before >= 10


class DerivedChecked(IncrementalScorer):
    """Every fit whose counts come from the parent's through a chunk or insert also re-parses
    the kept forests (the plain path) and must find every forest one tree, none dead, and the
    same counts to the last bit."""

    checks = 0

    def _derived_counts(self, grammar):
        derived = super()._derived_counts(grammar)
        if derived is not None:
            self._update(grammar)
            assert not self._ambiguous and not self._n_dead
            assert self._fixed_counts(grammar) == derived, grammar.to_text()
            DerivedChecked.checks += 1
        return derived


class NotDerived(IncrementalScorer):
    """The plain path: every fit parses."""

    def _derived_counts(self, grammar):
        return None


def _records(res):
    return [(r.op, r.accepted, r.log_posterior, r.log_likelihood, r.log_prior, r.log_q_forward, r.log_q_reverse,
             None if r.grammar is None else [(p.lhs, p.rhs, p.prob) for p in r.grammar.productions])
            for r in res.history]


def test_counts_mapped_through_chunk_and_insert_are_the_reparsed_forests_counts():
    """Tic-tac-toe and the toolbox (their task weights and connectivity, the benchmark's
    schedule) and the induction families: every derived fit's counts equal the re-parsed
    forests', and a chain gives the plain path's history float for float."""
    from pgm.corpora import induction_families
    from pgm.sim.tasks import load_induction_task

    prior = GrammarPoissonPrior(5, 2, 3)
    cases = []
    for name in ("tictactoe", "toolbox"):
        t = load_induction_task(name, seed=0)
        cases.append((list(t.sequences), {"weights": t.weights, "connectivity": t.primitive_connectivity.connectivity}))
    cases += [(list(fam.sequences), {}) for fam in induction_families().values()]
    before = DerivedChecked.checks
    for k, (seqs, kw) in enumerate(cases):
        mh = GrammarMH(prior, steps=80, temperature=geometric_schedule(0.3, 0.02, 80), progress_bar=False, **kw)
        checked = mh.fit(seqs, seed=k, scorer=DerivedChecked(seqs, prior))
        if k < 3:
            assert _records(checked) == _records(mh.fit(seqs, seed=k, scorer=NotDerived(seqs, prior)))
    assert DerivedChecked.checks - before >= 200


@settings(max_examples=15, deadline=None)
@given(_SEQS, st.integers(0, 2 ** 16))
def test_derived_counts_on_random_corpora(seqs, seed):
    seqs = seqs + seqs[:1]
    prior = MDLPrior()
    mh = GrammarMH(prior, steps=30, temperature=5.0, progress_bar=False)
    a = mh.fit(seqs, seed=seed, scorer=DerivedChecked(seqs, prior))
    b = mh.fit(seqs, seed=seed, scorer=NotDerived(seqs, prior))
    assert _records(a) == _records(b)
