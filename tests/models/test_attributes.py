"""Attribute grammars (thesis §2.2, §4.6): the core against brute-force enumeration and closed
forms, the samplers against the exact distribution, and the movement-primitive scheme on small
one-dimensional libraries."""

import collections
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st
from pyro import poutine
from scipy import stats

from pgm.errors import ConfigError, DataError, RecursionLimitError
from pgm.grammar import Grammar, enumerate_trees
from pgm.models.attributes import (
    JUMP_TOLERANCE, AttributeGrammar, Semantics, anbncn_grammar, builtin, depth_grammar, in_anbncn,
    movement_grammar, reachable,
)
from pgm.promp import Library, ProMP

F64 = torch.float64
ALPHA = 1e-3  # each chi-square test fails with probability 1e-3 when the sampler is right


def _chi2(counts: dict, probs: dict, n: int) -> float:
    keys = sorted(probs)
    assert set(counts) <= set(keys), f"sampled outside the support: {set(counts) - set(keys)}"
    obs = [counts.get(k, 0) for k in keys]
    exp = [n * probs[k] for k in keys]
    return stats.chisquare(obs, exp).pvalue


# ---------------------------------------------------------------- GR 2.2 -----------------

@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_gr22_enumeration_matches_the_closed_form(m):
    ag = depth_grammar()
    found = {t.sentence(): (p, t.synthesized["depth"]) for t, p in ag.derivations({"max_depth": m}, 30)}
    # a^k b^k for k <= m: k - 1 recursions (0.3 each) then a stop (0.7), except at k = m, where
    # max_depth has run out and the stop is the only producible alternative (probability 1)
    expected = {("a",) * k + ("b",) * k: (0.3 ** (k - 1) * (0.7 if k < m else 1.0), k) for k in range(1, m + 1)}
    assert set(found) == set(expected)
    for s, (p, depth) in expected.items():
        assert found[s][0] == pytest.approx(p, rel=1e-12) and found[s][1] == depth
    assert sum(p for p, _ in found.values()) == pytest.approx(1.0)
    # the plain CFG has longer sentences; the attribute grammar gives them probability 0
    assert ag.sentence_probability(("a",) * (m + 1) + ("b",) * (m + 1), {"max_depth": m}) == 0.0


def test_gr22_samplers_agree_with_enumeration():
    ag = depth_grammar()
    attrs = {"max_depth": 4}
    exact = {t.sentence(): p for t, p in ag.derivations(attrs, 30)}
    n = 10_000
    fast = collections.Counter(t.sentence() for t in ag.sample(n, attrs, torch.Generator().manual_seed(3)))
    assert _chi2(fast, exact, n) > ALPHA
    program = ag.program(attrs)
    n_pyro = 800
    traced = collections.Counter(poutine.trace(program).get_trace().nodes["_RETURN"]["value"].sentence()
                                 for _ in range(n_pyro))
    assert _chi2(traced, exact, n_pyro) > ALPHA


def test_pyro_trace_log_prob_is_the_restricted_pcfg_probability():
    ag = depth_grammar()
    attrs = {"max_depth": 3}
    exact = {t.sentence(): p for t, p in ag.derivations(attrs, 30)}
    program = ag.program(attrs)
    for _ in range(20):
        trace = poutine.trace(program).get_trace()
        tree = trace.nodes["_RETURN"]["value"]
        assert float(trace.log_prob_sum()) == pytest.approx(math.log(exact[tree.sentence()]), abs=1e-12)
        assert ag.log_prob(tree) == pytest.approx(math.log(exact[tree.sentence()]), abs=1e-12)
        # the sites are the grammar program's addresses; the root expansion is START@
        assert "START@" in trace.nodes and "A@0" in trace.nodes


# ---------------------------------------------------------------- a^n b^n c^n ------------

def test_anbncn_samples_are_all_in_the_language_and_every_n_up_to_5_appears():
    ag, attrs = builtin("anbncn")
    n = 10_000
    trees = ag.sample(n, attrs, torch.Generator().manual_seed(0))
    sentences = [t.sentence() for t in trees]
    assert all(in_anbncn(s) for s in sentences)
    lengths = collections.Counter(len(s) // 3 for s in sentences)
    assert all(lengths[k] > 0 for k in range(1, 6))
    # n is geometric(1/2): chi-square with the tail n >= 8 pooled
    probs = {k: 0.5 ** k for k in range(1, 8)}
    probs[8] = 0.5 ** 7
    pooled = {min(k, 8): 0 for k in lengths}
    for k, c in lengths.items():
        pooled[min(k, 8)] += c
    assert _chi2(pooled, probs, n) > ALPHA


def test_anbncn_sentence_probabilities_against_every_cfg_sentence():
    ag, attrs = builtin("anbncn")
    # every sentence of the underlying context-free grammar (a+ b+ c+) with at most 12 productions
    seen = set()
    for tree, _ in enumerate_trees(ag.grammar, 12):
        s = tree.leaves()
        if s in seen:
            continue
        seen.add(s)
        p = ag.sentence_probability(s, attrs)
        if in_anbncn(s):
            assert p == pytest.approx(0.5 ** (len(s) // 3), rel=1e-12)
        else:
            assert p == 0.0
    assert any(not in_anbncn(s) for s in seen) and any(in_anbncn(s) for s in seen)
    # every derivation the enumeration finds is in the language, with the closed-form probability
    for tree, p in ag.derivations(attrs, 15):
        assert in_anbncn(tree.sentence()) and p == pytest.approx(0.5 ** (len(tree.sentence()) // 3))
    assert ag.sentence_probability(("a", "b", "x"), attrs) == 0.0


# ---------------------------------------------------------------- retries and failures ---

def test_a_failing_synthesized_assert_moves_on_to_the_next_alternative():
    g = Grammar.from_text("START -> X [1.0]\nX -> a [0.7] | b [0.3]")
    ag = AttributeGrammar(g, {"X -> a": Semantics(finish=lambda x: None)})  # a later assert fails
    assert [" ".join(t.sentence()) for t, _ in ag.derivations({}, 5)] == ["b"]
    assert ag.derivations({}, 5)[0][1] == pytest.approx(1.0)
    program = ag.program({})
    retried = 0
    for _ in range(60):
        trace = poutine.trace(program).get_trace()
        assert trace.nodes["_RETURN"]["value"].sentence() == ("b",)
        retried += "X@0#1" in trace.nodes
    assert 0 < retried < 60  # the order of the alternatives is random, weighted 0.7 : 0.3
    trees = ag.sample(2000, {}, torch.Generator().manual_seed(5))
    attempts = collections.Counter(t.children[0].attempts for t in trees)
    assert set(attempts) == {1, 2}
    assert stats.binomtest(attempts[2], 2000, 0.7).pvalue > ALPHA


def test_unproducible_start_gives_none_and_the_depth_guard_raises():
    g = Grammar.from_text("START -> X [1.0]\nX -> a [0.5] | b [0.5]")
    ag = AttributeGrammar(g, {"X -> a": Semantics(condition=lambda x: False)}, accept=lambda s: False)
    assert ag.sample(3, {}) == [None, None, None]
    assert not ag.producible("START", {}) and ag.derivations({}, 5) == []
    loop = AttributeGrammar(Grammar.from_text("START -> A [1.0]\nA -> a [0.5] | a A [0.5]"),
                            {"A -> a": Semantics(condition=lambda a: False)}, max_depth=30)
    with pytest.raises(RecursionLimitError):
        loop.sample(1, {})
    # long right-hand sides nest deeper than the node depth: still a RecursionLimitError
    wide = AttributeGrammar(Grammar.from_text("START -> A [1.0]\nA -> a [0.5] | " + "a " * 12 + "A [0.5]"),
                            {"A -> a": Semantics(condition=lambda a: False)}, max_depth=140)
    with pytest.raises(RecursionLimitError):
        wide.sample(1, {})
    with pytest.raises(ConfigError, match="not a production"):
        AttributeGrammar(g, {"X -> c": Semantics()})


# ---------------------------------------------------------------- the movement scheme -----

def _lines(a, b, n=12, seed=0, noise=0.05):
    t = torch.linspace(0, 1, 30, dtype=F64)[:, None]
    g = torch.Generator().manual_seed(seed)
    r = lambda: noise * torch.randn(1, generator=g, dtype=F64)  # noqa: E731
    return [a + r() + (b - a + r()) * t for _ in range(n)]


@pytest.fixture(scope="module")
def lib():
    fits = {"up": (0.0, 1.0), "up2": (0.0, 1.0), "down": (1.0, 0.0), "high": (0.0, 2.0), "back": (2.0, 0.0)}
    names = tuple(fits)
    return Library(tuple(ProMP.fit(_lines(*fits[k], seed=i), n_basis=5) for i, k in enumerate(names)), names=names)


def test_reachable_is_two_standard_deviations_of_the_marginal(lib):
    p = lib["up"]
    mu = p.mean(2)[-1]
    sd = p.cov_at(torch.ones(1, dtype=F64))[0].diagonal().sqrt()
    assert reachable(p, mu + 1.99 * sd, 1.0)[0] and not reachable(p, mu + 2.01 * sd, 1.0)[0]
    ok, z, d = reachable(p, mu - 1.5 * sd, 1.0)
    assert ok and z == 1.0 and d == pytest.approx(1.5)
    ok, z, d = reachable(p, p.mean(101)[40])  # a point on the mean is closest at its own phase
    assert ok and z == pytest.approx(0.4) and d < 1e-6


def test_targets_choose_the_primitive_and_the_trajectory_is_continuous(lib):
    g = Grammar.from_text("START -> GO BACK [1.0]\nGO -> up [0.5] | high [0.5]\nBACK -> down [0.5] | back [0.5]")
    mg = movement_grammar(g, lib, {"up": "goal", "high": "goal"}, n_samples={"up": 20, "high": 25, "down": 30, "back": 35})
    for goal, first, second in (([1.02], "up", "down"), ([2.03], "high", "back")):
        for seed in range(4):
            prod = mg.produce({"goal": goal}, start=[0.01], generator=torch.Generator().manual_seed(seed))
            assert prod.producible and prod.message is None and prod.sequence == (first, second)
            n0 = 20 if first == "up" else 25
            n1 = 30 if second == "down" else 35
            assert prod.trajectory.shape == (n0 + n1 - 1, 1) and prod.boundaries.tolist() == [n0 - 1]
            assert float(prod.trajectory[0, 0]) == pytest.approx(0.01, abs=1e-6)
            assert float(prod.trajectory[n0 - 1, 0]) == pytest.approx(goal[0], abs=1e-6)
            assert prod.max_jump < JUMP_TOLERANCE
            assert prod.targets_used[0]["goal"]["phase"] == 1.0 and prod.targets_used[1] == {}
            assert prod.tree.to_tree().leaves() == prod.sequence


def test_parallel_alternatives_follow_the_probabilities(lib):
    g = Grammar.from_text("START -> GO down [1.0]\nGO -> up [0.3] | up2 [0.7]")
    mg = movement_grammar(g, lib, {"up": "goal", "up2": "goal"})
    n = 200
    firsts = collections.Counter(mg.produce({"goal": [1.0]}, start=[0.0], generator=torch.Generator().manual_seed(s)).sequence[0]
                                 for s in range(n))
    assert stats.binomtest(firsts["up"], n, 0.3).pvalue > ALPHA
    # when only one alternative reaches the goal, it is always the one used, whatever the order
    lib_far = Library((lib["up"], ProMP.fit(_lines(0.0, 1.6), n_basis=5)), names=("up", "up2"))
    mg2 = movement_grammar(Grammar.from_text("START -> GO [1.0]\nGO -> up [0.3] | up2 [0.7]"), lib_far,
                           {"up": "goal", "up2": "goal"})
    for goal, only in ((1.6, "up2"), (1.0, "up")):
        seqs = {mg2.produce({"goal": [goal]}, start=[0.0], generator=torch.Generator().manual_seed(s)).sequence
                for s in range(10)}
        assert seqs == {(only,)}


def test_a_later_failure_retries_the_other_alternative(lib):
    # both GO alternatives reach the goal, but only after 'up' can 'down' start: the order is
    # random, and whenever 'high' comes first, its failure further on falls back to 'up'
    g = Grammar.from_text("START -> GO down [1.0]\nGO -> up [0.5] | high [0.5]")
    mg = movement_grammar(g, lib, {"up": "goal@best", "high": "goal@best"})
    attempts = set()
    for s in range(12):
        prod = mg.produce({"goal": [0.5]}, start=[0.0], generator=torch.Generator().manual_seed(s))
        assert prod.producible and prod.sequence == ("up", "down")
        attempts.add(prod.tree.children[0].attempts)
    assert attempts == {1, 2}


def test_unproducible_targets_give_the_empty_sequence_and_name_the_target(lib):
    g = Grammar.from_text("START -> GO down [1.0]\nGO -> up [0.5] | high [0.5]")
    mg = movement_grammar(g, lib, {"up": "goal", "high": "goal"})
    prod = mg.produce({"goal": [7.0]}, start=[0.0])
    assert not prod.producible and prod.sequence == () and prod.tree is None
    assert prod.trajectory.shape == (0, 1) and "'goal'" in prod.message and "7.000" in prod.message
    prod = mg.produce({}, start=[0.0])
    assert not prod.producible and "goal" in prod.message
    prod = mg.produce({"goal": [1.0]}, start=[5.0])
    assert not prod.producible and "start" in prod.message


def test_several_points_per_key_and_viapoints(lib):
    g = Grammar.from_text("START -> up down [1.0]")
    mg = movement_grammar(g, lib, {"up": "goal", "down": "goal"}, n_samples=40)
    # the second point: half a standard deviation off the end of 'down' once it starts at 1.04
    down = lib["down"].condition(torch.zeros(1, dtype=F64), torch.tensor([1.04], dtype=F64))
    end = float(down.mean(2)[-1, 0]) + 0.5 * float(down.cov_at(torch.ones(1, dtype=F64))[0, 0, 0].sqrt())
    prod = mg.produce({"goal": [[1.04], [end]]}, start=[0.0])
    assert prod.producible
    assert float(prod.trajectory[39, 0]) == pytest.approx(1.04, abs=1e-6)
    assert float(prod.trajectory[-1, 0]) == pytest.approx(end, abs=1e-6)
    assert [u["goal"]["point"] for u in prod.targets_used] == [[1.04], [end]]
    mg = movement_grammar(g, lib, {}, n_samples=101)
    prod = mg.produce({}, start=[0.0], viapoints=[[0.52]])
    assert prod.producible and float((prod.trajectory[:101, 0] - 0.52).abs().min()) < 1e-6
    prod = mg.produce({}, start=[0.0], viapoints=[[9.0]])
    assert not prod.producible and "via-point" in prod.message


def test_bad_grammars_libraries_and_keywords(lib):
    g = Grammar.from_text("START -> up missing [1.0]")
    with pytest.raises(ConfigError, match="'missing' of the grammar is not in the library"):
        movement_grammar(g, lib)
    g = Grammar.from_text("START -> up down [1.0]")
    with pytest.raises(ConfigError, match="not a terminal"):
        movement_grammar(g, lib, {"START": "goal"})
    with pytest.raises(ConfigError, match="phase"):
        movement_grammar(g, lib, {"up": "goal@2"})
    with pytest.raises(ConfigError, match="unknown keyword 'gaol'"):
        movement_grammar(g, lib, {"up": "goal"}).produce({"gaol": [1.0]})


@settings(max_examples=40, deadline=None)
@given(st.lists(st.one_of(st.floats(-3, 3), st.just(float("nan")), st.just(float("inf"))), min_size=0, max_size=4))
def test_bad_targets_are_data_errors_naming_the_target(lib, values):
    mg = movement_grammar(Grammar.from_text("START -> up down [1.0]"), lib, {"up": "goal"})
    bad_size = len(values) != 1
    bad_value = any(not math.isfinite(v) for v in values)
    if not (bad_size or bad_value):
        assert mg.produce({"goal": values}, start=[0.0]).producible in (True, False)
        return
    with pytest.raises(DataError, match="target 'goal'"):
        mg.produce({"goal": values}, start=[0.0])
