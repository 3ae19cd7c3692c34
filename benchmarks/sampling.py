"""Sampling parse trees: the compiled batched sampler against the Pyro program, traced once per
tree (the definition), on GR 5.1.  Both sides run in this process; rates are medians.

    python benchmarks/sampling.py --json

Cases (unit: trees per second, higher is better; ratio = compiled / Pyro):

* GR 5.1, one probability vector for the whole batch (production counts, lengths and
  log-probabilities of every tree; the level-by-level sampler keeps the trees as levels);
* the same with the padded derivation and sentence matrices laid out as well (what a consumer
  of ``batch.derivations`` / ``batch.sentences`` pays);
* GR 5.1 with per-sample probabilities, 50 trials x 500 trees in one batch (the NPG set-up of
  §5.2.1), against Pyro traces whose program gets the trial's probabilities;
* scoring given trees: ``log_prob_counts`` on production counts against conditioning the Pyro
  program on each tree (``tree_log_prob``).

Before timing, both samplers' mean sentence lengths are checked against the exact value 8.
Each case also reports rates per CPU second (``cpu``), which do not count time spent waiting
for a core on a shared machine; the compiled side (milliseconds a call) is repeated five times
as often as the Pyro side.  ``ceiling`` holds the draw rates the figures are read against: a
plain batched categorical draw as tensors, and the per-node keyed draw of the compiled sampler
alone (hash and guide-table lookup), over the mean number of nodes per tree.
"""

from __future__ import annotations

import math

from _common import case, emit, median_cpu_time, median_time, parse_args

GR51 = """
START -> A (1.00)
A -> a A b (0.25) | c A b (0.25) | a A c (0.25) | a b (0.25)
"""


def main():
    args = parse_args(__doc__)
    import pyro
    import torch
    from pyro import poutine

    from pgm.models.program import grammar_program, tree_log_prob
    from pgm.compiled import _NG, _nmix, log_prob_counts, sample   # _nmix: the sampler's own node hash
    from pgm.grammar import Grammar

    # One intra-op thread for both sides: the compiled sampler uses one by default, and Pyro's
    # per-site operations are far too small to gain from more (extra threads only spin).
    torch.set_num_threads(1)
    g = Grammar.from_text(GR51)
    n_pyro = 100 if args.quick else 400
    trials, per_trial = (10, 100) if args.quick else (50, 500)
    n = trials * per_trial
    repeats = 1 if args.quick else 3
    gen = torch.Generator().manual_seed(0)
    pyro.set_rng_seed(0)
    program = grammar_program(g)

    # Sanity: both samplers produce GR 5.1's mean sentence length 8 (sd of a length: sqrt(48)).
    lengths = sample(g, n, generator=gen).lengths.double()
    pyro_len = [len(poutine.trace(program).get_trace().nodes["_RETURN"]["value"].leaves()) for _ in range(n_pyro)]
    for mean, m in ((lengths.mean().item(), n), (sum(pyro_len) / n_pyro, n_pyro)):
        assert abs(mean - 8.0) < 5 * math.sqrt(48 / m), f"mean length {mean} is not 8"

    def pyro_run(programs):
        def run():
            for i in range(n_pyro):
                poutine.trace(programs[i % len(programs)]).get_trace()
        return run

    def rates(fn, count, reps=repeats):
        """(trees per wall second, trees per CPU second)."""
        return count / median_time(fn, repeats=reps), count / median_cpu_time(fn, repeats=reps)

    # A compiled call takes milliseconds: more repeats of it, so that its median is not one
    # interrupted call on a shared machine.
    fast = 5 * repeats

    def cpu_case(name, base_name, base, ours_name, ours):
        return case(name, base_name, base[0], ours_name, ours[0], higher_is_better=True,
                    cpu={"baseline": base[1], "ours": ours[1], "ratio": ours[1] / base[1]})

    cases = []
    base = rates(pyro_run([program]), n_pyro)
    ours = rates(lambda: sample(g, n, generator=gen), n, fast)
    cases.append(cpu_case(f"GR 5.1, {n} trees in one batch", "pyro_trace", base, "compiled", ours))

    def with_layout():
        b = sample(g, n, generator=gen)
        return b.derivations, b.sentences

    ours_lay = rates(with_layout, n, fast)
    cases.append(cpu_case(f"GR 5.1, {n} trees with padded derivations and sentences", "pyro_trace", base,
                          "compiled_layout", ours_lay))

    # Per-sample probabilities: 50 trials with different parameters (as NPG trials drift apart).
    # Near GR 5.1's own (0.25 each), so that the trees, and hence the work, are comparable.
    theta = torch.distributions.Dirichlet(torch.full((4,), 400.0, dtype=torch.float64)).sample((trials,))
    trial_probs = torch.cat([torch.ones(trials, 1, dtype=torch.float64), theta], 1)  # START -> A, then A's 4
    probs = trial_probs.repeat_interleave(per_trial, 0)
    programs = [grammar_program(g, probs=trial_probs[t]) for t in range(trials)]
    base_ps = rates(pyro_run(programs), n_pyro)
    ours_ps = rates(lambda: sample(g, n, probs=probs, generator=gen), n, fast)
    cases.append(cpu_case(f"GR 5.1, per-sample probabilities ({trials} trials x {per_trial} trees)",
                          "pyro_trace", base_ps, "compiled_per_sample", ours_ps))

    # Scoring given trees.
    batch = sample(g, n, generator=gen)
    trees = [batch.tree(i) for i in range(n_pyro)]

    def pyro_score():
        for t in trees:
            tree_log_prob(g, t)

    base_sc = rates(pyro_score, n_pyro)
    ours_sc = rates(lambda: log_prob_counts(g, batch.counts), n, fast)
    cases.append(cpu_case("GR 5.1, scoring given trees", "pyro_condition", base_sc, "log_prob_counts", ours_sc))
    # The ceiling: a tree of GR 5.1 needs one categorical draw per nonterminal node, so no
    # sampler on one core beats (draws per second) / (nodes per tree).  Two draw rates, both at
    # the batch's size and in this process: a plain batched draw as tensors (n uniforms and an
    # inverse-CDF lookup in a 4-way cumulative table), and the keyed draw the compiled sampler
    # makes per node, alone (splitmix64 of n 64-bit keys, eight NumPy passes, then one lookup
    # in a 4,096-bucket guide table by the top 12 bits) -- what is left of a level once the
    # next level's layout (which nodes have a child, their keys, rows and trees) is taken away.
    import numpy as np

    nodes = float(batch.counts.sum(1).double().mean())
    cum = torch.tensor([0.25, 0.5, 0.75, 1.0], dtype=torch.float64)

    def draws():
        torch.searchsorted(cum, torch.rand(n, dtype=torch.float64, generator=gen))

    keys = np.arange(n, dtype=np.uint64) * _NG
    guide = np.repeat(np.arange(4), 1024)
    s52 = np.uint64(52)

    def keyed_draws():
        guide.take((_nmix(keys + _NG) >> s52).view(np.int64))

    draw_rate = n / median_time(draws, repeats=max(repeats, 5))
    keyed_rate = n / median_time(keyed_draws, repeats=max(repeats, 5))
    ceiling = keyed_rate / nodes
    emit("sampling", "trees/s", cases, args, torch_threads=torch.get_num_threads(),
         ceiling={"draws_per_s_one_core": draw_rate, "keyed_draws_per_s_one_core": keyed_rate,
                  "nodes_per_tree": nodes, "trees_per_s": ceiling,
                  "compiled_fraction_of_ceiling": ours[0] / ceiling,
                  "compiled_per_sample_fraction_of_ceiling": ours_ps[0] / ceiling},
         reasoning=("one categorical draw per nonterminal node (GR 5.1: ~5 per tree), so the draw rate on one "
                    "core over the nodes per tree bounds any sampler.  A draw keyed by its node (splitmix64, "
                    "eight passes over the keys, then one guide-table lookup by the top bits) costs about a "
                    "quarter of a nanosecond per node and pass as NumPy array operations, a few 10^8 keyed "
                    "draws per second on one core: the ceiling quoted (a compiled scalar loop would do about "
                    "one draw per nanosecond).  The compiled sampler adds, per "
                    "level, the layout of the next one (which nodes have a child, their keys, rows and trees: "
                    "about as many passes again) and ~20 fixed op costs per level (~35 levels for 25,000 "
                    "trees), then one bincount for the production counts and the log-probabilities, so it "
                    "reaches a fraction of that bound; laying out the padded (n, max length) matrices costs "
                    "several times the sampling"))


if __name__ == "__main__":
    main()
