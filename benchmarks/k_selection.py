"""Segmentation study: the E-step temperature, the library size K and the default start
(writes docs/segmentation-study.md).

Every row is ProbS with its defaults except the options it names; each part measures the
options that matter for one question:

* ``kappa`` — the temperature each rule gives on every task (``auto``, ``signal`` and the
  default ``max``, the larger), no fitting.
* ``dip`` — **why the dip test loses letter boundaries**: the letters from one start with and
  without the dip test at one temperature, the tempered objective of each run and the G-means
  split tests the dip test refused (``GMeansResult.split_tests``).
* ``variants`` — the pairs of *true* primitives that the variant merges would try to join
  (:func:`pgm.inference.gmeans.unimodal_pairs` on the true segmentations), no fitting.
* ``extra`` — **extra candidates.**  The letters task with 10 extra candidate transitions per
  word drawn uniformly at random among the interior samples (seeded): the candidate-based
  temperature (``temperature="auto"``, twice the mean spacing of the candidates) falls with
  every false candidate, the signal-based one (``"signal"``, twice the mean stroke length of
  the speed profile) does not.  Figure docs/img/seg-extra-candidates.png: two words' cuts.
* ``lasa`` — **library size on real handwriting.**  LASA words (3 shapes, 12 words of 3
  letters, word composition seeds): K, ARI, F1 and the leave-one-out log-likelihood (both
  scores, §3.4.1) against the EM-GMM baseline, under both temperatures and both G-means split
  tests (Hamerly & Elkan's normality test; ``dip_alpha``: also a multimodal projection), and
  with and without the per-primitive charge (``primitive_charge``; each row lists every run's
  objective / score).
* ``chair`` — **one default start.**  Chair assembly with the three automatic starts against
  the same plus the ``"rests"`` start, each chosen by the objective.
* ``table-tennis`` — **variants of one swing.**  The split tests on table tennis (thesis: 4
  primitives) with F1 at ±10 samples; the Cartesian figure docs/img/table-tennis-primitives.png.
* ``tictactoe`` — **genuinely different primitives.**  The pipeline's tic-tac-toe demos
  (sim.demos, its ProbS settings): the split test must not merge its 7 primitives.

    python benchmarks/k_selection.py [--quick] [--parts extra,lasa,...] [--seeds 0,1,2,3,4]
        [--rows-out ROWS.json] [--from-rows A.json B.json ...] [--out docs/segmentation-study.md]
    python benchmarks/k_selection.py --json [--quick]     # rows as JSON (run_all), no page

``--rows-out`` saves the rows after every fit (a long run can be cut short or split over
processes, e.g. one per part and seed); ``--from-rows`` writes the page from the rows of all
the files given, without fitting.
"""

import json
import sys

from _common import ROOT

PAGE = ROOT / "docs" / "segmentation-study.md"
FIGURE = ROOT / "docs" / "img" / "seg-extra-candidates.png"
TT_FIGURE = ROOT / "docs" / "img" / "table-tennis-primitives.png"
PARTS = ("kappa", "extra", "dip", "variants", "lasa", "lasa-words", "chair", "table-tennis", "tictactoe")
DIP = 0.05  # the dip test's level in the rows that use it
THREE_STARTS = ("prior", "annealed", "over-segmentation")
REST_STARTS = (*THREE_STARTS, "rests")
#: ProbS's defaults before this study, and the ones it chose (each row spells its options out)
OLD = {"temperature": "auto", "dip_alpha": None, "auto_starts": THREE_STARTS, "primitive_charge": "none"}
#: the default before the per-primitive charge, and the default now
PREVIOUS = {"temperature": "max", "dip_alpha": None, "auto_starts": REST_STARTS, "primitive_charge": "none"}
NEW = {**PREVIOUS, "primitive_charge": "bic"}


def _variants(*extra):
    """The option sets a part measures: the chosen defaults, the old ones (unless ``--variants new``)
    and ``extra``."""
    out = [NEW] + ([] if _arg("--variants") == "new" else [OLD, *extra])
    return out


def _graphs(task, candidates=None, transition_prob=0.2):
    from pgm.segments import SegmentGraph

    cands = task.candidates if candidates is None else candidates
    return [SegmentGraph(x.shape[0], c, transition_prob=transition_prob) for x, c in zip(task.demos, cands)]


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


def _options(kw):
    """The row's options in words (each spelled out, so a row does not change meaning when a
    default does; ProbS's defaults are marked with *)."""
    from pgm.inference.probs import ProbS

    default = ProbS()
    parts = []
    for key, value in kw.items():
        mark = "*" if getattr(default, key, None) == (tuple(value) if key == "auto_starts" else value) else ""
        parts.append(("starts " + "+".join(value) if key == "auto_starts" else f"{key}={value}") + mark)
    return ", ".join(parts) or "defaults"


def _fit(task, graphs, method="probs", **kw):
    import time

    import torch

    from pgm.inference.probs import ProbS
    from pgm.metrics import ground_truth_scores

    t0 = time.perf_counter()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        algo = ProbS(method, translation_invariant=task.translation_invariant, **kw)
        res = algo.fit(task.demos, graphs)
    sc = ground_truth_scores(res, task)
    kappa = next((h["temperature"] for h in reversed(list(res.history)) if "temperature" in h), None)  # the target κ
    row = {"options": _options(kw) if method == "probs" else method, "K": res.n_primitives,
           "F1": round(sc["boundary_f1"], 3), "ARI": round(sc.get("ari", float("nan")), 3),
           "kappa": None if kappa is None else round(kappa, 1), "start": res.start or method,
           "seconds": round(time.perf_counter() - t0, 1)}
    return res, row


class Rows:
    """Rows of the study by part, saved after every fit when ``path`` is given."""

    def __init__(self, path=None, rows=None):
        self.path, self.rows = path, rows or {p: [] for p in PARTS}

    def add(self, part, row):
        print(json.dumps({"part": part, **row}), file=sys.stderr, flush=True)
        self.rows.setdefault(part, []).append(row)
        if self.path:
            from pgm.io import atomic_write_text

            atomic_write_text(self.path, json.dumps(self.rows))


def extra_candidates(rows, quick, seeds):
    import dataclasses

    from pgm.sim.letters import WORDS
    from pgm.sim.tasks import load_task

    task = load_task("letters", seed=0, words=WORDS[::3] if quick else WORDS)
    noisy = dataclasses.replace(task, candidates=_extra(task, 10, seed=1))
    results = {}
    which = _arg("--extra-data", "plain,noisy").split(",")  # one of them per process, if wanted
    for label, t in [d for d, w in ((("letters", task), "plain"), (("letters + 10 random candidates", noisy), "noisy"))
                     if w in which]:
        for kw in _variants(dict(NEW, temperature="auto")) if label != "letters" else _variants():
            res, row = _fit(t, _graphs(t), **kw)
            rows.add("extra", {"data": label, "words": len(t.demos), **row})
            if label != "letters" and kw is NEW:
                results[(label, kw["temperature"])] = (t, res)
    if results:
        _figure(results)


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


def lasa_k(rows, quick, seeds):
    from pgm.inference.probs import leave_one_out_log_likelihood
    from pgm.sim.tasks import load_task

    variants = _variants(PREVIOUS, dict(NEW, temperature="auto"))
    for seed in seeds:
        task = load_task("lasa", seed=seed, n_words=12)
        graphs = _graphs(task)
        base, brow = _fit(task, graphs, "em-gmm")
        base_loo = {score: leave_one_out_log_likelihood(task.demos, graphs, base.segmentations,
                                                        translation_invariant=True, score=score)
                    for score in ("segments", "evidence")}
        for kw in variants[:2] if quick else variants:
            res, row = _fit(task, graphs, **kw)
            loo = {}
            for score in ("segments", "evidence"):
                ours = leave_one_out_log_likelihood(task.demos, graphs, res.segmentations,
                                                    translation_invariant=True, score=score)
                loo[f"LOO {score}: ProbS − EM-GMM"] = round(ours - base_loo[score], 1)
            runs = "; ".join(f"{a['start']}: {a['objective']:.1f}" + (f" / {a['score']:.1f}" if "score" in a else "")
                             + f", {a['n_primitives']}" for a in res.alternatives)
            rows.add("lasa", {"seed": seed, **row, "EM-GMM K": brow["K"], **loo, "objective": round(res.objective, 1),
                              "every run (start: objective / score, K)": runs})


def _distinct_runs(runs) -> str:
    """``start: objective / score, K`` entries joined by "; ", the first of each distinct
    ``objective / score, K`` only (merges of different pairs often end in the same run), with how
    many ended there."""
    seen = {}
    for entry in runs:
        start, _, tail = entry.rpartition(": ")
        seen.setdefault(tail, [start, 0])[1] += 1
    return "; ".join(f"{start}: {tail}" + (f" (×{n})" if n > 1 else "") for tail, (start, n) in seen.items())


def lasa_words(rows, quick, seeds):
    """All 27 LASA words (the comparison task of benchmarks/segmentation_compare.py): K, ARI, F1
    and ProbS minus EM-GMM in all four leave-one-out columns (thesis folds; corrected: replayed
    recordings left out, Ledoit-Wolf covariances), for the default and the held-out option."""
    from segmentation_compare import _loo, _task

    for seed in seeds:
        task = _task("lasa", seed, False)
        graphs = _graphs(task)
        base, brow = _fit(task, graphs, "em-gmm")
        base_loo = _loo(task, graphs, base.segmentations)
        for kw in [NEW] if quick or _arg("--variants") == "new" else [NEW, dict(NEW, held_out="replays")]:
            res, row = _fit(task, graphs, **kw)
            loo = _loo(task, graphs, res.segmentations)
            diff = {f"LOO {k.replace('loo_', '').replace('_held', ', corrected')}: ProbS − EM-GMM":
                    round(loo[k] - base_loo[k], 1) for k in loo}
            runs = _distinct_runs(f"{a['start']}: {a['objective']:.1f} / {a['score']:.1f}, {a['n_primitives']}"
                                  for a in res.alternatives if not a["pruned"])
            rows.add("lasa-words", {"seed": seed, **row, "EM-GMM K": brow["K"], **diff,
                                    "objective": round(res.objective, 1), "every run (start: objective / score, K)": runs})


def chair(rows, quick, seeds):
    from pgm.sim.tasks import load_task

    for seed in seeds:
        task = load_task("chair", seed=seed)
        graphs = _graphs(task)
        for kw in _variants(dict(NEW, auto_starts=THREE_STARTS)):
            _, row = _fit(task, graphs, **kw)
            rows.add("chair", {"seed": seed, **row})


def table_tennis(rows, quick, seeds):
    from pgm.sim.tasks import load_task

    for seed in seeds:
        task = load_task("table-tennis", seed=seed).with_candidates()
        graphs = _graphs(task)
        for kw in _variants(PREVIOUS):
            res, row = _fit(task, graphs, **kw)
            rows.add("table-tennis", {"seed": seed, **row})
            if seed == seeds[0] and kw is NEW:
                _tt_figure(task, res)


def dip_letters(rows, quick, seeds):
    """Why the dip test loses letter boundaries: the letters with the default temperature from the
    prior and the annealed start, with and without the dip test, each run's tempered objective
    (all at the same κ, so comparable) and the split tests G-means ran in its M-steps."""
    import pgm.inference.probs as probs_module
    from pgm.sim.letters import WORDS
    from pgm.sim.tasks import load_task

    task = load_task("letters", seed=0, words=WORDS[::3] if quick else WORDS)
    graphs = _graphs(task)
    original = probs_module.gmeans
    for start in _arg("--dip-starts", "annealed,prior").split(","):
        for dip in (None, DIP):
            tests = []

            def recording(*a, **k):
                result = original(*a, **k)
                tests.extend(result.split_tests)
                return result

            probs_module.gmeans = recording  # instrumentation only: the same G-means, its tests kept
            try:
                res, row = _fit(task, graphs, **dict(NEW, dip_alpha=dip), init=start)
            finally:
                probs_module.gmeans = original
            rejected = [t for t in tests if t["stat"] > t["crit"]]
            refused = [t for t in rejected if not t["split"]]
            row.update({"objective": round(res.objective, 1), "split tests": len(tests),
                        "non-Gaussian": len(rejected), "refused by dip": len(refused)})
            if refused:
                ns = sorted(t["n"] for t in refused)
                row.update({"refused: cluster sizes": f"{ns[0]}–{ns[-1]} (median {ns[len(ns) // 2]})",
                            "refused: minority share": f"{_median([t['minority'] / t['n'] for t in refused]):.2f}",
                            "refused: AD*": f"{min(t['stat'] for t in refused):.2f}–{max(t['stat'] for t in refused):.2f}",
                            "refused: dip p": f"{min(t['dip_p'] for t in refused):.2f}–{max(t['dip_p'] for t in refused):.2f}"})
                split = [t for t in rejected if t["split"]]
                if split:
                    row["split: median size"] = sorted(t["n"] for t in split)[len(split) // 2]
            rows.add("dip", {"start": start, **row})


def variant_pairs(rows, quick, seeds):
    """Would ProbS's variant merges join true primitives?  For each task, the true segmentation
    (true cuts moved to the nearest candidate) and :func:`pgm.inference.gmeans.unimodal_pairs`
    on the projections of its segments: the pairs of true primitives that look like one mode."""
    import torch

    from pgm.inference.gmeans import unimodal_pairs
    from pgm.inference.probs import DIP_ALPHA, ProbS, _rows_of
    from pgm.sim.tasks import load_task

    for name in ("letters", "lasa", "chair", "table-tennis"):
        for seed in seeds:
            task = load_task(name, seed=seed, **({"n_words": 12} if name == "lasa" else {}))
            task = task.with_candidates() if name == "table-tennis" else task
            graphs = _graphs(task)
            algo = ProbS(translation_invariant=task.translation_invariant)
            data = algo._segment_data(task.demos, graphs, algo.basis())
            names = sorted({lab for labs in task.true_labels for lab in labs})
            segs = []
            for x, g, bounds, labels in zip(task.demos, graphs, task.true_boundaries, task.true_labels):
                cuts = [int(g.candidates[torch.argmin((g.candidates - int(b)).abs())]) for b in bounds]
                edges = [0, *cuts, x.shape[0]]
                segs.append([(a, b, names.index(lab)) for a, b, lab in zip(edges, edges[1:], labels)])
            W_rows, labels = _rows_of(graphs, data, segs)
            pairs = unimodal_pairs(data.W[W_rows], labels, DIP_ALPHA)
            rows.add("variants", {"task": name, "seed": seed, "true primitives": ", ".join(names),
                                  "pairs of them with one mode": "; ".join(f"{names[a]}+{names[b]}" for a, b in pairs)
                                  or "none"})


def kappas(rows, quick, seeds):
    """The E-step temperature each rule gives on every task (no fitting): ``auto`` (candidates),
    ``signal`` (speed profile) and ProbS's default ``max`` (the larger), so that the rows measured
    with one rule stand for the default wherever the two agree."""
    import dataclasses

    from pgm.inference.probs import auto_temperature, signal_temperature
    from pgm.sim.tasks import load_task

    letters = load_task("letters", seed=0)
    cases = [("letters", 0, letters), ("letters + 10 random candidates", 0,
                                      dataclasses.replace(letters, candidates=_extra(letters, 10, seed=1)))]
    cases += [(name, s, load_task(name, seed=s, **({"n_words": 12} if name == "lasa" else {})))
              for name in ("lasa", "chair", "table-tennis") for s in seeds]
    for name, seed, task in cases:
        task = task.with_candidates() if name == "table-tennis" else task
        graphs = _graphs(task)
        a, g = auto_temperature(graphs), signal_temperature(task.demos)
        rows.add("kappa", {"data": name, "seed": seed, "auto": round(a, 1), "signal": round(g, 1),
                           "default (max)": round(max(a, g), 1), "default equals": "auto" if a >= g else "signal"})


def _median(values):
    values = sorted(values)
    return values[len(values) // 2]


def _tt_figure(task, res):
    """Each found primitive's segments in Cartesian space, named by its most frequent true label
    (Figure 3.18)."""
    from collections import Counter

    from pgm.sim.table_tennis import plot_cartesian

    by = {}
    for x, seg, bounds, labels in zip(task.demos, res.segmentations, task.true_boundaries, task.true_labels):
        edges = [0, *[int(b) for b in bounds], x.shape[0]]
        for s, e, k in seg:
            mid = (s + e) // 2
            true = next(lab for lab, a, b in zip(labels, edges, edges[1:]) if a <= mid < b)
            by.setdefault(k, ([], Counter()))
            by[k][0].append(x[s:e])
            by[k][1][true] += 1
    named = {f"primitive {k}: {c.most_common(1)[0][0]}": segs for k, (segs, c) in sorted(by.items())}
    plot_cartesian(named, TT_FIGURE, demos=task.demos[:3])


def tictactoe(rows, quick, seeds):
    from pgm.sim.demos import make_demos

    for seed in seeds[:3]:
        task = make_demos("tictactoe", seed=seed).with_candidates()
        st = dict(task.meta["probs"])
        graphs = _graphs(task, transition_prob=st.pop("transition_prob"))
        for dip in (DIP, None):
            _, row = _fit(task, graphs, **st, dip_alpha=dip)
            rows.add("tictactoe", {"seed": seed, "true K": len({lab for labs in task.true_labels for lab in labs}),
                                   **row})


def _table(rows):
    if not rows:
        return "(not run)"
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def _summary(rows, truth):
    """Generated lines per part, one per option set: on how many rows (seeds) K equals the true K,
    F1 >= 0.9, ARI >= 0.85 (and, on LASA, ProbS ahead of EM-GMM in leave-one-out)."""
    if not rows:
        return ""
    lines = []
    for options in dict.fromkeys(r["options"] for r in rows):
        mine = [r for r in rows if r["options"] == options]
        ok_k = sum(r["K"] == truth(r) for r in mine)
        ok_f1 = sum(r["F1"] >= 0.9 for r in mine)
        ok_ari = sum(r["ARI"] >= 0.85 for r in mine)
        seeds = sorted({r.get("seed", 0) for r in mine})
        loo = "".join(f"; LOO {score} ahead: {sum(r[key] > 0 for r in mine)}"
                      for score in ("segments", "evidence", "segments, corrected", "evidence, corrected")
                      for key in [f"LOO {score}: ProbS − EM-GMM"] if all(key in r for r in mine))
        lines.append(f"* {options}: true K on {ok_k} of {len(mine)}; F1 ≥ 0.9: {ok_f1}; ARI ≥ 0.85: {ok_ari}{loo} "
                     f"(seeds {', '.join(map(str, seeds))})")
    return "\n".join(lines) + "\n\n"


def _page(rows, quick, load):
    from pgm.inference.probs import ProbS
    from pgm.io import atomic_write_text

    d = ProbS()
    defaults = (f"temperature={d.temperature}, dip_alpha={d.dip_alpha}, starts {'+'.join(d.auto_starts)} "
                "(the rests start only where the demonstrations have about equally many movements between rests), "
                f"primitive_charge={d.primitive_charge}")
    for part in rows.values():  # marks of defaults saved by older runs are dropped: the header names them
        for r in part:
            if "options" in r:
                r["options"] = r["options"].replace("*", "")
    text = (
        "# Segmentation study: temperature, library size and the default start\n\n"
        "*Generated by `python benchmarks/k_selection.py`" + (" --quick" if quick else "") + "; do not edit.  "
        "Each row is ProbS with the options it names; ProbS's defaults now: " + defaults + ".  κ is the E-step "
        "temperature; F1 is the boundary F1 (±3 samples; table tennis ±10), ARI the adjusted Rand index of the "
        "per-sample labels; `dip_alpha` is the level of G-means' dip test (a cluster splits only where its "
        f"projection is multimodal too).  Load at the start: {load} on 2 cores; times are wall seconds on one "
        "thread of a shared, heavily loaded machine, rough.  Parts and seeds not listed were not run (time).  "
        "What the options are: [segmentation](segmentation.md#library-size-and-the-default-start).*\n\n"
        "## The temperature each rule gives\n\n"
        "`temperature=\"max\"` (the default) is the larger of the candidate value (`auto`) and the signal value "
        "(`signal`).  Rows below measured with `temperature=signal` stand for the default where the default "
        "equals the signal value.\n\n" + _table(rows.get("kappa")) + "\n\n"
        "## Extra random candidates on the letters\n\n"
        "10 extra candidate transitions per word, uniformly at random (seed 1).\n\n"
        + _table(rows.get("extra")) + "\n\n"
        + ("![cuts of two words](img/seg-extra-candidates.png)\n\n"
           if FIGURE.exists() and any(r.get("data") != "letters" for r in rows.get("extra", [])) else
           "The rows with extra candidates were not run this time (the last run on a third of the words is in "
           "the history of this page).\n\n")
        + "## Why the dip test loses letter boundaries\n\n"
        "The letters (27 words) at the temperature the options name, one start at a time, with and without "
        "the dip test.  All runs share κ, so their objectives (the tempered evidence) compare directly.  `split tests`: "
        "the G-means split tests of all M-steps; `non-Gaussian`: those whose normality test rejected; "
        "`refused by dip`: of those, the ones the dip test kept together (one mode at its level), with the "
        "refused clusters' sizes (segments), the share of the smaller child, their AD* statistics "
        "(critical value 1.87) and dip p-values.\n\n" + _table(rows.get("dip")) + "\n\n"
        + "## Variant merges: which true primitives look like one mode?\n\n"
        "`init=\"auto\"` ends with merge moves for variants: two primitives are joined, EM restarts with the "
        "dip test on, and the run is kept if its score is higher.  With `primitive_charge=\"none\"` only pairs "
        "whose MAP segments together are unimodal along the line through their means (the dip test) are tried; "
        "with a charge (the default) every pair that G-means with the dip test keeps joined.  Applied to the "
        "*true* segmentations (true cuts moved to the nearest candidate), the unimodality test names the pairs "
        "of true primitives it would try to join:\n\n" + _table(rows.get("variants")) + "\n\n"
        + "## Library size on LASA words (12 words, 3 shapes, composition seeds)\n\n"
        "The LOO columns are ProbS's leave-one-out log-likelihood minus the EM-GMM baseline's "
        "(positive: ProbS ahead).  `primitive_charge=none` rows: `init=\"auto\"` keeps the highest tempered "
        "evidence; `bic` rows (the default): the highest score, the objective minus K · D log n (D DoF, n MAP "
        "segments; `every run` lists objective / score).\n\n" + _summary(rows.get("lasa"), lambda r: 3) + _table(rows.get("lasa")) + "\n\n"
        + ("### LASA: the objective of every run\n\nWith `primitive_charge=\"none\"` `init=\"auto\"` keeps the "
           "run with the highest tempered evidence; here every run it made, with and without the dip test (the same κ within a seed).\n\n"
           + _table(rows.get("lasa-starts")) + "\n\n" if rows.get("lasa-starts") else "")
        + "## Library size on all 27 LASA words (the comparison task)\n\n"
        "The task of benchmarks/segmentation_compare.py: all 27 three-letter words, about four copies of every "
        "letter recording.  LOO columns: ProbS minus EM-GMM (positive: ProbS ahead), on the thesis' folds and "
        "corrected (folds that also leave out the words replaying a held-out recording, Ledoit-Wolf "
        "covariances).\n\n" + _summary(rows.get("lasa-words"), lambda r: 3) + _table(rows.get("lasa-words")) + "\n\n"
        + "## Chair assembly: the rests start among the automatic ones\n\n"
        + _summary(rows.get("chair"), lambda r: 4) + _table(rows.get("chair")) + "\n\n"
        "## Table tennis: variants of one swing (4 true primitives)\n\n"
        + _summary(rows.get("table-tennis"), lambda r: 4) + _table(rows.get("table-tennis")) + "\n\n"
        + ("The racket's Cartesian paths (forward kinematics) of each found primitive's segments, named by "
           "the true label most of its segments carry (Fig. 3.18; a run with the default options, the last seed "
           "that finished):\n\n"
           "![found primitives in Cartesian space](img/table-tennis-primitives.png)\n\n" if TT_FIGURE.exists() else "")
        + "## Tic-tac-toe demonstrations (the pipeline's settings): does the split test merge real primitives?\n\n"
        + _summary(rows.get("tictactoe"), lambda r: r["true K"]) + _table(rows.get("tictactoe")) + "\n\n"
        + WHY)
    return text, atomic_write_text


WHY = """## Why these defaults

* **One default.**  `ProbS()` and `pgm segment` without options use the larger of the signal
  and the candidate temperature (`temperature="max"`), the normality test alone (no dip test) and the four automatic starts (the rests start where the
  demonstrations have about equally many movements between rests), each run chosen by its
  score, the tempered evidence minus `D log n` per primitive (`primitive_charge="bic"`).  The
  tables above measure that option set on every task with the rows of the earlier option sets
  beside it (`primitive_charge=none`: chosen by the tempered evidence alone).
* **The library size: why a charge per primitive, scaled by the distinct share.**  On LASA
  words the tempered evidence itself prefers extra primitives for variants of one shape (the
  LASA rows with `primitive_charge=none`, and the `every run` columns).  No split test can fix
  that, since the objective that chooses among the runs would take them back; a charge per
  primitive can, and its size is bounded on both sides by measured gaps: above what a variant
  adds, below what a true primitive adds (joining two chair phases costs tens of units).
  What a variant adds on LASA grows with the number of words, because the LASA words replay
  7 recordings per shape without new noise: every copy of a recording pays a primitive for
  that recording once more, while Schwarz's `D log n` grows only with the log of the segment
  count.  With 12 words (each recording about twice) `D log n` was enough; on all 27 words
  (about four times) it kept K = 4-6 for the 3 shapes (the comparison table before this
  change).  The options, measured on the 27 words: (a) the plain `D log n` charge: variants
  kept, as said; (b) held-out evidence of the runs (`held_out="replays"`; its rows are not in
  the 27-word table, which this round only had time to run with the default):
  leave-one-out folds that also leave out every word replaying one of the
  held-out word's recordings (with them in, the folds train on copies of the held-out letters
  and reward the same memorising, see the test
  `test_held_out_option_ranks_shapes_above_replayed_variants`).  With 6 distinct recordings per
  shape left in a fold, a novel recording is better predicted by a broad primitive, so the
  held-out evidence also joins true shapes once the merges may go below K = 3 (K vs K - 1:
  in the development runs on seed 1 it ended at K = 2, and its tempered form, `score="tempered"`,
  at K = 1; without the K - 1 cap it stayed at K = 4-5, the variants re-split); (c) a Chinese-restaurant or
  Dirichlet prior on the assignments: the objective already holds the mixing weights at their
  maximum (untempered), and integrating them out instead adds about `(K - 1)/2 log n`, one more
  logarithmic charge that copies outgrow, so it was not run; (d) the chosen one: count every
  replayed stretch once.  `_distinct_share` is the share of distinct 10-sample moving windows
  among all windows of all demonstrations (equal up to a translation, to 1e-9 of the range): 1.0
  exactly wherever the demonstrations carry their own noise (letters, chair, table tennis: their
  runs and scores are unchanged by it), about 0.5 on 12 LASA words and 0.3 on 27.  The score is
  `s · objective - K · D log(s · n)`, the Schwarz score of the distinct data, and where `s < 1`
  the variant merges refit at K - 1 (G-means may not split the joined pair again: copies of one
  recording are a mode of their own to the split test as well).  The charge only decides
  between runs, so the variant merges try every pair of primitives except pairs that every
  demonstration uses both of: those are phases of one sequence (the chair's), while a variant
  replaces its twin in some demonstrations.  Without that rule the charge joined two chair
  phases on two seeds (few segments per phase in 105 weight dimensions).
  On noise-free simulated strokes (tests) every stroke repeats the others, so there `s < 1` too.
  Why two parameters per DoF in `D log n`: κ is about twice a stroke's length, so a segment
  weighs about one observation per DoF and a primitive at that resolution is a mean and a
  spread per DoF; the plain parameter count (`D·B` means and their covariance, hundreds of
  units per 7-DoF chair primitive) would join the chair's phases.

  | criterion | 27 LASA words (3 shapes) | where measured |
  |---|---|---|
  | tempered evidence alone (`primitive_charge="none"`) | variants kept (it charges less than the next row) | 12-word rows above (K 3 on 3 of 5) |
  | `D log n` per primitive | K 4-6 | the comparison table before this change |
  | held-out evidence, replays out of the folds (`held_out="replays"`) | joins shapes (K 2 on seed 1) | development runs, not in the tables |
  | the same, tempered (`score="tempered"`) | K 1 on seed 1 | development runs |
  | CRP / Dirichlet prior on the assignments | not run: one more `log n` charge | argued in (c) |
  | **`D log n` on the distinct share (default)** | **K 3 on 5 of 5** | 27-word table above |

  The cost of the cap: on the 12-word compositions a true shape can now be joined too, where its
  own gain is small; on seed 3 the join wins by a hair (the `every run` column: K = 2 scores
  -132.6 against -132.7 for K = 3), the one row of the default below its target (12 words:
  K = 3 on 4 of 5, was 5 of 5; 27 words: 5 of 5, was 0 of 5).  In scaled units the charge is
  about 2 log 18 at 12 words and 2 log 24 at 27; the gaps it must fall into (a variant's gain
  below, a shape's above) are narrow at 12 words.
* **Why the dip test is not in it.**  The dip table compares runs at one temperature, so the
  objectives compare: with the dip test EM ends in a *lower* tempered evidence than without it,
  from the same start.  The objective does not prefer the letters' false cuts; the search cannot
  reach the better optimum.  The splits the dip test refuses are small clusters (tens of MAP
  segments) whose smaller child holds a minority of them: two letters mixed in an early MAP
  segmentation, or a letter beside a few pieces of another.  The dip test has little power on
  such samples (a minority mode or a short gap leaves the empirical distribution within the
  dip of a unimodal one), so G-means keeps the mixture and the next E-steps cut the words to fit
  it.  What the dip test was meant for, variants of one movement, is left to the variant merges
  at the end of `init="auto"`: they try only pairs of primitives that are one mode together
  (never a pair of true primitives, the variants table) and keep a join only where the tempered
  evidence rises.  Where a letter keeps two primitives on LASA without the dip test, the two are
  two modes (no variant merge is tried) and the run with them has the higher tempered evidence
  of the runs without the dip test; the LASA rows with the dip test reach K = 3 there.  The
  objective therefore does not decide between the two split tests in the same direction on
  every task, and the letters, which must not get worse, decide for the normality test.
* **The temperature.**  The signal temperature does not move with false candidates (extra part).
  On the plain letters it is a little lower than the candidate value, and the letters sit near
  the edge of the temperatures that keep them whole: with the signal value alone a user's file
  of 15 other words (`test_probs_on_held_out_style_words_through_the_cli`) kept false cuts that
  the candidate value removes.  The larger of the two keeps the candidate value there and the
  signal value wherever candidates are dense (false candidates, LASA, chair, table tennis: the
  temperature table), so the rows measured with `temperature=signal` are the default's there.
  On LASA words and the chair the signal value is higher (a stroke there is a whole letter or
  phase).  At that temperature the tempered evidence ranks,
  on one chair seed, an over-segmentation run with fewer primitives above the rests run (the
  chair table's `start` column), which the candidate-based temperature does not; the chair
  target (F1 ≥ 0.9 on 4 of 5 seeds) is met either way.
* **Table tennis** had six clusters for four primitives because every swing started from both
  waiting sides (two modes, which no variant-blind criterion should merge: the tic-tac-toe
  pick near / pick far differ the same way).  The generator now alternates the strokes
  ([deviations](deviations.md)), and the four primitives are the only modes in the data.
* **The rests start** is the only start that solves the chair, and its objective is the highest
  there; merge moves no longer join primitives that meet at a rest.  On the letters it won the
  objective with a worse segmentation, so `init="auto"` runs it only where its assumption holds
  (about equally many movements between rests in every demonstration).
* **Not met by this default** (the summary lines above): with false candidates the 27 letter
  words keep their segmentation, but on a third of them (9 words, fewer segments per primitive)
  some false cuts stay.  ProbS is behind EM-GMM in leave-one-out on LASA under at least one of
  the two scores on most seeds (the LOO columns).  Chair seed 3 keeps two primitives (an
  over-segmentation run with fewer primitives scores higher than the rests run at the signal
  temperature; the charge, which favours fewer primitives, does not change that).
* **Tic-tac-toe** keeps its own settings (the pipeline's `temperature=1`, no dip test), so the
  default does not change it.
"""


def _arg(name, default=None):
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


def main():
    import os

    quick = "--quick" in sys.argv
    load = f"{os.getloadavg()[0]:.1f}"
    if "--from-rows" in sys.argv:
        i = sys.argv.index("--from-rows") + 1
        rows = {p: [] for p in PARTS}
        while i < len(sys.argv) and not sys.argv[i].startswith("--"):
            with open(sys.argv[i]) as f:
                for part, r in json.load(f).items():
                    rows.setdefault(part, []).extend(r)
            i += 1
        for part in rows:  # files of one part split by seed: in seed order; a repeated row: the later file's
            last = {(r.get("seed"), r.get("data"), r.get("task"), r.get("options"), r.get("dip_alpha")): r
                    for r in rows[part]}
            rows[part] = sorted(last.values(), key=lambda r: r.get("seed", 0))
        load = _arg("--load", load)
    else:
        import torch

        torch.set_num_threads(1)
        parts = _arg("--parts", ",".join(PARTS)).split(",")
        seeds = [int(s) for s in _arg("--seeds", "0,1" if quick else "0,1,2,3,4").split(",")]
        collected = Rows(_arg("--rows-out"))
        run = {"extra": extra_candidates, "kappa": kappas, "dip": dip_letters, "variants": variant_pairs, "lasa": lasa_k, "lasa-words": lasa_words, "chair": chair, "table-tennis": table_tennis,
               "tictactoe": tictactoe}
        for part in parts:
            run[part](collected, quick, seeds)
        rows = collected.rows
    if "--json" in sys.argv:  # run_all's format; the rows ride along, the page is written only with --out
        print(json.dumps({"benchmark": "k_selection", "unit": "scores", "cases": [], **rows}))
        if "--out" not in sys.argv:
            return
    if "--rows-out" in sys.argv and "--out" not in sys.argv:
        return
    from pathlib import Path

    text, write = _page(rows, quick, load)
    write(Path(_arg("--out", PAGE)), text)


if __name__ == "__main__":
    main()
