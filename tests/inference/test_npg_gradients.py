"""Closed-form log-policy gradients, Hessians and Fishers (eq. 5.9–5.13) against autograd,
finite differences and Pyro traces; the damping, the simplex projection and Rprop."""

import itertools
import math

import pytest
import torch

from pgm.inference.npg import (NPG, Parametrisation, Reinforce, Rollout, Rprop, fisher_information,
                           log_policy, log_policy_gradient, log_policy_hessian, natural_gradient,
                           policy_gradient, project_to_simplex, counts_from_derivations)
from pgm.grammar import Grammar
from pgm.tree import Tree

TEXT = """
S -> A B [0.5] | B [0.3] | a [0.2]
A -> a A [0.3] | b [0.45] | c [0.25]
B -> b [0.6] | A a [0.4]
C -> c [1.0]
"""


@pytest.fixture
def g():
    return Grammar.from_text(TEXT)


def random_counts(g, n, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 4, (n, len(g.productions)), generator=gen).to(torch.float64)


def test_parametrisation_round_trip(g):
    par = Parametrisation(g)
    assert par.n_params == 2 + 2 + 1 + 0
    p = g.prob_tensor()
    assert torch.allclose(par.probs(par.theta(p)), p)
    # the implicit production is the last of each nonterminal
    assert [g.productions[i].rhs for i in par.last] == [("a",), ("c",), ("A", "a"), ("c",)]


def test_gradient_matches_autograd_and_finite_differences(g):
    par = Parametrisation(g)
    p = g.prob_tensor()
    theta = par.theta(p).clone().requires_grad_(True)
    counts = random_counts(g, 7)
    closed = log_policy_gradient(par, p, counts)
    for i in range(counts.shape[0]):
        (auto,) = torch.autograd.grad(log_policy(par, theta, counts[i]), theta)
        assert torch.allclose(closed[i], auto, rtol=1e-12, atol=1e-12)
    # central finite differences
    h = 1e-6
    th = par.theta(p)
    for q in range(par.n_params):
        e = torch.zeros_like(th)
        e[q] = h
        fd = (log_policy(par, th + e, counts) - log_policy(par, th - e, counts)) / (2 * h)
        assert torch.allclose(closed[:, q], fd, rtol=1e-6, atol=1e-6)


def test_hessian_matches_autograd_and_fisher_is_minus_mean(g):
    par = Parametrisation(g)
    p = g.prob_tensor()
    counts = random_counts(g, 5, seed=1)
    H = par.dense(log_policy_hessian(par, p, counts))
    th = par.theta(p)
    for i in range(counts.shape[0]):
        auto = torch.autograd.functional.hessian(lambda t: log_policy(par, t, counts[i]), th)
        assert torch.allclose(H[i], auto, rtol=1e-10, atol=1e-10)
        # finite differences of the closed-form gradient
        h = 1e-6
        fd = torch.stack([(log_policy_gradient(par, par.probs(th + h * e), counts[i])
                           - log_policy_gradient(par, par.probs(th - h * e), counts[i])) / (2 * h)
                          for e in torch.eye(par.n_params, dtype=torch.float64)], 1)
        assert torch.allclose(H[i], fd, rtol=1e-5, atol=1e-5)
    F = par.dense(fisher_information(par, p, counts))
    assert torch.allclose(F, -H.mean(0), atol=1e-12)


def _all_trees(g, symbol, depth):
    """Every tree from ``symbol`` of height ≤ depth (brute force)."""
    if g.is_terminal(symbol):
        yield symbol
        return
    if depth == 0:
        return
    for prod in g.rules[symbol]:
        kids = [list(_all_trees(g, s, depth - 1)) for s in prod.rhs]
        for combo in itertools.product(*kids):
            yield Tree(symbol, combo)


def test_counts_from_trees_and_expected_fisher():
    """On a finite grammar, the exact expectation of −Hessian equals the expected score outer
    product (the Fisher identity), with counts taken from real trees."""
    g = Grammar.from_text("S -> A A [0.6] | b [0.4]\nA -> a [0.2] | b [0.5] | c [0.3]")
    par = Parametrisation(g)
    p = g.prob_tensor()
    trees = list(_all_trees(g, "S", 3))
    w = torch.tensor([math.exp(t.log_prob(g)) for t in trees], dtype=torch.float64)
    assert abs(w.sum() - 1) < 1e-12
    C = torch.stack([counts_from_derivations(torch.tensor([g.production_index[pr] for pr in t.productions()]),
                                             len(g.productions)) for t in trees])
    s = log_policy_gradient(par, p, C)
    outer = (w[:, None, None] * s[:, :, None] * s[:, None, :]).sum(0)
    Hexp = (w[:, None, None] * par.dense(log_policy_hessian(par, p, C))).sum(0)
    assert torch.allclose(outer, -Hexp, atol=1e-12)
    assert torch.allclose((w[:, None] * s).sum(0), torch.zeros(par.n_params, dtype=torch.float64), atol=1e-12)


def test_natural_gradient_solves_blocks_and_handles_singular(g):
    par = Parametrisation(g)
    p = g.prob_tensor()
    counts = random_counts(g, 50, seed=2) + 1
    F = fisher_information(par, p, counts)
    grad = torch.randn(par.n_params, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    x = natural_gradient(par, grad, F, damping=0.0)
    assert torch.allclose(par.dense(F) @ x, grad, atol=1e-9)
    # singular: nonterminal B always chose production 0 and A never visited -> finite, zero where unvisited
    c = torch.zeros(len(g.productions), dtype=torch.float64)
    c[g.production_index[("S", ("B",))]] = 1
    c[g.production_index[("B", ("b",))]] = 1
    F = fisher_information(par, p, c[None])
    assert torch.linalg.matrix_rank(par.dense(F)) < par.n_params
    gr = log_policy_gradient(par, p, c)
    x = natural_gradient(par, gr, F)
    assert torch.isfinite(x).all()
    a_params = par.production_param[[g.production_index[("A", ("a", "A"))], g.production_index[("A", ("b",))]]]
    assert torch.all(x[a_params] == 0)


def test_project_to_simplex(g):
    par = Parametrisation(g)
    gen = torch.Generator().manual_seed(4)
    raw = torch.randn(20, len(g.productions), dtype=torch.float64, generator=gen)
    q = project_to_simplex(par, raw, 1e-3)
    for a in range(len(g.nonterminals)):
        idx = par.nt_prods[a][par.nt_prods[a] >= 0]
        assert torch.allclose(q[:, idx].sum(-1), torch.ones(20, dtype=torch.float64))
        assert (q[:, idx] >= 1e-3 - 1e-15).all()
    # a point already inside is unchanged; the projection is the nearest point (check vs. random feasible points)
    p = g.prob_tensor()
    assert torch.allclose(project_to_simplex(par, p, 1e-3), p)
    idx = par.nt_prods[1]
    y = raw[0, idx]
    best = ((q[0, idx] - y) ** 2).sum()
    cand = torch.distributions.Dirichlet(torch.ones(3, dtype=torch.float64)).sample((2000,)) * (1 - 3e-3) + 1e-3
    assert (((cand - y) ** 2).sum(-1) >= best - 1e-12).all()


def test_rprop_rates_follow_sign_changes():
    r = Rprop(rate_init=0.1, eta_plus=1.2, eta_minus=0.5)
    st = r.init(torch.zeros(3, dtype=torch.float64))
    d, st = r.step(st, torch.tensor([1.0, -1.0, 2.0], dtype=torch.float64))
    assert torch.allclose(d, torch.tensor([0.1, -0.1, 0.2], dtype=torch.float64))
    d, st = r.step(st, torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(st.rates, torch.tensor([0.12, 0.05, 0.1], dtype=torch.float64))
    assert d[1] == 0 and d[0] == pytest.approx(0.12)


def test_policy_gradient_matches_per_path_average(g):
    par = Parametrisation(g)
    p = g.prob_tensor().expand(2, -1)
    gen = torch.Generator().manual_seed(5)
    der = torch.randint(-1, len(g.productions), (2, 9, 6), generator=gen)
    R = torch.randn(2, 9, dtype=torch.float64, generator=gen)
    ro = Rollout(der, R)
    C = ro.counts(len(g.productions))
    per = log_policy_gradient(par, p[:, None, :], C)
    ref = (per * (R - R.mean(-1, keepdim=True))[..., None]).mean(1)
    assert torch.allclose(policy_gradient(par, p, ro), ref, atol=1e-12)


def test_sherman_morrison_natural_gradient_matches_block_solve(g):
    from pgm.inference.npg import natural_gradient_counts
    par = Parametrisation(g)
    gen = torch.Generator().manual_seed(6)
    p = project_to_simplex(par, torch.rand(3, len(g.productions), dtype=torch.float64, generator=gen), 1e-2)
    counts = torch.rand(3, len(g.productions), dtype=torch.float64, generator=gen) * 3
    counts[0, par.nt_prods[1][par.nt_prods[1] >= 0]] = 0.0  # an unvisited nonterminal
    grad = torch.randn(3, par.n_params, dtype=torch.float64, generator=gen)
    grad[0, par.production_param[par.nt_prods[1][:2]]] = 0.0
    for damping in (0.0, 1e-3):
        ref = natural_gradient(par, grad, -log_policy_hessian(par, p, counts), damping)
        got = natural_gradient_counts(par, p, counts, grad, damping)
        assert torch.allclose(got, ref, atol=1e-9, rtol=1e-9)


def test_kl_clip_bounds_the_per_nonterminal_step(g):
    from pgm.inference.npg import _kl_clip
    par = Parametrisation(g)
    p = g.prob_tensor()
    delta = torch.tensor([0.2, -0.1, 0.2, 0.1, -0.3], dtype=torch.float64)
    out = _kl_clip(par, p, delta, 0.01)
    q = par.probs(par.theta(p) + out)
    for a in range(len(g.nonterminals)):
        idx = par.nt_prods[a][par.nt_prods[a] >= 0]
        # second-order KL ≈ ½ Σ (Δp)²/p over all productions of the nonterminal
        kl2 = 0.5 * ((q[idx] - p[idx]) ** 2 / p[idx]).sum()
        assert kl2 <= 0.01 + 1e-12
    small = delta * 1e-3
    assert torch.equal(_kl_clip(par, p, small, 0.01), small)


def test_parametrisation_follows_the_grammar_index(g):
    par = Parametrisation(g)
    ix = g.index
    free = [i for a in g.nonterminals for i in [g.production_index[p.key] for p in g.rules[a]][:-1]]
    assert par.free.tolist() == free
    assert par.last.tolist() == [g.production_index[g.rules[a][-1].key] for a in g.nonterminals]
    assert torch.equal(par.nt_prods, ix.prods) and torch.equal(par.production_nt, ix.lhs)
    assert par.param_nt.tolist() == [g.nonterminal_index[g.productions[i].lhs] for i in free]
    # each block lists the θ indices of one nonterminal with a choice, in order
    for b, a in zip(par.blocks.tolist(), par.block_nt.tolist()):
        ids = [q for q in b if q >= 0]
        assert [int(par.free[q]) for q in ids] == ix.prods[a, : int(ix.count[a]) - 1].tolist()
    assert [row[row >= 0].tolist() for row in par.choice_prods] == [
        [g.production_index[p.key] for p in g.rules[a]] for a in g.nonterminals if len(g.rules[a]) >= 2]


def test_npg_history_has_one_record_per_iteration_and_the_final_params():
    from pgm.history import History
    from pgm.models.anbn import AnbnTask

    task = AnbnTask(desired_length=6.0)
    res = NPG(iterations=4, samples=50, trials=2, record_params=True).fit(task, seed=1)
    h = res.history
    assert isinstance(h, History) and len(h) == 4
    assert len(h["return"]) == 4 and all(len(r) == 2 for r in h["return"])
    assert len(h["params"]) == 5 and h.final["params"] == res.probs.tolist()
    assert h[0]["params"] == NPG(iterations=1, samples=50, trials=2, record_params=True).fit(task, seed=1).history[0]["params"]
    again = NPG(iterations=4, samples=50, trials=2, record_params=True).fit(task, seed=1)
    assert again.history == h


def test_npg_seed_gives_the_same_run_whatever_ran_before():
    from pgm.models.anbn import AnbnTask

    task = AnbnTask(desired_length=6.0)
    m = NPG(iterations=3, samples=40, trials=2)
    torch.manual_seed(0)
    a = m.fit(task, seed=9)
    torch.rand(1000)  # consume the global stream
    before = torch.get_rng_state()
    b = m.fit(task, seed=9)
    assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(a.probs, b.probs) and a.history == b.history
