"""Natural policy gradient benchmarks (thesis chapter 5).

Cases:

* ``anbn protocol``: the full §5.2.1 protocol, 50 trials × 100 iterations × 500 trees, all trials
  in one batch; baseline value = the 120 s budget, ratio = budget / time (> 1 meets it).
* ``tictactoe protocol``: 25 trials × 150 iterations × 100 games; baseline = the 60 s budget.
* ``one NPG iteration``: 500 a^n b^n trees, gradient and Fisher — compiled (vectorised sampling,
  closed forms from production counts) against Pyro-traced (``poutine.trace`` of the grammar
  program per tree, ``log_prob_sum`` with autograd for the score and an autograd Hessian per
  tree for the Fisher).

``--quick`` shrinks every size (smoke test).
"""

from __future__ import annotations

import time

from _common import case, emit, median_time, parse_args


def main():
    args = parse_args(__doc__.splitlines()[0])
    import torch

    from pgm.inference.npg import NPG, Parametrisation, Rprop, counts_from_derivations, fisher_information
    from pgm.models.anbn import AnbnTask
    from pgm.models.tictactoe import TicTacToeTask

    # many small tensor ops: intra-op threads only add synchronisation (measured: 1 thread is
    # several times faster than 2 on a 2-core machine), so one thread, leaving the other core free
    torch.set_num_threads(1)
    q = args.quick
    cases = []

    # --- full a^n b^n protocol
    K, I, M = (5, 5, 100) if q else (50, 100, 500)
    m = NPG(iterations=I, samples=M, trials=K, rprop=Rprop(rate_init=0.2, rate_max=1.0))
    t0 = time.perf_counter()
    m.fit(AnbnTask(), seed=0)
    t_anbn = time.perf_counter() - t0
    cases.append(case(f"anbn protocol {K}x{I}x{M}", "budget", 120.0, "npg", t_anbn, trials=K, iterations=I, samples=M))

    # --- tic-tac-toe protocol
    task = TicTacToeTask()
    task.grammar  # build the grammar and tables outside the timing
    from pgm.models.tictactoe import tables
    tables()
    K, I, M = (2, 5, 50) if q else (25, 150, 100)
    m = NPG(iterations=I, samples=M, trials=K, rprop=Rprop(rate_init=1.0, rate_max=2.0), min_prob=1e-4, max_kl=0.3)
    t0 = time.perf_counter()
    m.fit(task, seed=0)
    t_ttt = time.perf_counter() - t0
    cases.append(case(f"tictactoe protocol {K}x{I}x{M}", "budget", 60.0, "npg", t_ttt, trials=K, iterations=I, samples=M))

    # --- one iteration: compiled vs Pyro-traced
    import pyro.poutine as poutine

    from pgm.models.program import grammar_program, trace_to_tree

    n = 50 if q else 500
    atask = AnbnTask()
    g = atask.grammar
    par = Parametrisation(g)
    probs = g.prob_tensor()
    npg = NPG(iterations=1, samples=n, trials=1)
    gen = torch.Generator().manual_seed(0)

    def compiled():
        ro = atask.rollout(probs[None], n, gen)
        return npg.direction(par, probs[None], ro)

    def traced():
        theta = par.theta(probs).clone().requires_grad_(True)
        grads, hess, returns = [], [], []
        from pgm.models.anbn import reward
        for _ in range(n):
            program = grammar_program(g, probs=par.probs(theta), max_depth=400)
            tr = poutine.trace(program).get_trace()
            tree = trace_to_tree(tr)
            (gr,) = torch.autograd.grad(tr.log_prob_sum(), theta)
            data = {name: site["value"] for name, site in tr.nodes.items() if site["type"] == "sample"}
            f = lambda th: poutine.trace(poutine.condition(grammar_program(g, probs=par.probs(th), max_depth=400), data=data)).get_trace().log_prob_sum()
            hess.append(torch.autograd.functional.hessian(f, theta.detach()))
            leaves = tree.leaves()
            returns.append(float(reward(torch.tensor(len(leaves)), torch.tensor(leaves.count("c")))))
            grads.append(gr)
        G = torch.stack(grads)
        R = torch.tensor(returns, dtype=torch.float64)
        grad = (G * (R - R.mean())[:, None]).mean(0)
        F = -torch.stack(hess).mean(0)
        return torch.linalg.solve(F + 1e-8 * torch.eye(F.shape[0], dtype=F.dtype), grad)

    t_c = median_time(compiled, repeats=3)
    t_p = median_time(traced, repeats=1, warmup=0)
    cases.append(case(f"one NPG iteration, {n} anbn trees", "pyro-traced", t_p, "compiled", t_c))

    # The ceiling: an iteration draws one categorical per tree node (GR 5.1: ~5 nodes per tree),
    # so it cannot beat those draws on one core; the sampler itself (level by level, with
    # per-sample probabilities and log-probabilities) is the next bound.
    from pgm.compiled import sample

    per = probs[None].expand(n, -1)
    batch = sample(g, n, probs=per, generator=gen, max_depth=400, on_limit="truncate")
    nodes = float(batch.counts.sum(1).double().mean())
    cum = torch.tensor([0.25, 0.5, 0.75, 1.0], dtype=torch.float64)
    m_draws = max(1, int(n * nodes))
    t_draws = median_time(lambda: torch.searchsorted(cum, torch.rand(m_draws, dtype=torch.float64, generator=gen)),
                          repeats=5)
    t_sample = median_time(lambda: sample(g, n, probs=per, generator=gen, max_depth=400, on_limit="truncate").log_prob,
                           repeats=3)
    emit("npg", "seconds", cases, args, threads=torch.get_num_threads(),
         ceiling={"draws_s": t_draws, "sampling_with_log_probs_s": t_sample, "iteration_s": t_c,
                  "pyro_over_draws": t_p / t_draws, "sampling_share_of_iteration": t_sample / t_c},
         reasoning=("one iteration samples its trees (one categorical draw per node; level-by-level "
                    "sampling pays ~40 tensor operations per depth, which dominates at 500 trees) and then "
                    "forms the gradient and Fisher from production counts (a few passes over (n, P))"))


if __name__ == "__main__":
    main()
