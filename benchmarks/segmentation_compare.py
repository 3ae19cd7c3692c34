"""The thesis' segmentation comparison (Figs. 3.9-3.11 and the LOOCV table): ProbS, EM-GMM,
BP-AR-HMM and SVI on the letters, LASA words, chair and table-tennis tasks.

Per task, method and seed: K (primitives or behaviours used), encoding bits per demonstration
(N_τ = |S_τ|·⌈log2 K⌉, :func:`pgm.metrics.encoding_bits`), the leave-one-out log-likelihood of
§3.4.1 under both scores (``segments``: the thesis' ℓ̄ over the held-out demonstration's own
segments; ``evidence``: its exact log p(τ | Θ) over all segmentations of its candidate graph;
:func:`pgm.inference.probs.leave_one_out_log_likelihood`, the same ProMP fit for every method),
boundary F1 and ARI against the ground truth (:func:`pgm.metrics.ground_truth_scores`) and the
wall time of the fit.  Every method runs through :func:`pgm.inference.tasks.segment` with its
defaults (BP-AR-HMM: velocities with AR order 2 on the translation-invariant tasks, positions
with order 1 otherwise; SVI: ``init="prior"``).

    python benchmarks/segmentation_compare.py [--seeds 0 1 2] [--tasks letters ...] [--methods ...]
        [--sweeps N] [--svi-steps N] [--page docs/segmentation-comparison.md] [--img-dir docs/img]
    python benchmarks/segmentation_compare.py --json [--quick]     # benchmarks/run_all.py

``--page`` writes the table into the page's generated section and one figure per task
(``compare-TASK.png``: the first demonstrations of seed 0 as coloured bars per method, like
Fig. 3.9).  ``--json`` prints the run_all object: per task the fit time of each method against
EM-GMM's, with every row's figures attached.  Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from _common import ROOT, case, emit

METHODS = ("probs", "em-gmm", "bp-ar-hmm", "svi")
TASKS = ("letters", "lasa", "chair", "table-tennis")
LABELS = {"probs": "ProbS", "em-gmm": "EM-GMM", "bp-ar-hmm": "BP-AR-HMM", "svi": "SVI"}


def _args():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print the run_all JSON object")
    p.add_argument("--quick", action="store_true", help="a smoke test: 4 letter words, short runs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--sweeps", type=int, default=100, help="BP-AR-HMM Gibbs sweeps")
    p.add_argument("--svi-steps", type=int, default=40, help="Adam steps per SVI phase")
    p.add_argument("--page", default=None, help="Markdown page whose generated section gets the table")
    p.add_argument("--img-dir", default="docs/img", help="where compare-TASK.png go (with --page)")
    p.add_argument("--svi-phases", type=int, default=6, help="most SVI phases (its max_iter)")
    p.add_argument("--rows-out", default=None, help="also write the rows and the figures' segmentations as JSON")
    p.add_argument("--exclude", nargs="*", default=[], metavar="TASK:METHOD",
                   help="with --from-rows: leave these rows out (e.g. runs of an older version)")
    p.add_argument("--from-rows", nargs="+", default=None,
                   help="build the page from --rows-out files (runs split over processes) instead of fitting")
    return p.parse_args()


def _task(name, seed, quick):
    from pgm.sim.tasks import load_task

    kw = {}
    if quick:
        from pgm.sim.letters import WORDS

        kw["words"] = list(WORDS[:4])
    task = load_task(name, seed=seed, **kw)
    if task.candidates is None and task.heuristic:
        task = task.with_candidates()
    return task


def run_one(task, method, seed, *, sweeps, svi_steps, quick, svi_phases=6) -> tuple[dict, object]:
    """One fit and its figures (the row of the table) and the result."""
    from pgm.inference.probs import leave_one_out_log_likelihood
    from pgm.inference.tasks import segment
    from pgm.metrics import ground_truth_scores

    init = "prior" if method == "svi" and task.init == "auto" else task.init  # SVI: one start, not three
    max_iter = 4 if quick else (svi_phases if method == "svi" else 30)
    t0 = time.perf_counter()
    result, graphs = segment(task.demos, task.candidates, method=method, translation_invariant=task.translation_invariant,
                             seed=seed, init=init, max_iter=max_iter, svi_steps=svi_steps, sweeps=sweeps)
    seconds = time.perf_counter() - t0
    scores = ground_truth_scores(result, task)
    loo = {}
    for score in ("segments", "evidence"):
        loo[score] = leave_one_out_log_likelihood(task.demos, graphs, result.segmentations,
                                                  translation_invariant=task.translation_invariant, score=score)
    bits = result.encoding_bits()
    row = {"task": task.name, "method": method, "seed": seed, "n_demos": len(task.demos),
           "K": result.n_primitives, "bits_per_demo": sum(bits) / len(bits),
           "loo_segments": loo["segments"], "loo_evidence": loo["evidence"],
           "boundary_f1": scores.get("boundary_f1", float("nan")), "ari": scores.get("ari", float("nan")),
           "seconds": seconds}
    return row, result


def _table(rows) -> str:
    head = ("| task | method | seed | K | bits / demo | LOO ℓ̄ (segments) | LOO evidence | boundary F1 | ARI | time (s) |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['task']} | {LABELS[r['method']]} | {r['seed']} | {r['K']} | {r['bits_per_demo']:.1f} | "
            f"{r['loo_segments']:.0f} | {r['loo_evidence']:.0f} | {r['boundary_f1']:.3f} | {r['ari']:.3f} | "
            f"{r['seconds']:.1f} |" for r in rows]
    return "\n".join([head, *body])


def _means(rows) -> str:
    """Per task and method the mean over seeds."""
    groups = {}
    for r in rows:
        groups.setdefault((r["task"], r["method"]), []).append(r)
    head = ("| task | method | seeds | K | bits / demo | LOO ℓ̄ (segments) | LOO evidence | boundary F1 | ARI | time (s) |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for (t, m), rs in groups.items():
        mean = {k: sum(r[k] for r in rs) / len(rs) for k in ("K", "bits_per_demo", "loo_segments", "loo_evidence",
                                                             "boundary_f1", "ari", "seconds")}
        lines.append(f"| {t} | {LABELS[m]} | {len(rs)} | {mean['K']:.1f} | {mean['bits_per_demo']:.1f} | "
                     f"{mean['loo_segments']:.0f} | {mean['loo_evidence']:.0f} | {mean['boundary_f1']:.3f} | "
                     f"{mean['ari']:.3f} | {mean['seconds']:.1f} |")
    return "\n".join(lines)


def recovery(img_dir, seed=0) -> str:
    """BP-AR-HMM on data from a known 3-behaviour AR(1)-HMM (the test's setting, longer runs):
    writes ``bp-ar-hmm-recovery.png`` (true against sampled states) and returns a line of text."""
    import math

    import torch

    from pgm.inference.bp_ar_hmm import ARBehaviours, BPARHMM, runs_of, simulate_ar_hmm
    from pgm.metrics import adjusted_rand_index
    from pgm.plots import plot_segmentation_comparison

    def rot(a):
        return torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)

    coef = torch.stack([torch.cat([0.97 * rot(a), torch.tensor(b, dtype=torch.float64)[:, None]], 1)
                        for a, b in [(0.3, [0.5, 0.0]), (-0.2, [0.0, 1.0]), (0.0, [-1.0, -0.5])]])
    truth = ARBehaviours(coef, torch.stack([0.01 * torch.eye(2, dtype=torch.float64)] * 3))
    features = [[0, 1], [1, 2], [0, 2], [0, 1, 2], [0, 1, 2], [1, 2]]
    demos, states = simulate_ar_hmm(truth, features, [300] * len(features), seed=seed)
    t0 = time.perf_counter()
    res = BPARHMM(max_behaviours=10, n_sweeps=100, n_basis=None, seed=seed).fit(demos)
    seconds = time.perf_counter() - t0
    ari = adjusted_rand_index(torch.cat(states), torch.cat(res.states))
    plot_segmentation_comparison({"true AR-HMM states": [runs_of(z) for z in states],
                                  "BP-AR-HMM (best sample)": res.segmentations},
                                 Path(img_dir) / "bp-ar-hmm-recovery.png", n_samples=[300] * len(features),
                                 title=f"BP-AR-HMM on a known 3-behaviour AR-HMM: ARI {ari:.3f}")
    return (f"Recovery check: 6 demonstrations of 300 samples from a known AR(1)-HMM with 3 behaviours "
            f"(each demonstration uses 2 or 3 of them); BP-AR-HMM (truncation 10, 100 sweeps) uses "
            f"{res.n_primitives} behaviours, per-sample ARI {ari:.3f} against the true states, "
            f"{seconds:.1f} s. ![BP-AR-HMM recovery](img/bp-ar-hmm-recovery.png)")


def _save(path, rows, figures, load, sweeps, svi_steps) -> None:
    from pgm.io import atomic_write_text

    atomic_write_text(path, json.dumps({"rows": rows, "figures": figures, "load": load, "sweeps": sweeps,
                                        "svi_steps": svi_steps}))


def _truth(task):
    names = {}
    out = []
    for x, b, lab in zip(task.demos, task.true_boundaries, task.true_labels):
        edges = [0] + [int(v) for v in b] + [x.shape[0]]
        out.append([(edges[i], edges[i + 1], names.setdefault(n, len(names))) for i, n in enumerate(lab)])
    return out


def main():
    args = _args()
    sys.path.insert(0, str(ROOT))
    import os

    import torch

    from pgm.plots import plot_segmentation_comparison
    from pgm.report import replace_section

    seeds = [0] if args.quick else args.seeds
    tasks = ["letters"] if args.quick else args.tasks
    sweeps, svi_steps = (8, 5) if args.quick else (args.sweeps, args.svi_steps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    torch.set_num_threads(1)  # every method on one thread: times compare, and a loaded machine is not oversubscribed
    rows, figures = [], {}
    if args.from_rows:
        # later files replace earlier rows of the same (task, method, seed) and their figure panels
        keyed = {}
        for f in args.from_rows:
            saved = json.loads(Path(f).read_text())
            for r in saved["rows"]:
                keyed[(r["task"], r["method"], r["seed"])] = r
            for k, (segs, lengths) in saved["figures"].items():
                old = figures.get(k, ({}, lengths))[0]
                figures[k] = ({**old, **segs}, lengths)
            load = max(load, saved.get("load", load)) if load == load else saved.get("load", load)
        drop = {tuple(d.split(":")) for d in args.exclude}
        rows = [r for k, r in keyed.items() if (k[0], k[1]) not in drop]
        for t, m in drop:
            if t in figures:
                figures[t][0].pop(LABELS[m], None)
        tasks = list(dict.fromkeys(r["task"] for r in rows))
        seeds = sorted({r["seed"] for r in rows})
        sweeps, svi_steps = saved.get("sweeps", sweeps), saved.get("svi_steps", svi_steps)
    for name in ([] if args.from_rows else tasks):
        for seed in seeds:
            task = _task(name, seed, args.quick)
            segs = {"truth": _truth(task)} if task.true_labels is not None else {}
            for method in args.methods:
                print(f"[compare] {name} seed {seed}: {method} ...", file=sys.stderr, flush=True)
                row, result = run_one(task, method, seed, sweeps=sweeps, svi_steps=svi_steps, quick=args.quick,
                                      svi_phases=args.svi_phases)
                print(f"[compare]   {json.dumps(row)}", file=sys.stderr, flush=True)
                rows.append(row)
                segs[LABELS[method]] = result.segmentations
                if seed == seeds[0]:
                    figures[name] = (segs, [x.shape[0] for x in task.demos])
                if args.rows_out:  # after every fit, so that a long run can be cut short
                    _save(args.rows_out, rows, figures, load, sweeps, svi_steps)
    if args.rows_out:
        from pgm.io import atomic_write_text

        atomic_write_text(args.rows_out, json.dumps({"rows": rows, "figures": figures, "load": load, "sweeps": sweeps,
                                                     "svi_steps": svi_steps}))
    if args.page:
        for name, (segs, lengths) in figures.items():
            plot_segmentation_comparison(segs, Path(args.img_dir) / f"compare-{name}.png", n_samples=lengths,
                                         title=f"{name}: the first demonstrations, seed {seeds[0]}")
        how = (f"`python benchmarks/segmentation_compare.py --from-rows ...`, from runs split over parallel "
               f"processes (`--tasks TASK --seeds S --rows-out FILE`)" if args.from_rows else
               f"`python benchmarks/segmentation_compare.py --seeds {' '.join(map(str, seeds))}`")
        done = {(r["task"], r["method"], r["seed"]) for r in rows}
        missing = [f"{t} {LABELS[m]} seed {sd}" for t in tasks for m in METHODS for sd in seeds
                   if (t, m, sd) not in done]
        note = (f"Generated by {how} "
                f"({platform.machine()}, {os.cpu_count()} cores, 1-minute load average {load:.1f} at the start; "
                f"BP-AR-HMM {sweeps} sweeps, SVI {svi_steps} steps per phase), "
                f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.  Times are wall seconds on one thread of "
                f"that machine; with runs in parallel under a varying load they are rough, and compare "
                f"best between methods of one task and seed." +
                (f"  Not run (time): {', '.join(missing)}." if missing else ""))
        figs = " ".join(f"![{n}](img/compare-{n}.png)" for n in figures)
        body = "\n\n".join([note, "Means over seeds:", _means(rows), "Every run:", _table(rows),
                             "The first demonstrations of each task, one panel per method (colours are "
                             "per panel):", figs, recovery(args.img_dir)])
        replace_section(args.page, "segmentation-comparison", body)
    cases = []
    for name in tasks:
        base = [r for r in rows if r["task"] == name and r["method"] == "em-gmm"]
        for m in args.methods:
            mine = [r for r in rows if r["task"] == name and r["method"] == m]
            if base and mine and m != "em-gmm":
                cases.append(case(f"{name}: {LABELS[m]} fit", "em-gmm", sum(r["seconds"] for r in base) / len(base),
                                  m, sum(r["seconds"] for r in mine) / len(mine), rows=mine))
    if args.json:
        emit("segmentation_compare", "seconds per fit", cases, args)
    else:
        print(_means(rows))


if __name__ == "__main__":
    main()
