"""ProbS timings: the full algorithm on the letters task against the EM-GMM baseline, and the
batched M-step projections against a per-segment loop.

The full fit is ProbS with its defaults (``init="auto"``: EM runs from different starts raced
in lockstep, the best kept); ``runs`` reports each run's iterations, ``stopped_early`` the starts
the race stopped (inference/probs_race.py).

    python benchmarks/probs.py --json [--quick]
"""

from _common import case, emit, median_time, parse_args


def main():
    args = parse_args(__doc__.splitlines()[0])
    import torch

    from pgm.inference.probs import ProbS, project_graph_segments
    from pgm.promp import RBFBasis, project
    from pgm.segments import SegmentGraph
    from pgm.sim.letters import WORDS, make_task

    words = WORDS[:4] if args.quick else WORDS
    task = make_task(0, words=words)
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(task.demos, task.candidates)]
    repeats = 1  # a full fit takes minutes; one timed run per method
    cases = []

    # 1. full ProbS vs the EM-GMM baseline (same data, same defaults)
    results = {}

    def run(method):
        results[method] = ProbS(method, translation_invariant=True).fit(task.demos, graphs)

    t_em = median_time(lambda: run("em-gmm"), repeats=repeats, warmup=0)
    t_probs = median_time(lambda: run("probs"), repeats=repeats, warmup=0)
    best = results["probs"]
    cases.append(case(f"letters ({len(words)} words): full fit", "em-gmm baseline", t_em, "probs", t_probs,
                      probs_iterations=best.n_iter, probs_start=best.start,
                      runs={a["start"]: a["n_iter"] for a in best.alternatives},
                      stopped_early=[a["start"] for a in best.alternatives if a.get("pruned")],
                      n_segments=sum(g.n_segments for g in graphs)))

    # 2. batched projections of every segment (eq. 3.22) vs one ridge regression per segment
    basis = RBFBasis(15)
    i = max(range(len(graphs)), key=lambda j: graphs[j].n_segments)
    x, g = task.demos[i], graphs[i]

    def loop():
        return torch.stack([project([x[int(s):int(e) + 1]], basis, 1e-4)[0] for s, e in zip(g.starts, g.ends)])

    def batched():
        return project_graph_segments(x, g, basis, 1e-4)[0]

    assert torch.allclose(loop(), batched(), atol=1e-8)
    cases.append(case(f"projections of {g.n_segments} segments", "per-segment loop",
                      median_time(loop, repeats=3), "batched", median_time(batched, repeats=3)))
    emit("probs", "seconds", cases, args)


if __name__ == "__main__":
    main()
