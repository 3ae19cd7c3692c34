"""The grammar program (Pyro) against brute-force enumeration and against the compiled path."""

from __future__ import annotations

import math
from collections import Counter, defaultdict

import pyro
import pytest
import torch
from pyro import poutine
from scipy.stats import chi2_contingency

from pgm.models import grammar_program
from pgm.models.anbn import anbn_grammar
from pgm.models.program import (address, trace_to_tree, trace_truncated, tree_log_prob,
                            tree_to_trace_data)
from pgm.compiled import log_prob_counts, sample
from pgm.errors import DataError, RecursionLimitError
from pgm.grammar import Grammar, derivation_from_tree, enumerate_trees
from pgm.testing import assert_discrete_gof
from pgm.tree import Tree

FAILURE = 1e-3

GR_5_1 = anbn_grammar()
AMBIGUOUS = Grammar.from_text("S -> S S [0.3] | a [0.5] | b [0.2]")
MIXED = Grammar.from_text("""
    START -> x B y C z [0.5] | C [0.3] | B B w [0.2]
    B -> b [0.6] | u C v [0.4]
    C -> c [0.7] | c c [0.3]
""")


def pyro_trees(grammar, n, seed, **kw):
    pyro.set_rng_seed(seed)
    program = grammar_program(grammar, **kw)
    return [poutine.trace(program).get_trace() for _ in range(n)]


def exact_sentence_probs(grammar, budget, complete_if=lambda s: True):
    probs = defaultdict(float)
    for tree, lp in enumerate_trees(grammar, budget):
        probs[tree.leaves()] += math.exp(lp)
    return {s: p for s, p in probs.items() if complete_if(s)}


def test_a_trace_is_a_parse_tree():
    (trace,) = pyro_trees(MIXED, 1, seed=3)
    tree = trace.nodes["_RETURN"]["value"]
    assert trace_to_tree(trace) == tree == trace_to_tree(trace, MIXED)
    sites = [name for name, s in trace.nodes.items() if s["type"] == "sample"]
    # One site per nonterminal node, named by label and path, in pre-order.
    assert sites == [address(node.label, path) for path, node in tree.subtrees()]
    assert sites[0] == "START@"
    assert trace.log_prob_sum().item() == pytest.approx(tree.log_prob(MIXED), abs=1e-12)


def test_addresses_follow_tree_paths():
    tree = Tree.from_string("(START x (B u (C c) v) y (C c c) z)")
    data = tree_to_trace_data(tree, MIXED)
    assert set(data) == {"START@", "B@1", "C@1.1", "C@3"}
    assert [int(data[k]) for k in ("START@", "B@1", "C@1.1", "C@3")] == [0, 1, 0, 1]


@pytest.mark.parametrize("grammar, budget", [(GR_5_1, 6), (AMBIGUOUS, 7), (MIXED, 6)])
def test_conditioning_scores_every_enumerated_tree(grammar, budget):
    program = grammar_program(grammar)
    for tree, lp in enumerate_trees(grammar, budget):
        data = tree_to_trace_data(tree, grammar)
        trace = poutine.trace(poutine.condition(program, data=data)).get_trace()
        assert trace_to_tree(trace) == tree
        assert trace.log_prob_sum().item() == pytest.approx(lp, abs=1e-12)
        assert tree_log_prob(grammar, tree).item() == pytest.approx(lp, abs=1e-12)


def test_pyro_and_compiled_give_the_same_log_prob_for_the_same_trees():
    batch = sample(MIXED, 200, generator=torch.Generator().manual_seed(4))
    for i in range(len(batch)):
        tree = batch.tree(i)
        assert tree_log_prob(MIXED, tree).item() == pytest.approx(batch.log_prob[i].item(), abs=1e-12)


@pytest.mark.parametrize("grammar, budget, complete_if", [
    (GR_5_1, 9, lambda s: True),
    (AMBIGUOUS, 11, lambda s: 2 * len(s) - 1 <= 11),
])
def test_pyro_program_matches_exact_probabilities_and_the_compiled_path(grammar, budget, complete_if):
    exact = exact_sentence_probs(grammar, budget, complete_if)
    n = 1000
    pyro_sents = [t.nodes["_RETURN"]["value"].leaves() for t in pyro_trees(grammar, n, seed=5)]
    assert_discrete_gof(pyro_sents, exact, FAILURE)
    batch = sample(grammar, 4 * n, generator=torch.Generator().manual_seed(6))
    comp_sents = batch.sentences_as_tuples()
    assert_discrete_gof(comp_sents, exact, FAILURE)
    # Two-sample chi-square (homogeneity) on sentences frequent enough, the rest lumped.
    frequent = [s for s, p in sorted(exact.items(), key=lambda kv: -kv[1]) if p * n >= 10]
    def binned(sents):
        c = Counter(s if s in frequent else "other" for s in sents)
        return [c.get(s, 0) for s in frequent + ["other"]]
    table = [binned(pyro_sents), binned(comp_sents)]
    assert chi2_contingency(table)[1] > FAILURE


def test_gradient_through_the_trace_is_the_score_function():
    probs = MIXED.prob_tensor().clone().requires_grad_(True)
    tree = Tree.from_string("(START x (B u (C c c) v) y (C c) z)")
    lp = tree_log_prob(MIXED, tree, probs=probs)
    (grad,) = torch.autograd.grad(lp, probs)
    # Categorical normalises each nonterminal's row, so d log π / d p_r = c_r / p_r - c_A / Σ_A p
    # with c_A the number of expansions of r's left side (Σ_A p = 1 here).
    counts = torch.zeros(len(MIXED.productions), dtype=torch.float64)
    for i in derivation_from_tree(MIXED, tree):
        counts[i] += 1
    lhs = MIXED.lhs_tensor()
    per_lhs = torch.zeros(len(MIXED.nonterminals), dtype=torch.float64).index_add_(0, lhs, counts)
    expected = counts / probs.detach() - per_lhs[lhs]
    assert torch.allclose(grad, expected, atol=1e-12)
    # And the same value as the compiled scorer.
    assert lp.item() == pytest.approx(log_prob_counts(probs.detach(), counts).item(), abs=1e-12)


SUPERCRITICAL = Grammar.from_text("S -> S S [0.6] | a [0.4]")


def test_depth_guard_raises_a_clear_error():
    program = grammar_program(SUPERCRITICAL, max_depth=10)
    pyro.set_rng_seed(0)
    with pytest.raises(RecursionLimitError, match="max_depth=10"):
        for _ in range(200):
            program()


def test_truncation_is_flagged_at_the_exact_rate_and_agrees_with_compiled():
    d = 4
    q = 0.0
    for _ in range(d):
        q = 0.4 + 0.6 * q * q
    traces = pyro_trees(SUPERCRITICAL, 800, seed=7, max_depth=d, on_limit="truncate")
    flags = [trace_truncated(t) for t in traces]
    assert_discrete_gof(flags, {True: 1 - q, False: q}, FAILURE)
    for t, flag in zip(traces, flags):
        tree = trace_to_tree(t)
        assert tree == t.nodes["_RETURN"]["value"]
        assert ("S" in tree.leaves()) == flag
        assert t.log_prob_sum().item() == pytest.approx(
            sum(math.log(SUPERCRITICAL.prob(lhs, rhs)) for lhs, rhs in tree.productions()), abs=1e-12)
    # The compiled path truncates the same partial trees at the same rates.
    batch = sample(SUPERCRITICAL, 3000, max_depth=d, on_limit="truncate", generator=torch.Generator().manual_seed(8))
    comp = Counter(str(batch.tree(i)) for i in range(len(batch)))
    pyro_c = Counter(str(t.nodes["_RETURN"]["value"]) for t in traces)
    keys = [k for k, c in pyro_c.items() if c >= 10]
    table = [[pyro_c[k] for k in keys] + [sum(pyro_c.values()) - sum(pyro_c[k] for k in keys)],
             [comp[k] for k in keys] + [sum(comp.values()) - sum(comp[k] for k in keys)]]
    assert chi2_contingency(table)[1] > FAILURE


def test_bad_trees_are_rejected():
    with pytest.raises(DataError, match="not in the grammar"):
        tree_to_trace_data(Tree.from_string("(START (A a a))"), GR_5_1)
    with pytest.raises(DataError, match="not a nonterminal"):
        tree_log_prob(GR_5_1, Tree.from_string("(X a b)"))
    with pytest.raises(DataError, match="shape"):
        grammar_program(GR_5_1, probs=torch.ones(3))
    with pytest.raises(DataError, match="on_limit"):
        grammar_program(GR_5_1, on_limit="skip")


def test_program_probs_are_the_shared_parameter_form():
    from pgm.grammar import production_probs

    P = len(GR_5_1.productions)
    given = [2.0] * P
    program = grammar_program(GR_5_1, probs=given)
    assert program.probs.dtype == torch.float64 and program.probs.tolist() == given  # Categorical normalises
    assert torch.equal(program.probs, production_probs(GR_5_1, given, normalize=False))
    assert torch.equal(grammar_program(GR_5_1).probs, GR_5_1.prob_tensor())
    bad = torch.ones(P)
    bad[0] = -1.0
    with pytest.raises(DataError, match="non-negative"):
        grammar_program(GR_5_1, probs=bad)
    # the program's rows are the index's production lists
    ix = GR_5_1.index
    for i, a in enumerate(GR_5_1.nonterminals):
        assert program._rule_idx[a].tolist() == ix.prods[i, : int(ix.count[i])].tolist()
