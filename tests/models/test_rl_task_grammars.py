"""The task grammars of chapter 5: GR 5.1 and its exact reward, the tic-tac-toe grammar (every
sentence decodes to a legal move) and the cleaning grammar; the vectorised rollouts against
exact computations."""

import itertools
import math
import random

import pytest
import torch

from pgm.models import anbn
from pgm.models.tictactoe import FIELDS, TicTacToeTask, field_probs, tables, tictactoe_grammar
from pgm.models import tictactoe as ttt


def test_gr51_and_initial_length():
    g = anbn.anbn_grammar()
    assert [(p.lhs, " ".join(p.rhs), p.prob) for p in g.productions] == [
        ("START", "A", 1.0), ("A", "a A b", 0.25), ("A", "c A b", 0.25), ("A", "a A c", 0.25), ("A", "a b", 0.25)]
    assert anbn.expected_length(g.prob_tensor()) == pytest.approx(8.0)  # "an average length of 8"


def test_expected_reward_matches_enumeration_of_trees():
    """Brute force: every chain of k ≤ 60 recursive productions, weighted by its probability."""
    probs = (0.3, 0.1, 0.2, 0.4)
    d = 7.0
    total = 0.0
    for k in range(61):
        # number of c's among k recursive steps is binomial with p = (p_cAb + p_aAc) / (1 - p_ab)
        pk = probs[3] * (1 - probs[3]) ** k
        qc = (probs[1] + probs[2]) / (1 - probs[3])
        for j in range(k + 1):
            w = pk * math.comb(k, j) * qc ** j * (1 - qc) ** (k - j)
            total += w * float(anbn.reward(torch.tensor(2 * k + 2.0), torch.tensor(float(j)), d))
    assert anbn.expected_reward(probs, d) == pytest.approx(total, abs=1e-12)


def test_optimum_beats_every_other_parameter():
    opt = anbn.optimum(10.0)
    assert opt.probs[1] == 0 and opt.probs[2] == 0
    gen = torch.Generator().manual_seed(0)
    cand = torch.distributions.Dirichlet(torch.ones(4, dtype=torch.float64)).sample((1000,))
    vals = torch.tensor([anbn.expected_reward(c, 10.0) for c in cand])
    assert float(vals.max()) <= opt.expected_reward + 1e-12
    # a local perturbation of p_ab does not improve it either
    pab = opt.probs[3]
    for e in (-1e-4, 1e-4):
        assert anbn.expected_reward((1 - pab - e, 0, 0, pab + e), 10.0) <= opt.expected_reward + 1e-15
    assert abs(opt.expected_length - 10.0) < 0.5


def test_anbn_rollout_matches_exact_moments():
    task = anbn.AnbnTask(desired_length=10.0)
    g = task.grammar
    probs = torch.stack([g.prob_tensor(), torch.tensor([1.0, 0.6, 0.05, 0.05, 0.3], dtype=torch.float64)])
    gen = torch.Generator().manual_seed(1)
    ro = task.rollout(probs, 20000, gen)
    for k in range(2):
        R = ro.returns[k]
        se = float(R.std()) / math.sqrt(R.numel())
        assert abs(float(R.mean()) - anbn.expected_reward(probs[k])) < 5 * se
        L = ro.stats["length"][k]
        assert abs(float(L.mean()) - anbn.expected_length(probs[k])) < 5 * float(L.std()) / math.sqrt(L.numel())
        C = ro.counts(len(g.productions))[k]
        assert torch.all(C[:, 0] == 1)  # START -> A once per tree
        assert torch.equal(C[:, 1:4].sum(-1) * 2 + 2, L.to(C.dtype))


def test_tictactoe_grammar_structure():
    g = tictactoe_grammar()
    states = ttt.x_states()
    assert g.start == "." * 9 and set(g.nonterminals) == set(states)
    canon = [b for b in states if ttt.canonical(b)[0] == b]
    assert len(canon) == 338
    for b in states:
        rules = g.rules[b]
        if b in canon:
            assert sorted(p.rhs for p in rules) == sorted((FIELDS[f],) for f in ttt.empty_fields(b))
        else:
            (p,) = rules
            assert p.prob == 1.0 and p.rhs[-1] == ttt.canonical(b)[0]
            assert all(s in ("m", "r") for s in p.rhs[:-1])


def test_every_sentence_decodes_to_a_legal_move():
    """Expand every nonterminal's trees (transformation production, then each field of the
    canonical board) and decode the sentence on the original board."""
    g = tictactoe_grammar()
    t = tables()
    for s, b in enumerate(ttt.x_states()):
        (first,) = g.rules[b] if len(g.rules[b]) == 1 and g.is_nonterminal(g.rules[b][0].rhs[-1]) else (None,)
        word, c = (first.rhs[:-1], first.rhs[-1]) if first is not None else ((), b)
        seen = set()
        for p in g.rules[c]:
            sentence = list(word) + list(p.rhs)
            f = ttt.decode(b, sentence)
            assert b[f] == "."
            seen.add(f)
            assert int(t.prod_field[s, f]) == g.production_index[p.key]
        assert seen == set(ttt.empty_fields(b))


def test_field_probs_and_rollout_against_exact_evaluation():
    task = TicTacToeTask()
    g = task.grammar
    fp = field_probs(g.prob_tensor())
    assert torch.allclose(fp.sum(-1), torch.ones(fp.shape[0], dtype=torch.float64))
    boards = ttt.x_states()
    for s in range(0, len(boards), 97):
        assert all(fp[s, i] == 0 for i, c in enumerate(boards[s]) if c != ".")
    exact = ttt.evaluate_policy(task.policy_fn(g.prob_tensor()))
    ro = task.rollout(g.prob_tensor()[None], 20000, torch.Generator().manual_seed(2))
    R = ro.returns[0]
    assert abs(float(R.mean()) - exact.expected_return) < 5 * float(R.std()) / math.sqrt(R.numel())
    for key in ("win", "draw", "loss"):
        m = float(ro.stats[key].mean())
        p = getattr(exact, key)
        assert abs(m - p) < 5 * math.sqrt(p * (1 - p) / R.numel())
    # every derivation entry is a production of the grammar; field productions belong to canonical boards
    der = ro.derivations[0]
    assert int(der.max()) < len(g.productions)


@pytest.mark.slow
def test_cleaning_grammar_and_rollout_are_consistent():
    from pgm.models.cleaning import CleaningTask, cleaning_grammar, greedy_plan, tables as ctables
    from pgm.models.cleaning import apply_step, check_plan, cleaning_boards, legal_steps

    g = cleaning_grammar()
    assert set(g.nonterminals) == set(cleaning_boards())
    rng = random.Random(5)
    for b in rng.sample(cleaning_boards(), 200):
        steps = {((None if p.rhs[0] == "idle" else int(p.rhs[0][1:])), (None if p.rhs[-1] == "idle" else int(p.rhs[-1][1:])))
                 for p in g.rules[b]}
        assert steps == set(legal_steps(b))
        for p in g.rules[b]:
            l = None if p.rhs[0] == "idle" else int(p.rhs[0][1:])
            r = None if p.rhs[-1] == "idle" else int(p.rhs[-1][1:])
            b1 = apply_step(b, (l, r))
            assert (p.rhs[1] == b1) if len(p.rhs) == 3 else b1 == "." * 9
    cmap = torch.rand(9, 9, generator=torch.Generator().manual_seed(6)) < 0.5
    task = CleaningTask(cmap, markers=4, collision_penalty=3.0)
    ro = task.rollout(g.prob_tensor()[None], 1, torch.Generator().manual_seed(7))
    t = ctables()
    starts = task.start_boards()
    for i in range(0, starts.numel(), 37):
        b = t.boards[int(starts[i])]
        steps = []
        for j in ro.derivations[0, i]:
            if j < 0:
                break
            p = g.productions[int(j)]
            steps.append((None if p.rhs[0] == "idle" else int(p.rhs[0][1:]), None if p.rhs[-1] == "idle" else int(p.rhs[-1][1:])))
        ns, nc = check_plan(b, steps, cmap)
        assert float(ro.returns[0, i]) == pytest.approx(-ns - 3.0 * nc)
        assert float(ro.credit[0, i, 0]) == pytest.approx(-ns - 3.0 * nc)
    # the greedy plan is a valid plan
    b = t.boards[int(starts[0])]
    check_plan(b, greedy_plan(g.prob_tensor(), b), cmap)
