"""Operators, domains and proposal programs of the grammar MH (thesis §4.5.2–4.5.3)."""

import itertools
import math
from collections import Counter

import pyro
import pytest
import torch
from hypothesis import given, settings, strategies as st
from pyro.distributions.testing.gof import multinomial_goodness_of_fit

from pgm.inference.induction import GrammarMH
from pgm.inference.operators import (OPERATORS, Connectivity, ProposalSpace, canonical_form, conditioned_log_prob,
                                 domains, first_last_sets, is_connected, log_prob_of_choice, merge, occurrences,
                                 propose, reverse_log_prob, inverse_choice)
from pgm.models.grammar_prior import GrammarPoissonPrior
from pgm.grammar import Grammar, Production, least_general_grammar
from pgm.sim.demos import TICTACTOE_GRAMMAR, TICTACTOE_TURNS

# the thesis' 15 observations (GR 4.6: 5, 3, 4, 3), in that order
TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]

G47 = Grammar.from_text(TICTACTOE_GRAMMAR)  # GR 4.7

# A grammar with every operator applicable, recursion and shared symbols.
RICH = Grammar.from_text("""
S -> A B | B A c | A
A -> a b | a A
B -> b c | c A b d
""")


def structure(g):
    return Grammar([Production(p.lhs, p.rhs, 1.0) for p in g.productions], g.start, normalize=True)


def some_grammars():
    g46 = least_general_grammar(TTT)
    return [g46, G47, RICH, merge(RICH, "A", "B")[0]]


# --- independent closed forms ---------------------------------------------------------------
def brute_chunk_domain(g):
    out = set()
    for a in g.nonterminals:
        for p in g.rules[a]:
            r = p.rhs
            for i in range(len(r)):
                for j in range(i + 2, len(r) + 1):
                    if len(g.rules[a]) == 1 and (i, j) == (0, len(r)):
                        continue
                    out.add(r[i:j])
    return out


def brute_sizes(g):
    non_start = [a for a in g.nonterminals if a != g.start]
    n_occ = {a: sum(s == a for p in g.productions for s in p.rhs) for a in g.nonterminals}
    split = [a for a in non_start if len(g.rules[a]) >= 2 and n_occ[a] >= 2]
    sole = {g.rules[b][0].rhs[0] for b in g.nonterminals if len(g.rules[b]) == 1 and len(g.rules[b][0].rhs) == 1}
    insert = [a for a in non_start if len(g.rules[a]) == 1 and a not in g.rules[a][0].rhs and a not in sole]

    def unit_path(x, y):
        seen, stack = {x}, [x]
        while stack:
            u = stack.pop()
            if u == y:
                return True
            for p in g.rules.get(u, ()):
                if len(p.rhs) == 1 and p.rhs[0] in g.rules and p.rhs[0] not in seen:
                    seen.add(p.rhs[0])
                    stack.append(p.rhs[0])
        return False

    merge_ = [(a, b) for a, b in itertools.combinations(non_start, 2) if not unit_path(a, b) and not unit_path(b, a)]
    return {"merge": len(merge_), "split": len(split), "chunk": len(brute_chunk_domain(g)), "insert": len(insert)}, n_occ


def closed_form(g, move, weights):
    sizes, n_occ = brute_sizes(g)
    w = {op: weights[op] * (sizes[op] > 0) for op in OPERATORS}
    p_op = w[move.op] / sum(w.values())
    if move.op == "split":
        a = move.choice[0]
        r, n = len(g.rules[a]), n_occ[a]
        return math.log(p_op) - math.log(sizes["split"]) + math.log(2 / ((2 ** r - 2) * (2 ** n - 2)))  # (4.12)
    return math.log(p_op) - math.log(sizes[move.op])  # (4.13)-(4.15)


@pytest.mark.parametrize("weights", [{op: 1.0 for op in OPERATORS},
                                     {"merge": 1.0, "split": 1.0, "chunk": 2.0, "insert": 2.0}])
def test_proposal_trace_log_prob_equals_closed_forms(weights):
    pyro.set_rng_seed(3)
    space = ProposalSpace(weights)
    seen_ops = set()
    for g in some_grammars():
        for _ in range(60):
            move, lq = propose(g, space)
            seen_ops.add(move.op)
            assert lq == pytest.approx(closed_form(g, move, weights), abs=1e-10)
    assert seen_ops == set(OPERATORS)


def test_proposal_samples_follow_their_trace_probabilities():
    pyro.set_rng_seed(0)
    g = RICH
    space = ProposalSpace()
    n = 2500
    counts, probs = Counter(), {}
    for _ in range(n):
        move, lq = propose(g, space)
        key = canonical_form(move.grammar)[0]
        counts[key] += 1
        probs[key] = lq
    # the distinct outcomes of split (first production kept in part one) are distinct grammars
    total = sum(math.exp(v) for v in probs.values())
    assert total <= 1 + 1e-9
    keys = sorted(counts, key=lambda k: -probs[k])
    p = torch.tensor([math.exp(probs[k]) for k in keys], dtype=torch.float64)
    c = torch.tensor([counts[k] for k in keys], dtype=torch.float64)
    assert multinomial_goodness_of_fit(p, c, total_count=n) > 1e-3


def test_every_move_followed_by_its_inverse_gives_back_the_grammar():
    pyro.set_rng_seed(7)
    space = ProposalSpace()
    n_checked = Counter()
    for g in some_grammars():
        for _ in range(80):
            move, _ = propose(g, space)
            data = inverse_choice(g, move, space)
            if data is None:
                # only merges/inserts that joined identical productions, or splits whose parts are
                # not a merge pair, lack an exact inverse
                assert (not move.exact_inverse) or move.op == "split" or move.op == "merge"
                continue
            lp, back = log_prob_of_choice(move.grammar, space, data)
            assert lp > -math.inf
            if not move.exact_inverse:
                continue
            assert structure(back.grammar).isomorphic(structure(g)), (move.op, move.choice)
            n_checked[move.op] += 1
    assert all(n_checked[op] >= 5 for op in OPERATORS), n_checked


def test_insert_whose_body_occurs_elsewhere_has_no_exact_inverse():
    # Inserting A puts "a b" into S's first production; S's second already holds "a b", so the
    # inverse chunk would replace both occurrences and cannot give the grammar back.
    g = Grammar.from_text("S -> A c [0.5] | a b d [0.5]\nA -> a b")
    space = ProposalSpace({"insert": 1.0, "chunk": 1.0})
    data = {"op": torch.tensor(OPERATORS.index("insert")), "insert.nonterminal": torch.tensor(0)}
    _, move = log_prob_of_choice(g, space, data)
    assert move.op == "insert" and not move.exact_inverse
    back = log_prob_of_choice(move.grammar, space, inverse_choice(g, move, space))[1]
    assert not structure(back.grammar).isomorphic(structure(g))
    assert reverse_log_prob(g, move, space, exact=True) == -math.inf
    assert reverse_log_prob(g, move, space, exact=False) > -math.inf
    # Without the second occurrence the same insert is undone exactly.
    h = Grammar.from_text("S -> A c [0.5] | a d [0.5]\nA -> a b")
    _, move = log_prob_of_choice(h, space, data)
    assert move.exact_inverse and reverse_log_prob(h, move, space, exact=True) > -math.inf


def test_merge_joins_identical_productions_and_adds_probabilities():
    g = Grammar.from_text("S -> X c [0.3] | Y c [0.7]\nX -> a [1.0]\nY -> a [0.5] | b [0.5]")
    g2, dedup = merge(g, "X", "Y", "Z")
    assert dedup
    assert g2.prob("S", ("Z", "c")) == pytest.approx(1.0)
    assert set(p.rhs for p in g2.rules["Z"]) == {("a",), ("b",)}
    assert g2.prob("Z", ("a",)) == pytest.approx(0.75)


def test_start_symbol_is_never_touched():
    for g in some_grammars():
        d = domains(g)
        assert g.start not in d.split and g.start not in d.insert
        assert all(g.start not in pair for pair in d.merge)


# --- the chain targets the prior when the likelihood is off --------------------------------
TINY = least_general_grammar([("a", "b", "c"), ("a", "b")])


class TruncatedPrior:
    """Grammar Poisson prior restricted to grammars with at most ``k`` nonterminals (a finite space)."""

    def __init__(self, k=3):
        self.base, self.k = GrammarPoissonPrior(3, 2, 2), k

    def log_prob(self, g):
        return self.base.log_prob(g) if len(g.nonterminals) <= self.k else -math.inf


def _all_moves(g, space):
    """Every proposal from g with its probability, by conditioning the program on each choice."""
    d = space.domains(g)
    out = []
    for op in OPERATORS:
        k = torch.tensor(OPERATORS.index(op))
        if op == "merge":
            choices = [{"merge.pair": torch.tensor(i)} for i in range(len(d.merge))]
        elif op == "chunk":
            choices = [{"chunk.sequence": torch.tensor(i)} for i in range(len(d.chunk))]
        elif op == "insert":
            choices = [{"insert.nonterminal": torch.tensor(i)} for i in range(len(d.insert))]
        else:
            choices = []
            for i, a in enumerate(d.split):
                r, n = len(g.rules[a]), len(occurrences(g, a))
                for pm in itertools.product([False, True], repeat=r - 1):
                    if not any(pm):
                        continue
                    for om in itertools.product([False, True], repeat=n):
                        if all(om) or not any(om):
                            continue
                        choices.append({"split.nonterminal": torch.tensor(i),
                                        "split.productions": torch.tensor(pm, dtype=torch.bool),
                                        "split.occurrences": torch.tensor(om, dtype=torch.bool)})
        for c in choices:
            data = dict(c, op=k)
            lp, move = log_prob_of_choice(g, space, data)
            # the reverse moves of the chain are scored without running the program: same float
            assert conditioned_log_prob(g, space, data) == lp, (op, c)
            if lp > -math.inf:
                out.append((move, lp))
    return out


def _enumerate_space(g0, space, prior):
    key0 = canonical_form(g0)[0]
    states = {key0: g0}
    edges = {}
    frontier = [g0]
    while frontier:
        g = frontier.pop()
        kg = canonical_form(g)[0]
        edges[kg] = []
        for move, lq in _all_moves(g, space):
            lr = reverse_log_prob(g, move, space, exact=True)
            if lr == -math.inf:
                continue
            if prior.log_prob(structure(move.grammar)) == -math.inf:
                continue
            k2 = canonical_form(move.grammar)[0]
            edges[kg].append((k2, lq, lr))
            if k2 not in states:
                states[k2] = move.grammar
                frontier.append(move.grammar)
        assert len(states) < 400
    return states, edges


def test_kernel_satisfies_detailed_balance_for_the_prior():
    space = ProposalSpace()
    prior = TruncatedPrior(3)
    states, edges = _enumerate_space(TINY, space, prior)
    assert len(states) >= 6
    uniform = {k: structure(g) for k, g in states.items()}
    logp = {k: prior.log_prob(g) for k, g in uniform.items()}
    # transition mass i -> j (summed over moves), min(1, ratio) acceptance
    flow = Counter()
    for i, out in edges.items():
        for j, lq, lr in out:
            log_a = min(0.0, logp[j] - logp[i] + lr - lq)
            flow[(i, j)] += math.exp(logp[i] + lq + log_a)
    for (i, j), f in flow.items():
        assert f == pytest.approx(flow[(j, i)], rel=1e-9), (i, j)


@pytest.mark.slow
def test_chain_with_likelihood_off_reproduces_the_prior():
    space = ProposalSpace()
    prior = TruncatedPrior(3)
    states, _ = _enumerate_space(TINY, space, prior)
    keys = sorted(states, key=str)
    logp = torch.tensor([prior.log_prob(structure(states[k])) for k in keys], dtype=torch.float64)
    probs = torch.softmax(logp, 0)
    mh = GrammarMH(prior, steps=2000, temperature=1.0, likelihood=False, parameters="uniform", exact=True,
                   keep_grammars=True, progress_bar=False)
    res = mh.fit([("a", "b", "c"), ("a", "b")], seed=11)
    # the chain's state after each step, thinned against autocorrelation (1,000 draws)
    visits = Counter()
    cur = canonical_form(TINY)[0]
    for k, rec in enumerate(res.history):
        if rec.accepted:
            cur = canonical_form(rec.grammar)[0]
        if k % 2 == 0:
            visits[cur] += 1
    assert set(visits) <= set(keys)
    n = sum(visits.values())
    # pool the states with fewer than 5 expected visits into one bin
    big = [i for i, k in enumerate(keys) if n * float(probs[i]) >= 5]
    small = [i for i in range(len(keys)) if i not in big]
    p = torch.stack([probs[i] for i in big] + ([probs[small].sum()] if small else []))
    c = torch.tensor([visits[keys[i]] for i in big] + ([sum(visits[keys[i]] for i in small)] if small else []),
                     dtype=torch.float64)
    assert len(big) >= 8
    assert multinomial_goodness_of_fit(p, c) > 1e-3


# --- connectivity is never broken -----------------------------------------------------------
TERMS = ("a", "b", "c", "d")


@st.composite
def connected_problem(draw):
    succ = {t: frozenset(u for u in TERMS if draw(st.booleans())) | {t} for t in TERMS}
    seqs = []
    for _ in range(draw(st.integers(1, 4))):
        s = [draw(st.sampled_from(TERMS))]
        for _ in range(draw(st.integers(1, 5))):
            nxt = sorted(succ[s[-1]])
            s.append(draw(st.sampled_from(nxt)))
        seqs.append(tuple(s))
    return Connectivity(succ), seqs, draw(st.integers(0, 2 ** 31 - 1))


@settings(max_examples=40, deadline=None)
@given(connected_problem())
def test_no_move_ever_breaks_connectivity(problem):
    conn, seqs, seed = problem
    g = least_general_grammar(seqs)
    assert is_connected(g, conn)
    space = ProposalSpace(connectivity=conn)
    pyro.set_rng_seed(seed)
    for _ in range(25):
        move, _ = propose(g, space)
        if move is None:
            break
        assert is_connected(move.grammar, conn), (move.op, move.choice)
        g = move.grammar


def test_union_compatibility_would_break_connectivity():
    # The thesis' union form accepts this merge; the intersection form refuses it.
    conn = Connectivity({"x": frozenset({"a", "x"}), "a": frozenset({"a", "b", "x"}), "b": frozenset({"a", "b", "x"})})
    g = Grammar.from_text("S -> x A | B\nA -> a\nB -> a b | b a")
    first, _ = first_last_sets(g)
    union = lambda nt: set().union(*(conn.con_prev(t, g.terminals) for t in first[nt]))  # noqa: E731
    assert union("A") == union("B")
    assert ("A", "B") not in domains(g, conn).merge
    assert not is_connected(merge(g, "A", "B")[0], conn)


def test_is_connected_matches_brute_force_over_the_language():
    conn = Connectivity({"a": frozenset({"b"}), "b": frozenset({"c", "a"}), "c": frozenset({"a"})})
    g = Grammar.from_text("S -> A B | a\nA -> a b | c\nB -> c | a b")

    def language(sym):
        if sym not in g.rules:
            return {(sym,)}
        out = set()
        for p in g.rules[sym]:
            parts = [language(s) for s in p.rhs]
            for combo in itertools.product(*parts):
                out.add(tuple(x for c in combo for x in c))
        return out

    ok = all(conn.connectible(x, y) for s in language("S") for x, y in zip(s, s[1:]))
    assert is_connected(g, conn) == ok
    assert not ok  # c -> c occurs (A -> c, B -> c)


def test_reverse_moves_scored_without_the_program_equal_the_traced_program(monkeypatch):
    """Every choice at the tic-tac-toe grammars (GR 4.6, GR 4.7), also with a sampled chunk
    domain, gets exactly the traced program's log-probability from conditioned_log_prob."""
    import pgm.inference.operators as ops

    for g in (least_general_grammar(TTT), G47):
        assert _all_moves(g, ProposalSpace())
    monkeypatch.setattr(ops, "ENUMERATED_SPANS", 0)
    assert _all_moves(least_general_grammar(TTT), ProposalSpace())


@pytest.mark.parametrize("sampled_chunks", [False, True])
def test_compiled_proposal_makes_the_traced_programs_draws(monkeypatch, sampled_chunks):
    """propose_compiled draws from the generator what the Pyro program draws from the same
    stream (under generator_as_global_rng): the same move, choices and log q to the last bit,
    and the generator left in the same state, over many seeds, grammars and weightings
    (zero weights, a connectivity restriction, a sampled chunk domain, no applicable operator)."""
    import pgm.inference.operators as ops
    from pgm.inference.operators import generator_as_global_rng, propose_compiled, propose_traced

    if sampled_chunks:
        monkeypatch.setattr(ops, "ENUMERATED_SPANS", 0)
    conn = Connectivity({"a": {"b", "c"}, "b": {"c", "a"}, "c": {"a", "b", "d"}, "d": {"a"}})
    spaces = [ProposalSpace(), ProposalSpace({"merge": 1.0, "split": 3.0, "chunk": 0.5}),
              ProposalSpace({"insert": 1.0, "split": 2.0}), ProposalSpace(connectivity=conn)]
    grammars = some_grammars() + [Grammar.from_text("S -> a b")]
    seen = Counter()
    for seed in range(8):
        for g in grammars:
            for space in spaces:
                fast, slow = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
                m1, lq1, c1 = propose_compiled(g, space, fast)
                with generator_as_global_rng(slow):
                    m2, lq2, c2 = propose_traced(g, space)
                assert m1 == m2 and lq1 == lq2
                assert c1.keys() == c2.keys() and all(torch.equal(c1[k], c2[k]) for k in c1)
                assert all(c1[k].dtype == c2[k].dtype and c1[k].shape == c2[k].shape for k in c1)
                assert torch.equal(fast.get_state(), slow.get_state())
                seen[m1.op if m1 else None] += 1
    assert set(seen) == set(OPERATORS) | {None} and min(seen.values()) >= 8, seen


def test_chunk_domain_is_the_spans_in_order_of_first_appearance(monkeypatch):
    """Ω_chunk (from the cached per-right-hand-side spans) is the ordered enumeration: left
    side, production, start, end, first appearance kept; also right after the span cache is
    cleared for being full."""
    import random

    import pgm.inference.operators as ops

    def reference(g):
        seen = {}
        for a in g.nonterminals:
            single = len(g.rules[a]) == 1
            for p in g.rules[a]:
                r = p.rhs
                for i in range(len(r) - 1):
                    for j in range(i + 2, len(r) + 1):
                        if not (single and i == 0 and j == len(r)):
                            seen.setdefault(r[i:j], None)
        return tuple(seen)

    rnd = random.Random(2)
    grammars = some_grammars() + [least_general_grammar(
        [tuple(rnd.choice("abc") for _ in range(rnd.randint(2, 9))) for _ in range(6)]) for _ in range(5)]
    for limit in (ops.SPAN_CACHE_SYMBOLS, 40):
        monkeypatch.setattr(ops, "SPAN_CACHE_SYMBOLS", limit)
        for g in grammars + grammars:
            assert domains(g).chunk == reference(g)
            assert set(reference(g)) == brute_chunk_domain(g)


@pytest.mark.parametrize("sampled_chunks", [False, True])
def test_reverse_log_q_from_plain_sites_equals_the_tensor_path(monkeypatch, sampled_chunks):
    """mh_step's reverse log q (``reverse_log_prob(exact=False)``, scored from plain site values
    without tensors) is the float of the tensor path (``inverse=inverse_choice``, then
    conditioned_log_prob or the closed form), for every operator, with and without a
    connectivity restriction and with a sampled chunk domain; the plain sites are the tensors'."""
    import pgm.inference.operators as ops
    from pgm.inference.operators import _inverse_sites, propose_compiled

    if sampled_chunks:
        monkeypatch.setattr(ops, "ENUMERATED_SPANS", 0)
    conn = Connectivity({"a": {"b", "c"}, "b": {"c", "a"}, "c": {"a", "b", "d"}, "d": {"a"}})
    seen = Counter()
    for space in (ProposalSpace(), ProposalSpace(connectivity=conn)):
        for g in some_grammars():
            gen = torch.Generator().manual_seed(0)
            for _ in range(25):
                move, _, _ = propose_compiled(g, space, gen)
                fast = reverse_log_prob(g, move, space, exact=False)
                slow = reverse_log_prob(g, move, space, exact=False, inverse=inverse_choice)
                assert fast == slow or (math.isnan(fast) and math.isnan(slow)), (move.op, move.choice)
                plain, data = _inverse_sites(g, move, space), inverse_choice(g, move, space)
                assert (plain is None) == (data is None)
                if data is not None:
                    assert plain.keys() == data.keys()
                    assert all(torch.equal(torch.tensor(plain[k]), data[k]) for k in data)
                seen[move.op, fast > -math.inf] += 1
                g = move.grammar
    assert {op for op, finite in seen if finite} == set(OPERATORS), seen


def _plain_first_last(g):
    """first/last sets by the plain fixed point over all productions (the oracle)."""
    first = {a: set() for a in g.nonterminals}
    last = {a: set() for a in g.nonterminals}
    changed = True
    while changed:
        changed = False
        for p in g.productions:
            for table, s in ((first, p.rhs[0]), (last, p.rhs[-1])):
                add = table[s] if s in table else {s}
                if not add <= table[p.lhs]:
                    table[p.lhs] |= add
                    changed = True
    return first, last


@st.composite
def random_grammar(draw, max_nts=6):
    """A grammar over a few terminals with recursion, unit cycles and shared heads allowed."""
    k = draw(st.integers(1, max_nts))
    nts = [f"N{i}" for i in range(k)]
    symbols = nts + ["a", "b", "c", "d"]
    prods = []
    for a in nts:
        rhss = draw(st.lists(st.lists(st.sampled_from(symbols), min_size=1, max_size=4).map(tuple),
                             min_size=1, max_size=4, unique=True))
        prods.extend((a, r, 1.0) for r in rhss)
    return Grammar(prods, "N0", normalize=True)


@settings(max_examples=40, deadline=None)
@given(random_grammar())
def test_first_last_sets_equal_the_plain_fixed_point(g):
    first, last = first_last_sets(g)
    plain_first, plain_last = _plain_first_last(g)
    assert first == plain_first and last == plain_last
    assert list(first) == list(g.nonterminals) and all(type(v) is frozenset for v in first.values())


def _plain_domains(g, conn):
    """Ω_merge, Ω_split, Ω_chunk, Ω_insert by the plain definitions (module doc), in the
    domains' order: the oracle for operators.domains."""
    nts = [a for a in g.nonterminals if a != g.start]
    count = {a: sum(p.rhs.count(a) for p in g.productions) for a in g.nonterminals}
    split = tuple(a for a in nts if len(g.rules[a]) >= 2 and count[a] >= 2)
    sole = {g.rules[a][0].rhs[0] for a in g.nonterminals if len(g.rules[a]) == 1 and len(g.rules[a][0].rhs) == 1}
    insert = tuple(a for a in nts if len(g.rules[a]) == 1 and a not in g.rules[a][0].rhs and a not in sole)
    spans = {}
    for a in g.nonterminals:
        for p in g.rules[a]:
            n = len(p.rhs)
            for i in range(n - 1):
                for j in range(i + 2, n + 1):
                    if not (len(g.rules[a]) == 1 and (i, j) == (0, n)):
                        spans.setdefault(p.rhs[i:j], None)
    first, last = _plain_first_last(g)
    full = frozenset(g.terminals)

    def sig(a):
        if conn.successors is None:
            return None
        pre = [conn.con_prev(t, full) for t in first[a]]
        nxt = [conn.con_next(t, full) for t in last[a]]
        return frozenset.intersection(full, *pre), frozenset.intersection(full, *nxt)

    def unit_reach(x, y):
        seen, stack = {x}, [x]
        while stack:
            for p in g.rules[stack.pop()]:
                s = p.rhs[0]
                if len(p.rhs) == 1 and s in g.rules and s not in seen:
                    seen.add(s)
                    stack.append(s)
        return y in seen

    merge = tuple((a, b) for i, a in enumerate(nts) for b in nts[i + 1:]
                  if sig(a) == sig(b) and not unit_reach(a, b) and not unit_reach(b, a))
    return merge, split, tuple(spans), insert


@settings(max_examples=50, deadline=None)
@given(random_grammar(), st.sampled_from([0, 1, 2]), st.booleans())
def test_domains_equal_the_plain_definitions_in_order(g, which_conn, small_limits):
    """operators.domains (one pass over the rule sets, cached spans and signatures, Ω_chunk
    listed on first use) gives the plain definitions' domains in the same order, with and without
    connectivity; also the sampled-chunk and lazy-pair forms (limits set to zero) hold the same
    elements in order; nonempty(op) answers without listing Ω_chunk."""
    import pgm.inference.operators as ops

    from pgm.connectivity import UNRESTRICTED

    conns = [UNRESTRICTED, Connectivity({"a": {"b", "c"}, "b": {"c", "a"}, "c": {"a", "b", "d"}, "d": {"a"}}),
             Connectivity({"a": {"a"}, "b": {"b", "a"}, "c": {"c", "d"}, "d": {"d"}})]
    conn = conns[which_conn]
    merge_, split_, chunk_, insert_ = _plain_domains(g, conn)
    with pytest.MonkeyPatch.context() as m:
        if small_limits:
            m.setattr(ops, "ENUMERATED_SPANS", 0)
            m.setattr(ops, "ENUMERATED_PAIRS", 0)
        d = domains(g, conn)
    # which operators apply is known before the (deferred) Ω_chunk is listed
    plain = {"merge": merge_, "split": split_, "chunk": chunk_, "insert": insert_}
    assert all(d.nonempty(op) == (len(plain[op]) > 0) for op in OPERATORS)
    assert (d.split, d.insert) == (split_, insert_)
    assert tuple(d.merge) == merge_ and len(d.merge) == len(merge_)
    if small_limits and isinstance(d.chunk, ops.SampledChunks):
        spans = [d.chunk.span(k) for k in range(d.chunk.total)]
        assert tuple(dict.fromkeys(spans)) == chunk_
    else:
        assert d.chunk == chunk_


@settings(max_examples=30, deadline=None)
@given(random_grammar(), st.sampled_from([0, 1]))
def test_the_proposal_space_domains_of_a_refitted_copy_are_its_own_domains(g, which_conn):
    """ProposalSpace.domains looks a grammar up by value, then computes its domains once per
    structure token (pgm.grammar.structure_token): a copy with other probabilities (what the
    scorer fits) gets the domains domains() computes for it, in the same order."""
    from pgm.connectivity import UNRESTRICTED

    conn = [UNRESTRICTED, Connectivity({"a": {"b", "c"}, "b": {"c", "a"}, "c": {"a", "b", "d"}, "d": {"a"}})][which_conn]
    space = ProposalSpace(connectivity=conn)
    first = space.domains(g)
    copy = g.with_probs([1.0 + (i % 3) for i in range(len(g.productions))], normalize=True)
    got = space.domains(copy)
    assert got is first and got == domains(copy, conn)


@settings(max_examples=40, deadline=None)
@given(random_grammar(), st.integers(0, 10 ** 6))
def test_chunk_and_insert_carry_the_first_last_sets_over(g, pick):
    """A chunk or insert move made from a grammar that carries its first / last sets (the
    incremental scorer's, ``_symbol_sets``) hands its grammar the parent's sets (the languages
    stay) plus the chunk's new nonterminal's: the sets of the move's grammar by closure."""
    import pgm.inference.operators as ops

    first, last = _plain_first_last(g)
    g.__dict__["_symbol_sets"] = {a: (frozenset(first[a]), frozenset(last[a])) for a in g.rules}
    d = domains(g)
    keys = [("chunk", s) for s in d.chunk] + [("insert", a) for a in d.insert]
    if not keys:
        return
    for key in (keys[pick % len(keys)], keys[-1]):
        new = ops._make_move(g, key).grammar
        assert "_symbol_sets" in new.__dict__
        assert ops.first_last_sets(new) == _plain_first_last(new)
