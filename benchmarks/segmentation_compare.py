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
with order 1 otherwise; SVI: the task's start, as ProbS).  Encoding length is given per
demonstration and per observation (the bits divided by the demonstration's samples).

    python benchmarks/segmentation_compare.py [--seeds 0 1 2 3 4] [--tasks letters ...] [--methods ...]
        [--sweeps N] [--svi-steps N] [--page docs/segmentation-comparison.md] [--img-dir docs/img]
        [--cache DIR] [--cached-only] [--refit]
    python benchmarks/segmentation_compare.py --json [--quick]     # benchmarks/run_all.py

Every cell (task, method, seed) is cached as one JSON file under ``--cache`` (default
``.cache/segmentation_compare``, git-ignored; named by the task, method, seed and that method's
own settings, :data:`SETTINGS`): its row and its segmentations.  A cell is reused while the task's
data (:func:`_task_fingerprint`) and the sources its method depends on are unchanged (a SHA-256
of those, :data:`FIT_SOURCES`;
the leave-one-out scores have their own, :data:`LOO_SOURCES`, and are recomputed from the cached
segmentations when only those changed), so an interrupted run resumes where it stopped, runs
can be split over processes (``--tasks``, ``--seeds``) and ``--cached-only --page ...``
builds the page from whatever cells exist, naming the missing ones.  ``--refit`` ignores the
cache.

``--page`` writes the table into the page's generated section and one figure per task
(``compare-TASK.png``: the first demonstrations of the first seed as coloured bars per method,
like Fig. 3.9).  ``--json`` prints the run_all object: per task the fit time of each method
against EM-GMM's, with every row's figures attached.  Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

from _common import ROOT, case, emit

METHODS = ("probs", "em-gmm", "bp-ar-hmm", "svi")
TASKS = ("letters", "lasa", "chair", "table-tennis")
LABELS = {"probs": "ProbS", "em-gmm": "EM-GMM", "bp-ar-hmm": "BP-AR-HMM", "svi": "SVI"}


#: the sources a cell's fit depends on, per method.  The task's data enters through its own
#: fingerprint (:func:`_task_fingerprint`: the demonstrations, candidates and ground truth
#: themselves), so a change to a generator module that leaves the data alone stales nothing.
#: ``"path!a,b"`` is the module without its top-level definitions ``a`` and ``b``;
#: ``"path:a,b"`` is only those definitions (Python files are compared by their syntax tree:
#: comments and formatting do not count).
LOO_FUNCS = "leave_one_out_log_likelihood,_loo_folds,_ledoit_wolf,_shrunk_library"
_COMMON = ("pgm/segments.py", "pgm/metrics.py", "inference/tasks.py")
_PROBS = _COMMON + (f"inference/probs.py!{LOO_FUNCS}", "inference/probs_race.py", "inference/gmm.py",
                    "inference/gmeans.py", "pgm/likelihood.py", "pgm/promp.py", "pgm/linalg.py",
                    "models/segmentation.py", "pgm/semiring.py")
FIT_SOURCES = {"probs": _PROBS, "em-gmm": _PROBS, "svi": _PROBS + ("inference/probs_svi.py",),
               # the sampler's segmentations do not depend on inference/probs.py (only the
               # library it fits afterwards, which the table does not use)
               "bp-ar-hmm": _COMMON + ("inference/bp_ar_hmm.py", "pgm/semiring.py")}
#: what the leave-one-out scores of a cached segmentation depend on
LOO_SOURCES = ("pgm/metrics.py", f"inference/probs.py:{LOO_FUNCS},library_from_segments,library_from_mixture,project_graph_segments,_noise_floor,"
               "_default_offset_scale,_check_inputs", "pgm/promp.py", "pgm/likelihood.py", "pgm/linalg.py",
               "models/segmentation.py", "pgm/semiring.py", "pgm/segments.py",
               "benchmarks/segmentation_compare.py:_loo,shared_recordings", "pgm/datasets.py", "inference/gmm.py")
#: the settings a method's cell depends on (they name its cache file)
SETTINGS = {"probs": (), "em-gmm": (), "bp-ar-hmm": ("sweeps",), "svi": ("svi_steps", "svi_phases")}


@functools.lru_cache(maxsize=None)
def _source_text(rel: str) -> bytes:
    """What :func:`_fingerprint` hashes of one source entry (see :data:`FIT_SOURCES`); read once
    per process, near when the process imported the code it runs."""
    import ast

    path, sel = rel, None
    for sep in "!:":
        if sep in rel:
            path, names = rel.split(sep, 1)
            sel = (sep, set(names.split(",")))
    p = ROOT / path
    if not p.exists():
        return b""
    if p.suffix != ".py":
        return p.read_bytes()
    tree = ast.parse(p.read_text())
    if sel is not None:
        named = lambda n: getattr(n, "name", None) in sel[1]  # noqa: E731
        tree.body = [n for n in tree.body if named(n) == (sel[0] == ":")]
    return ast.dump(tree).encode()


def _fingerprint(paths, extra: str = "") -> str:
    """SHA-256 over the given source entries (and ``extra``, e.g. the task's data fingerprint)."""
    import hashlib

    h = hashlib.sha256()
    for rel in paths:
        h.update(rel.encode())
        h.update(_source_text(rel))
    h.update(extra.encode())
    return h.hexdigest()[:16]


def _task_fingerprint(task) -> str:
    """SHA-256 over what a fit and its scores see of a task: demonstrations, candidates, start,
    translation invariance, tolerance and ground truth."""
    import hashlib

    import torch

    h = hashlib.sha256()
    for x in task.demos:
        h.update(torch.as_tensor(x, dtype=torch.float64).contiguous().numpy().tobytes())
    meta = {"candidates": [[int(c) for c in cs] for cs in task.candidates], "init": task.init,
            "ti": task.translation_invariant, "tolerance": task.tolerance,
            "boundaries": None if task.true_boundaries is None else [[int(b) for b in bs] for bs in task.true_boundaries],
            "labels": None if task.true_labels is None else [list(map(str, ls)) for ls in task.true_labels]}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _args():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print the run_all JSON object")
    p.add_argument("--quick", action="store_true", help="a smoke test: 4 letter words, short runs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--sweeps", type=int, default=60, help="BP-AR-HMM Gibbs sweeps")
    p.add_argument("--svi-steps", type=int, default=15, help="Adam steps per SVI phase")
    p.add_argument("--svi-phases", type=int, default=6, help="most SVI phases (its max_iter)")
    p.add_argument("--page", default=None, help="Markdown page whose generated section gets the table")
    p.add_argument("--img-dir", default="docs/img", help="where compare-TASK.png go (with --page)")
    p.add_argument("--cache", default=str(ROOT / ".cache" / "segmentation_compare"),
                   help="folder of the per-cell JSON files")
    p.add_argument("--cached-only", action="store_true", help="fit nothing: use the cached cells only")
    p.add_argument("--refit", action="store_true", help="fit every requested cell again")
    p.add_argument("--loo-only", action="store_true",
                   help="fit nothing; recompute stale leave-one-out scores of cached cells whose data is unchanged")
    return p.parse_args()


_TASKS: dict = {}


def _task(name, seed, quick):
    """The task of a cell, built once per process (its data fingerprint is checked for every cell)."""
    from pgm.sim.tasks import load_task

    if (name, seed, quick) in _TASKS:
        return _TASKS[name, seed, quick]
    kw = {}
    if quick:
        from pgm.sim.letters import WORDS

        kw["words"] = list(WORDS[:4])
    task = load_task(name, seed=seed, **kw)
    if task.candidates is None and task.heuristic:
        task = task.with_candidates()
    _TASKS[name, seed, quick] = task
    return task


def _graphs(task):
    """The candidate graphs :func:`pgm.inference.tasks.segment` builds (its defaults)."""
    from pgm.segments import SegmentGraph

    return [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(task.demos, task.candidates)]


def shared_recordings(task):
    """Per LASA word the other words that replay one of its letter recordings (each LASA letter
    instance is one of 7 recordings, translated, no noise added: a word-level fold would still
    train on exact copies of the held-out letters); ``None`` for the other tasks, whose
    demonstrations are generated afresh with their own noise.  The recording of a letter is
    found by comparing the true segment with every recording of its shape up to translation."""
    if task.name != "lasa":
        return None
    import torch

    from pgm.datasets import lasa_shape

    step = int(round(task.dt / 0.01))
    shapes = {n: [d[::step] for d in lasa_shape(n)] for n in task.meta["alphabet"]}
    used = []
    for x, b, lab in zip(task.demos, task.true_boundaries, task.true_labels):
        e = [0] + [int(v) for v in b] + [x.shape[0] - 1]
        mine = set()
        for i, n in enumerate(lab):
            piece = x[e[i]:e[i + 1] + 1] - x[e[i]]
            hit = [j for j, d in enumerate(shapes[n])
                   if d.shape[0] == piece.shape[0] and torch.allclose(d - d[0], piece, atol=1e-9, rtol=0)]
            if len(hit) != 1:
                raise RuntimeError(f"a {n} letter matches {len(hit)} recordings")
            mine.add((n, hit[0]))
        used.append(mine)
    return [[j for j in range(len(used)) if j != i and used[i] & used[j]] for i in range(len(used))]


def _loo(task, graphs, segmentations) -> dict:
    """Both leave-one-out scores on the thesis' folds with the ridge covariances, and (as
    ``loo_*_held``) with the two corrections: folds that also leave out the demonstrations
    sharing a recording with the held-out one (LASA; the thesis' folds elsewhere) and each
    label's weight covariance by Ledoit-Wolf shrinkage."""
    from pgm.inference.probs import leave_one_out_log_likelihood

    exclude = shared_recordings(task)
    out = {}
    for tail, kw in (("", {}), ("_held", {"exclude": exclude, "covariance": "ledoit-wolf"})):
        seg, ev = leave_one_out_log_likelihood(task.demos, graphs, segmentations, score=("segments", "evidence"),
                                               translation_invariant=task.translation_invariant, **kw)
        out[f"loo_segments{tail}"], out[f"loo_evidence{tail}"] = seg, ev
    return out


def run_one(task, method, seed, *, sweeps, svi_steps, quick, svi_phases=6) -> tuple[dict, object]:
    """One fit and its figures (the row of the table) and the result."""
    from pgm.inference.tasks import segment
    from pgm.metrics import ground_truth_scores

    max_iter = 4 if quick else (svi_phases if method == "svi" else 30)
    t0 = time.perf_counter()
    result, graphs = segment(task.demos, task.candidates, method=method, translation_invariant=task.translation_invariant,
                             seed=seed, init=task.init, max_iter=max_iter, svi_steps=svi_steps, sweeps=sweeps)
    seconds = time.perf_counter() - t0
    scores = ground_truth_scores(result, task)
    bits = result.encoding_bits()
    row = {"task": task.name, "method": method, "seed": seed, "n_demos": len(task.demos),
           "K": result.n_primitives, "bits_per_demo": sum(bits) / len(bits),
           "bits_per_obs": sum(bits) / sum(x.shape[0] for x in task.demos),
           **_loo(task, graphs, result.segmentations),
           "boundary_f1": scores.get("boundary_f1", float("nan")), "ari": scores.get("ari", float("nan")),
           "seconds": seconds}
    return row, result


def cell_path(name, method, seed, args) -> Path:
    """The cache file of a cell: named by the task, method, seed and the method's own settings."""
    settings = {k: getattr(args, k) for k in SETTINGS[method]}
    tag = "".join(f"-{k}{v}" for k, v in settings.items()) + ("-quick" if args.quick else "")
    return Path(args.cache) / f"{name}-{method}-seed{seed}{tag}.json"


def fingerprints(name, method, seed, args) -> tuple[str, str]:
    """The fit and leave-one-out fingerprints a cell must carry to be current."""
    data = _task_fingerprint(_task(name, seed, args.quick))
    return _fingerprint(FIT_SOURCES[method], data), _fingerprint(LOO_SOURCES, data)


def cell(name, method, seed, args, log=print) -> dict | None:
    """The cached cell ``{"row", "segmentations", ...}`` of (task, method, seed), fitted (and
    saved) when it is missing or its sources or data changed; with ``--cached-only`` the cached
    cell, current or not, or ``None``."""
    from pgm.io import atomic_write_text

    settings = {k: getattr(args, k) for k in SETTINGS[method]} | {"quick": args.quick}
    path = cell_path(name, method, seed, args)
    saved = json.loads(path.read_text()) if path.exists() and not args.refit else None
    fit_fp, loo_fp = fingerprints(name, method, seed, args)
    same_data = saved is not None and saved.get("data_fingerprint") == _task_fingerprint(_task(name, seed, args.quick))
    if saved is not None and (saved["fit_fingerprint"] == fit_fp or (args.loo_only and same_data)):
        if saved["loo_fingerprint"] != loo_fp and not args.cached_only:
            log(f"[compare] {name} seed {seed}: {method}: LOO scores again (their sources changed)")
            task = _task(name, seed, args.quick)
            saved["row"].update(_loo(task, _graphs(task), saved["segmentations"]))
            saved["loo_fingerprint"] = loo_fp
            atomic_write_text(path, json.dumps(saved))
        return saved
    if args.cached_only or args.loo_only:
        return saved  # a stale cell is shown (and named as such) rather than nothing
    log(f"[compare] {name} seed {seed}: {method} ...")
    task = _task(name, seed, args.quick)
    row, result = run_one(task, method, seed, sweeps=args.sweeps, svi_steps=args.svi_steps, quick=args.quick,
                          svi_phases=args.svi_phases)
    log(f"[compare]   {json.dumps(row)}")
    out = {"row": row, "segmentations": result.segmentations, "n_samples": [x.shape[0] for x in task.demos],
           "truth": _truth(task) if task.true_labels is not None else None, "settings": settings,
           "fit_fingerprint": fit_fp, "loo_fingerprint": loo_fp,
           "data_fingerprint": _task_fingerprint(task), "load": os.getloadavg()[0], "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out))
    return out


_HEAD = ("| K | bits / demo | bits / obs | LOO ℓ̄ (segments) | LOO evidence | LOO ℓ̄, corrected | "
         "LOO evidence, corrected | boundary F1 | ARI | time (s) |\n"
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def _cells(r) -> str:
    nan = float("nan")
    return (f"{r['bits_per_demo']:.1f} | {r['bits_per_obs']:.4f} | {r['loo_segments']:.0f} | {r['loo_evidence']:.0f} | "
            f"{r.get('loo_segments_held', nan):.0f} | {r.get('loo_evidence_held', nan):.0f} | "
            f"{r['boundary_f1']:.3f} | {r['ari']:.3f} | {r['seconds']:.1f} |")


def _table(rows) -> str:
    body = [f"| {r['task']} | {LABELS[r['method']]} | {r['seed']}{' (old)' if r.get('old') else ''} | {r['K']} | {_cells(r)}"
            for r in rows]
    return "\n".join(["| task | method | seed " + _HEAD, *body])


def _means(rows) -> str:
    """Per task and method the mean over seeds (K: mean and range), over the current cells only;
    a method with none shows its old cells, marked "(old)"."""
    groups = {}
    for r in rows:
        groups.setdefault((r["task"], r["method"]), []).append(r)
    lines = ["| task | method | seeds " + _HEAD]
    for (t, m), rs in groups.items():
        current = [r for r in rs if not r.get("old")]
        rs, tag = (current, "") if current else (rs, " (old)")
        mean = {k: sum(r[k] for r in rs) / len(rs) for k in rs[0] if isinstance(rs[0][k], float) and all(k in r for r in rs)}
        ks = [r["K"] for r in rs]
        k = f"{sum(ks) / len(ks):.1f} ({min(ks)}–{max(ks)})" if len(rs) > 1 else f"{ks[0]}"
        lines.append(f"| {t} | {LABELS[m]}{tag} | {len(rs)} | {k} | {_cells(mean)}")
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


def _cached_recovery(args) -> str:
    """:func:`recovery`'s line, fitted again only when the BP-AR-HMM sources changed (or the
    figure is missing)."""
    from pgm.io import atomic_write_text

    path = Path(args.cache) / "bp-ar-hmm-recovery.json"
    fp = _fingerprint(FIT_SOURCES["bp-ar-hmm"])
    if path.exists() and not args.refit and (Path(args.img_dir) / "bp-ar-hmm-recovery.png").exists():
        saved = json.loads(path.read_text())
        if saved["fingerprint"] == fp or args.cached_only:
            return saved["line"]
    if args.cached_only:
        return "Recovery check: not run (`--cached-only` and no cached run)."
    line = recovery(args.img_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"fingerprint": fp, "line": line}))
    return line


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
    import torch

    from pgm.plots import plot_segmentation_comparison
    from pgm.report import replace_section

    if args.quick:
        args.seeds, args.tasks, args.sweeps, args.svi_steps = [0], ["letters"], 8, 5
    load = os.getloadavg()[0]
    torch.set_num_threads(1)  # every method on one thread: times compare, and a loaded machine is not oversubscribed
    rows, figures, missing, stale, stale_loo = [], {}, [], [], []

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    for name in args.tasks:
        for seed in args.seeds:
            for method in args.methods:
                got = cell(name, method, seed, args, log)
                if got is None:
                    missing.append(f"{name} {LABELS[method]} seed {seed}")
                    continue
                fit_fp, loo_fp = fingerprints(name, method, seed, args)
                if got["fit_fingerprint"] != fit_fp:
                    stale.append(f"{name} {LABELS[method]} seed {seed}")
                elif got["loo_fingerprint"] != loo_fp:
                    stale_loo.append(f"{name} {LABELS[method]} seed {seed}")
                rows.append(dict(got["row"], old=got["fit_fingerprint"] != fit_fp))
                if seed == args.seeds[0]:
                    segs, _ = figures.setdefault(name, ({"truth": got["truth"]} if got["truth"] else {},
                                                        got["n_samples"]))
                    segs[LABELS[method]] = got["segmentations"]
    if args.page:
        for name, (segs, lengths) in figures.items():
            plot_segmentation_comparison(segs, Path(args.img_dir) / f"compare-{name}.png", n_samples=lengths,
                                         title=f"{name}: the first demonstrations, seed {args.seeds[0]}")
        cmd = (f"python benchmarks/segmentation_compare.py {'--quick ' if args.quick else ''}--seeds {' '.join(map(str, args.seeds))} "
               f"--tasks {' '.join(args.tasks)} --sweeps {args.sweeps} --svi-steps {args.svi_steps} "
               f"--page {args.page}")
        note = (f"Generated by `{cmd}` ({platform.machine()}, {os.cpu_count()} cores, 1-minute load average "
                f"{load:.1f} when the page was written; each cell's own load is in its cache file), "
                f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.  BP-AR-HMM {args.sweeps} Gibbs sweeps, "
                f"SVI at most {args.svi_steps} Adam steps per phase and {args.svi_phases} phases.  Times are "
                f"wall seconds on one thread; the cells ran at different times under a varying load, so they "
                f"compare roughly, best between the methods of one task and seed."
                + (f"  Not run (time): {', '.join(missing)}." if missing else "")
                + (f"  From an older version of their sources or data (marked \"(old)\"; the means use the "
                   f"current cells where a method has any): {', '.join(stale)}." if stale else "")
                + (f"  Leave-one-out scores from an older version of their sources: {', '.join(stale_loo)}."
                   if stale_loo else ""))
        figs = " ".join(f"![{n}](img/compare-{n}.png)" for n in figures)
        body = "\n\n".join([note, "Means over seeds:", _means(rows), "Every run:", _table(rows),
                             "The first demonstrations of each task, one panel per method (colours are "
                             "per panel):", figs, _cached_recovery(args)])
        replace_section(args.page, "segmentation-comparison", body)
    cases = []
    for name in args.tasks:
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
