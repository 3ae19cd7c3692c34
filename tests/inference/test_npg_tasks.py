"""NPG and REINFORCE on the chapter 5 tasks (reduced protocols), against the exact references;
autograd through the Pyro trace of the grammar program agrees with the closed forms."""

import pytest
import torch

from pgm.inference.npg import (NPG, Parametrisation, Reinforce, Rprop, curriculum, log_policy_gradient,
                           log_policy_hessian)
from pgm.models import anbn


def test_pyro_trace_gradient_and_hessian_match_closed_form():
    from pgm.models.program import tree_log_prob
    from pgm.compiled import sample

    g = anbn.anbn_grammar().with_probs([1.0, 0.3, 0.1, 0.2, 0.4])
    par = Parametrisation(g)
    batch = sample(g, 6, generator=torch.Generator().manual_seed(0))
    theta0 = par.theta(g.prob_tensor())
    for i in range(6):
        tree = batch.tree(i)
        f = lambda th: tree_log_prob(g, tree, probs=par.probs(th))
        th = theta0.clone().requires_grad_(True)
        (auto,) = torch.autograd.grad(f(th), th)
        closed = log_policy_gradient(par, g.prob_tensor(), batch.counts[i])
        assert torch.allclose(auto, closed, atol=1e-10)
        H = torch.autograd.functional.hessian(f, theta0)
        assert torch.allclose(H, par.dense(log_policy_hessian(par, g.prob_tensor(), batch.counts[i])), atol=1e-9)
        assert float(f(theta0)) == pytest.approx(float(batch.log_prob[i]), abs=1e-10)


def test_npg_anbn_reaches_the_exact_optimum():
    task = anbn.AnbnTask(desired_length=10.0)
    res = NPG(iterations=100, samples=500, trials=3, rprop=Rprop(rate_init=0.2, rate_max=1.0)).fit(task, seed=0)
    opt = anbn.optimum(10.0)
    for p in res.probs:
        assert anbn.expected_c(p) < 0.03                    # the c-productions vanish
        assert abs(anbn.expected_length(p) - opt.expected_length) < 1.0
        assert anbn.expected_reward(p) > opt.expected_reward - 0.01
    assert res.probs[:, 2:4].max() < 0.01
    # the learning curve improves
    h = torch.tensor(res.history["return"])
    assert h[-10:].mean() > h[:10].mean() + 0.1


def test_reinforce_improves_anbn():
    task = anbn.AnbnTask(desired_length=10.0)
    res = Reinforce(iterations=40, samples=300, trials=2, learning_rate=2e-3).fit(task, seed=1)
    start = anbn.expected_reward(task.grammar.prob_tensor())
    assert all(anbn.expected_reward(p) > start + 0.05 for p in res.probs)


def test_trials_are_independent_and_seeded():
    task = anbn.AnbnTask()
    m = NPG(iterations=3, samples=50, trials=2)
    a, b = m.fit(task, seed=3), m.fit(task, seed=3)
    assert torch.equal(a.probs, b.probs)
    assert not torch.equal(a.probs[0], a.probs[1])


@pytest.mark.slow
def test_tictactoe_npg_close_to_expectimax_with_near_zero_losses():
    from pgm.models.tictactoe import TicTacToeTask
    from pgm.models.tictactoe import evaluate_policy, expectimax

    task = TicTacToeTask()
    res = NPG(iterations=150, samples=100, trials=3, rprop=Rprop(rate_init=1.0, rate_max=2.0),
              min_prob=1e-4, max_kl=0.3).fit(task, seed=0)
    ex = expectimax().expected_return
    start = evaluate_policy(task.policy_fn(task.grammar.prob_tensor()))
    returns = []
    for p in res.probs:
        e = evaluate_policy(task.policy_fn(p))  # raises if an occupied field has mass
        assert e.loss < 0.03 < start.loss
        returns.append(e.expected_return)
    # most of the gap between the uniform policy and expectimax is closed, on average
    assert sum(returns) / len(returns) > start.expected_return + 0.75 * (ex - start.expected_return)


@pytest.mark.slow
def test_cleaning_curriculum_learns_collision_free_minimum_plans():
    from pgm.models.cleaning import CleaningTask, greedy_plan, tables
    from pgm.models.cleaning import check_plan, min_steps

    # The sub-grammar of the boards with at most 4 markers: cleaning never adds a marker, so
    # these stages visit exactly the same nonterminals as with the full grammar.
    cmap = torch.rand(9, 9, generator=torch.Generator().manual_seed(8)) < 0.6
    tasks = [CleaningTask(cmap, markers=m, collision_penalty=5.0, max_markers=4) for m in range(2, 5)]
    stages = curriculum(NPG(iterations=15, samples=4, rprop=Rprop(rate_init=0.5, rate_max=1.0)), tasks, seed=0)
    p = stages[-1].probs[0]
    boards = tables(4).boards
    assert {9 - b.count(".") for b in boards} == {1, 2, 3, 4}
    n_free = n_min = 0
    for b in boards:
        ns, nc = check_plan(b, greedy_plan(p, b, max_markers=4), cmap)  # the learned greedy plan, no mask
        n_free += nc == 0
        n_min += nc == 0 and ns == min_steps(b, cmap)
        ns, nc = check_plan(b, greedy_plan(p, b, cmap, max_markers=4), cmap)  # with the collision-map mask
        assert nc == 0
    assert n_free >= 0.995 * len(boards)
    assert n_min >= 0.97 * len(boards)


def test_benchmark_script_quick_smoke():
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "npg.py"), "--quick", "--json"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    obj = json.loads(out)
    assert obj["benchmark"] == "npg" and len(obj["cases"]) == 3
    assert all(c["ours"]["value"] > 0 and c["ratio"] > 0 for c in obj["cases"])


def test_learner_follows_the_registry_settings():
    from pgm.errors import ConfigError
    from pgm.inference.tasks import learner
    from pgm.sim import tasks

    st = tasks.get("tictactoe", "rl").settings
    m = learner("npg", st, iterations=3, samples=7, trials=2)
    assert isinstance(m, NPG) and (m.iterations, m.samples, m.trials) == (3, 7, 2)
    assert m.rprop == Rprop(rate_init=st["npg"]["rate_init"], rate_max=st["npg"]["rate_max"])
    assert (m.min_prob, m.max_kl) == (st["npg"]["min_prob"], st["npg"]["max_kl"])
    r = learner("reinforce", tasks.get("anbn", "rl").settings, iterations=2, samples=5, trials=1, record_params=True)
    assert isinstance(r, Reinforce) and r.learning_rate == tasks.get("anbn", "rl").settings["reinforce"]["learning_rate"]
    with pytest.raises(ConfigError, match="unknown method"):
        learner("sgd", st, iterations=1, samples=1, trials=1)


def test_learn_reports_the_anbn_optimum_and_the_same_run_as_npg_fit():
    from pgm.inference.tasks import learn
    from pgm.sim import tasks

    task = tasks.load("anbn", "rl", desired_length=6.0)
    out, extra = learn(task, iterations=4, samples=60, trials=2, seed=3)
    ref = NPG(iterations=4, samples=60, trials=2, record_params=True,
              rprop=Rprop(rate_init=0.2, rate_max=1.0)).fit(task.stages[0], seed=3)
    assert out["history"]["return"] == ref.history["return"]
    assert [p for _, _, p in out["parameters"]] == pytest.approx(ref.probs.mean(0).tolist(), abs=0)
    opt = anbn.optimum(6.0)
    assert out["reference"]["expected_reward"] == opt.expected_reward
    assert out["learned"]["expected_reward"] <= opt.expected_reward + 1e-12  # the optimum bounds every policy
    assert extra["params"].shape == (5, 2, len(task.stages[0].grammar.productions))  # the start and 4 steps


def test_cleaning_stage_sizes_are_checked():
    """A cleaning stage needs 2 <= markers <= max_markers <= 9 (its boards exist in its
    sub-grammar); anything else is a DataError naming both numbers, before any grammar is built."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from pgm.errors import DataError
    from pgm.models.cleaning import CleaningTask

    cmap = torch.zeros(9, 9, dtype=torch.bool)

    @settings(max_examples=60, deadline=None)
    @given(st.integers(-3, 12), st.integers(-3, 12))
    def check(markers, max_markers):
        if 2 <= markers <= max_markers <= 9:
            assert CleaningTask(cmap, markers=markers, max_markers=max_markers).markers == markers
        else:
            with pytest.raises(DataError, match=f"markers={markers}, max_markers={max_markers}"):
                CleaningTask(cmap, markers=markers, max_markers=max_markers)

    check()
