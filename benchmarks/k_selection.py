"""Segmentation study: the E-step temperature and the library size K (writes docs/segmentation-study.md).

Two measurements, each ProbS with its defaults except the named option:

1. **Extra candidates.**  The letters task (27 words) with 10 extra candidate transitions per
   word drawn uniformly at random among the interior samples (seeded): the candidate-based
   temperature (``temperature="auto"``, twice the mean spacing of the candidates) falls with
   every false candidate, the signal-based one (``"signal"``, twice the mean stroke length of
   the speed profile) does not.  Reported: κ, K, boundary F1, ARI; the figure
   docs/img/seg-extra-candidates.png shows two words' cuts under each.
2. **Library size on real handwriting.**  LASA words (3 shapes, 12 words of 3 letters, word
   composition seeds 0–4): K, ARI and F1 under both temperatures, and the leave-one-out
   log-likelihood (both scores, §3.4.1) of ProbS against the EM-GMM baseline.

    python benchmarks/k_selection.py [--quick] [--out docs/segmentation-study.md]
    python benchmarks/k_selection.py --json [--quick]     # rows as JSON (run_all), no page
"""

import json
import sys

from _common import ROOT

PAGE = ROOT / "docs" / "segmentation-study.md"
FIGURE = ROOT / "docs" / "img" / "seg-extra-candidates.png"


def _graphs(task, candidates=None):
    from pgm.segments import SegmentGraph

    cands = task.candidates if candidates is None else candidates
    return [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(task.demos, cands)]


def _extra(task, n, seed):
    import torch

    g = torch.Generator().manual_seed(seed)
    out = []
    for x, c in zip(task.demos, task.candidates):
        T = x.shape[0]
        pool = torch.ones(T, dtype=torch.bool)
        pool[:2] = pool[T - 2:] = False
        pool[c] = False
        idx = torch.nonzero(pool).flatten()
        pick = idx[torch.randperm(idx.numel(), generator=g)[:n]]
        out.append(torch.sort(torch.cat([c, pick])).values)
    return out


def _fit(task, graphs, method="probs", **kw):
    import time

    import torch

    from pgm.inference.probs import ProbS, auto_temperature, signal_temperature
    from pgm.metrics import ground_truth_scores

    t0 = time.perf_counter()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        res = ProbS(method, translation_invariant=task.translation_invariant, **kw).fit(task.demos, graphs)
    sc = ground_truth_scores(res, task)
    temp = kw.get("temperature", "auto")
    kappa = auto_temperature(graphs) if temp == "auto" else signal_temperature(task.demos)
    return res, {"K": res.n_primitives, "F1": round(sc["boundary_f1"], 3), "ARI": round(sc["ari"], 3),
                 "kappa": round(kappa, 1), "seconds": round(time.perf_counter() - t0, 1)}


def extra_candidates(quick):
    import dataclasses

    from pgm.sim.letters import WORDS
    from pgm.sim.tasks import load_task

    task = load_task("letters", seed=0, words=WORDS[::3] if quick else WORDS)
    noisy = dataclasses.replace(task, candidates=_extra(task, 10, seed=1))
    rows, results = [], {}
    for label, t, temp in (("letters", task, "auto"), ("letters + 10 random candidates", noisy, "auto"),
                           ("letters + 10 random candidates", noisy, "signal")):
        res, row = _fit(t, _graphs(t), temperature=temp)
        rows.append({"data": label, "temperature": temp, **row})
        results[(label, temp)] = (t, res)
    _figure(results)
    return rows


def _figure(results):
    from matplotlib.figure import Figure

    from pgm.plots import save_figure

    fig = Figure(figsize=(4 * len(results), 6))
    axes = fig.subplots(2, len(results), squeeze=False)
    for j, ((label, temp), (t, res)) in enumerate(results.items()):
        for i in range(2):
            ax = axes[i, j]
            x = t.demos[i]
            for s, e, k in res.segmentations[i]:
                ax.plot(x[s:e + 1, 0], x[s:e + 1, 1], color=f"C{k % 10}", lw=2)
            c = t.candidates[i]
            ax.plot(x[c, 0], x[c, 1], "kx", ms=4, label="candidates")
            cuts = [s for s, _, _ in res.segmentations[i][1:]]
            ax.plot(x[cuts, 0], x[cuts, 1], "ro", ms=6, mfc="none", label="cuts")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{label}\ntemperature={temp}: K={res.n_primitives}" if i == 0 else t.meta["words"][i],
                         fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, FIGURE, dpi=80)


def lasa_k(quick):
    from pgm.inference.probs import leave_one_out_log_likelihood
    from pgm.sim.tasks import load_task

    rows = []
    for seed in ([0, 1] if quick else range(5)):
        task = load_task("lasa", seed=seed, n_words=12)
        graphs = _graphs(task)
        base, brow = _fit(task, graphs, "em-gmm")
        for temp in ("auto", "signal"):
            res, row = _fit(task, graphs, temperature=temp)
            loo = {}
            for score in ("segments", "evidence"):
                ours, theirs = (leave_one_out_log_likelihood(task.demos, graphs, r.segmentations,
                                                             translation_invariant=True, score=score)
                                for r in (res, base))
                loo[f"LOO {score}: ProbS − EM-GMM"] = round(ours - theirs, 1)
            rows.append({"seed": seed, "temperature": temp, **row, "EM-GMM K": brow["K"], **loo})
    return rows


def _table(rows):
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def main():
    quick = "--quick" in sys.argv
    out = PAGE
    if "--out" in sys.argv:
        from pathlib import Path

        out = Path(sys.argv[sys.argv.index("--out") + 1])
    import torch

    torch.set_num_threads(1)
    extra = extra_candidates(quick)
    lasa = lasa_k(quick)
    if "--json" in sys.argv:  # run_all's format; the rows ride along, the page is written only with --out
        print(json.dumps({"benchmark": "k_selection", "unit": "scores", "cases": [],
                          "extra_candidates": extra, "lasa": lasa}))
        if "--out" not in sys.argv:
            return
    from pgm.io import atomic_write_text

    text = (
        "# Segmentation study: temperature and library size\n\n"
        "*Generated by `python benchmarks/k_selection.py`" + (" --quick" if quick else "") + "; do not edit.  "
        "ProbS with its defaults except the named option; κ is the E-step temperature; F1 is the boundary F1 "
        "(±3 samples), ARI the adjusted Rand index of the per-sample labels.  What the options are: "
        "[segmentation](segmentation.md#temperature).*\n\n"
        "## Extra random candidates on the letters\n\n"
        "10 extra candidate transitions per word, uniformly at random (seed 1).\n\n"
        + _table(extra) + "\n\n![cuts of two words under each temperature](img/seg-extra-candidates.png)\n\n"
        "## Library size on LASA words (12 words, 3 shapes, composition seeds)\n\n"
        "The LOO columns are ProbS's leave-one-out log-likelihood minus the EM-GMM baseline's "
        "(positive: ProbS ahead).\n\n" + _table(lasa) + "\n")
    atomic_write_text(out, text)


if __name__ == "__main__":
    main()
