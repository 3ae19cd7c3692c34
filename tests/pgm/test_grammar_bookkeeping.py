"""The MH chain's cheap bookkeeping paths in pgm.grammar give what the general ones give:
``with_probs`` (re-weights without rebuilding the layout) against the constructor,
``canonical_production_keys`` against a direct labelling, the canonical form invariant under a
renaming of the nonterminals, and bad probabilities rejected by ``with_probs`` as by the
constructor."""

import math
import random

import pytest
from hypothesis import given, settings, strategies as st

from pgm.errors import GrammarError
from pgm.grammar import Grammar, Production, canonical_form, canonical_production_keys, least_general_grammar

ATTRS = ("start", "nonterminals", "terminals", "rules", "nonterminal_index", "terminal_index", "production_index")


def _grammar():
    return Grammar.from_text("S -> A B [0.5] | a A [0.5]\nA -> a [0.3] | B b [0.7]\nB -> b [1.0]\n")


def _rebuilt(g, values, normalize):
    return Grammar([Production(p.lhs, p.rhs, v) for p, v in zip(g.productions, values)], g.start,
                   normalize=normalize)


@pytest.mark.parametrize("normalize", [True, False])
def test_with_probs_equals_the_constructor(normalize):
    rng = random.Random(0)
    g = least_general_grammar([("a", "b"), ("a", "b", "b"), ("b", "a")] * 2 + [("a", "b")])
    g = _grammar() if not normalize else g
    for _ in range(20):
        if normalize:
            values = [rng.random() + 0.01 for _ in g.productions]
        else:
            values = [p.prob for p in g.productions]
        fast, slow = g.with_probs(values, normalize=normalize), _rebuilt(g, values, normalize)
        assert [(p.lhs, p.rhs, p.prob) for p in fast.productions] == [(p.lhs, p.rhs, p.prob) for p in slow.productions]
        for a in ATTRS:
            assert getattr(fast, a) == getattr(slow, a), a
        assert fast == slow and hash(fast) == hash(slow)
        assert fast.index.rhs.tolist() == slow.index.rhs.tolist()


def test_canonical_production_keys_label_each_production():
    g = _grammar()
    key, colour = canonical_form(g)
    want = [(colour[p.lhs], tuple(("N", colour[s]) if s in colour else ("T", s) for s in p.rhs))
            for p in g.productions]
    assert canonical_production_keys(g, colour) == want


def test_canonical_form_is_invariant_under_renaming():
    g = least_general_grammar([("a", "b", "c"), ("a", "c"), ("b", "b", "a", "c")])
    ren = {a: f"X{len(g.nonterminals) - i}" for i, a in enumerate(g.nonterminals)}
    ren[g.start] = g.start
    h = Grammar([Production(ren[p.lhs], tuple(ren.get(s, s) for s in p.rhs), p.prob)
                 for p in reversed(g.productions)], g.start)
    assert canonical_form(g)[0] == canonical_form(h)[0]
    assert canonical_form(g, with_probs=True)[0] == canonical_form(h, with_probs=True)[0]
    other = Grammar([Production(p.lhs, p.rhs[::-1], p.prob) for p in g.productions], g.start)
    assert canonical_form(other)[0] != canonical_form(g)[0]


BAD = st.sampled_from([-0.5, -1e-300, math.inf, -math.inf, math.nan])


@settings(max_examples=40, deadline=None)
@given(bad=BAD, where=st.integers(0, 4), normalize=st.booleans())
def test_with_probs_rejects_bad_probabilities_like_the_constructor(bad, where, normalize):
    g = _grammar()
    values = [p.prob for p in g.productions]
    values[where % len(values)] = bad
    with pytest.raises(GrammarError) as fast:
        g.with_probs(values, normalize=normalize)
    with pytest.raises(GrammarError) as slow:
        _rebuilt(g, values, normalize)
    assert str(fast.value) == str(slow.value)


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(0.0, 10.0), normalize=st.booleans())
def test_with_probs_sums_like_the_constructor(scale, normalize):
    """Zero sums under ``normalize`` and sums away from 1 without it: the same error or none."""
    g = _grammar()
    values = [p.prob * scale for p in g.productions]
    outcomes = []
    for build in (lambda: g.with_probs(values, normalize=normalize), lambda: _rebuilt(g, values, normalize)):
        try:
            outcomes.append([p.prob for p in build().productions])
        except GrammarError as e:
            outcomes.append(str(e))
    assert outcomes[0] == outcomes[1]


# The plain algorithm (every signature ranked in every round), as pgm.grammar had it before
# singleton classes were skipped: the oracle for the canonical form's exact key and labels.
def _plain_refine(nts, start, rows, colour):
    while True:
        def label(s):
            return ("N", colour[s]) if s in colour else ("T", s)
        sigs = {a: (colour[a], tuple(sorted((tuple(map(label, rhs)), p) for rhs, p in rows[a]))) for a in nts}
        rank = {sig: i + 1 for i, sig in enumerate(sorted(set(sigs.values())))}
        new = {a: rank[sigs[a]] for a in nts}
        new[start] = 0
        if len(set(new.values())) == len(set(colour.values())):
            return new
        colour = new


def _plain_canonical_form(g, with_probs):
    start = g.start
    nts = [a for a in g.nonterminals if a != start]
    rows = {a: [(p.rhs, round(p.prob, 9) if with_probs else 0.0) for p in g.rules[a]] for a in g.nonterminals}

    def key_of(colour):
        def label(s):
            return ("N", colour[s]) if s in colour else ("T", s)
        return tuple(sorted((colour[a], tuple(sorted((tuple(map(label, rhs)), p) for rhs, p in rows[a])))
                            for a in g.nonterminals))

    def search(colour, depth=0):
        colour = _plain_refine(nts, start, rows, colour)
        classes = {}
        for a in nts:
            classes.setdefault(colour[a], []).append(a)
        tied = [m for _, m in sorted(classes.items()) if len(m) > 1]
        if not tied or depth > 6:
            return key_of(colour), colour
        best = None
        for a in tied[0]:
            c2 = {x: 2 * v for x, v in colour.items()}
            c2[a] = 2 * colour[a] - 1
            cand = search(c2, depth + 1)
            if best is None or cand[0] < best[0]:
                best = cand
        return best

    init = {a: 1 for a in nts}
    init[start] = 0
    key, colour = search(init)
    return (start, key), colour


@st.composite
def _random_grammars(draw):
    """Small grammars with symmetric parts (copies of one rule shape under other names, so colour
    classes tie and the individualising search runs), all-terminal and mixed right-hand sides."""
    n = draw(st.integers(1, 7))
    nts = ["S"] + [f"N{i}" for i in range(n)]
    syms = nts + ["a", "b", "c"]
    prods = {}
    for a in nts:
        for _ in range(draw(st.integers(1, 3))):
            rhs = tuple(draw(st.lists(st.sampled_from(syms), min_size=1, max_size=3)))
            prods[(a, rhs)] = draw(st.sampled_from([0.25, 0.5, 1.0, 0.3]))
    if draw(st.booleans()):           # a renamed copy of every N-rule: ties
        for (a, rhs), p in list(prods.items()):
            if a != "S":
                prods[(a + "c", tuple(s + "c" if s.startswith("N") else s for s in rhs))] = p
        prods[("S", tuple(x for x in nts[1:2] + [nts[1] + "c"] if x))] = 0.5
    return Grammar([Production(a, rhs, p) for (a, rhs), p in prods.items()], "S", normalize=True)


@settings(max_examples=120, deadline=None)
@given(g=_random_grammars(), with_probs=st.booleans())
def test_the_canonical_form_is_the_plain_algorithms_key_and_labels(g, with_probs):
    # fresh grammar objects: the structural form is memoised on the object
    fresh = Grammar(g.productions, g.start)
    fast = canonical_form(fresh, with_probs=with_probs)
    assert fast == _plain_canonical_form(g, with_probs)
    colour = fast[1]        # the production keys from the rows just prepared, and from scratch
    want = [(colour[p.lhs], tuple(("N", colour[s]) if s in colour else ("T", s) for s in p.rhs))
            for p in g.productions]
    assert canonical_production_keys(fresh, colour) == want == canonical_production_keys(g, colour)


def test_the_canonical_form_is_the_plain_algorithms_on_induction_grammars():
    rng = random.Random(3)
    seqs = [tuple(rng.choice("abc") for _ in range(rng.randint(1, 5))) for _ in range(30)]
    g = least_general_grammar(seqs)
    from pgm.inference.operators import ProposalSpace, propose_compiled
    import torch

    space, gen, seen = ProposalSpace(), torch.Generator().manual_seed(0), 0
    for _ in range(60):
        move = propose_compiled(g, space, gen)[0]
        if move is None:
            continue
        g = move.grammar
        assert canonical_form(Grammar(g.productions, g.start)) == _plain_canonical_form(g, False)
        seen += 1
    assert seen > 30


@settings(max_examples=60, deadline=None)
@given(g=_random_grammars(), zero=st.integers(0, 20), eta=st.sampled_from([(5.0, 2.0, 3.0), (1.5, 0.7, 11.0)]))
def test_the_grammar_poisson_prior_is_its_plain_formula(g, zero, eta):
    # one-production rules and cached Poisson terms take shortcuts: the same float as eq. 4.8-4.10
    from pgm.models.grammar_prior import GrammarPoissonPrior, _logsumexp, poisson_log_pmf

    multi = [a for a in g.nonterminals if len(g.rules[a]) > 1]
    if multi:                             # a zero probability: its mass moved to a sibling
        a = multi[zero % len(multi)]
        probs = {p.key: p.prob for p in g.productions}
        first, second = g.rules[a][0], g.rules[a][1]
        probs[second.key] += probs[first.key]
        probs[first.key] = 0.0
        g = g.with_probs(probs)
    prior = GrammarPoissonPrior(*eta)
    rules = [poisson_log_pmf(len(g.rules[a]), eta[1]) + _logsumexp(
        (math.log(p.prob) if p.prob > 0 else -math.inf) + poisson_log_pmf(len(p.rhs), eta[2]) for p in g.rules[a])
        for a in g.nonterminals]
    n = len(g.nonterminals)
    assert prior.log_prob(g) == poisson_log_pmf(n, eta[0]) - math.log(n) + _logsumexp(rules)
    assert [prior.rule_log_prob(g, a) for a in g.nonterminals] == rules


def _plain_prune(grammar, tol=1e-10):
    """The fixed point of pgm.inference.induction.prune_unused without its shortcut."""
    nti = grammar.nonterminal_index
    need = {p.key: frozenset(s for s in p.rhs if s in nti) for p in grammar.productions if p.prob > tol}
    keep = set(need)
    while True:
        alive = {lhs for lhs, _ in keep}
        new = {k for k in keep if need[k] <= alive}
        reach, stack = {grammar.start}, [grammar.start]
        while stack:
            a = stack.pop()
            for k in new:
                if k[0] == a:
                    for s in need[k] - reach:
                        reach.add(s)
                        stack.append(s)
        new = {k for k in new if k[0] in reach}
        if new == keep:
            break
        keep = new
    if not any(lhs == grammar.start for lhs, _ in keep) or len(keep) == len(grammar.productions):
        return grammar
    return Grammar([p for p in grammar.productions if p.key in keep], grammar.start, normalize=True)


@settings(max_examples=80, deadline=None)
@given(g=_random_grammars(), zeros=st.lists(st.integers(0, 30), max_size=2), orphan=st.booleans())
def test_prune_unused_is_its_fixed_point(g, zeros, orphan):
    from pgm.inference.induction import prune_unused

    prods = list(g.productions)
    if orphan:                            # an unreachable nonterminal
        prods.append(Production("U", ("a", "S"), 1.0))
    multi = [a for a in g.nonterminals if len(g.rules[a]) > 1]
    probs = {p.key: p.prob for p in prods}
    for z in zeros:
        if multi:
            a = multi[z % len(multi)]
            first, second = g.rules[a][0], g.rules[a][1]
            probs[second.key] += probs[first.key]
            probs[first.key] = 0.0
    g = Grammar([Production(p.lhs, p.rhs, probs[p.key]) for p in prods], g.start, normalize=True)
    fast, slow = prune_unused(g), _plain_prune(g)
    assert (fast is g) == (slow is g)
    assert [(p.lhs, p.rhs, p.prob) for p in fast.productions] == [(p.lhs, p.rhs, p.prob) for p in slow.productions]


@settings(max_examples=25, deadline=None)
@given(g=_random_grammars(), seed=st.integers(0, 2 ** 16), scale=st.sampled_from([1.0, 3.0, 1e-300, 0.1]))
def test_from_groups_equals_the_normalising_constructor(g, seed, scale):
    """Grammar._from_groups (the operators' constructor, checks skipped) gives what
    Grammar(..., normalize=True) gives: the same productions and floats, unchanged productions
    kept as objects, the same order (start first, then the groups' order), symbols and maps."""
    rng = random.Random(seed)
    groups = {}
    for a in g.nonterminals:
        ps = [Production(a, p.rhs, p.prob * scale * rng.choice([1.0, 1.0, rng.random() + 0.01])) for p in g.rules[a]]
        rng.shuffle(ps)
        groups[a] = ps
    order = list(groups)
    rng.shuffle(order)
    groups = {a: groups[a] for a in order}
    fast = Grammar._from_groups(groups, g.start)
    slow = Grammar([p for ps in groups.values() for p in ps], g.start, normalize=True)
    assert [(p.lhs, p.rhs, p.prob) for p in fast.productions] == [(p.lhs, p.rhs, p.prob) for p in slow.productions]
    assert all((p is q) == (q in groups[q.lhs]) for p, q in zip(fast.productions, slow.productions))
    for a in ATTRS:
        assert getattr(fast, a) == getattr(slow, a), a
    assert fast == slow and hash(fast) == hash(slow)
    assert fast.index.rhs.tolist() == slow.index.rhs.tolist()
    with pytest.raises(GrammarError):
        Grammar._from_groups({a: ps for a, ps in groups.items() if a != g.start}, g.start)


def _renamed(g, seed):
    """``g`` with its non-start nonterminals renamed at random and its productions shuffled."""
    rng = random.Random(seed)
    others = [a for a in g.nonterminals if a != g.start]
    names = [f"R{i}" for i in range(len(others))]
    rng.shuffle(names)
    ren = dict(zip(others, names))
    prods = [Production(ren.get(p.lhs, p.lhs), tuple(ren.get(s, s) for s in p.rhs), p.prob) for p in g.productions]
    rng.shuffle(prods)
    return Grammar(prods, g.start)


@settings(max_examples=40, deadline=None)
@given(gs=st.lists(_random_grammars(), min_size=1, max_size=6), picks=st.lists(st.integers(0, 2 ** 16), max_size=12))
def test_the_structure_table_is_a_dict_keyed_by_the_canonical_form(gs, picks):
    """StructureTable (canonical forms only where invariants meet) answers every setdefault and
    find as a dict keyed by canonical_form(g)[0] does, in the same insertion order; isomorphic
    grammars have one structure_invariant."""
    from pgm.grammar import StructureTable, structure_invariant

    stream = list(gs)
    for k in picks:         # renamed copies of earlier grammars: hits under other names
        stream.append(_renamed(stream[k % len(stream)], k))
    table, plain = StructureTable(), {}
    for i, g in enumerate(stream):
        key = canonical_form(Grammar(g.productions, g.start))[0]
        fresh = Grammar(g.productions, g.start)          # no memo of the form on it
        found = table.find(fresh)
        assert (found is None) == (key not in plain)
        if found is not None:
            assert found[1] == plain[key] and canonical_form(found[0])[0] == key
            assert structure_invariant(found[0]) == structure_invariant(g)
        assert table.setdefault(fresh, i) == plain.setdefault(key, i)
        assert len(table) == len(plain)
    assert table.values() == list(plain.values())
    table.clear()
    assert len(table) == 0 and table.find(stream[0]) is None and table.values() == []


@settings(max_examples=40, deadline=None)
@given(g=_random_grammars())
def test_the_canonical_form_leaves_no_reference_cycle(g):
    """The canonical form's individualisation search (ties included: renamed copies) makes no
    reference cycle: with the cyclic collector paused, everything it allocated is freed by
    reference counting (what lets an MH chain pause the collector, inference.induction)."""
    import gc

    fresh = Grammar(g.productions, g.start)
    gc.collect()
    gc.disable()
    try:
        canonical_form(fresh)
        canonical_form(fresh, with_probs=True)
        assert gc.collect() == 0
    finally:
        gc.enable()


def test_structure_tokens_are_shared_by_with_probs_copies_only():
    from pgm.grammar import structure_token

    g = _grammar()
    copy = g.with_probs([0.25, 0.75, 0.5, 0.5, 1.0], normalize=True)
    again = copy.with_probs([p.prob for p in g.productions])
    assert structure_token(copy) is structure_token(g) is structure_token(again)
    assert structure_token(Grammar(g.productions, g.start)) is not structure_token(g)   # built apart
