"""``pgm segment``: segment demonstrations into a primitive library (ProbS, thesis ch. 3).

    pgm segment (--data F.npz | --task NAME) [--translation-invariant] [--heuristic H]
                [--method probs|em-gmm|svi] --seed S --json [--plot P.png]

``--data`` reads ``demo_000, ...`` (T×D) and optional ``candidates_000, ...``; without candidates
the heuristic finds them (``--heuristic NAME[:key=value,...]``, e.g.
``curvature:threshold=2,dt=0.01``; default ``velocity-extrema:min_gap=3``).  ``--task`` uses a
built-in task with ground truth (``letters``, ``chair``, ``lasa``, ``table-tennis``).

JSON: ``n_primitives``, ``demos`` [{``segments``: [[start, stop, primitive], ...]}] (half-open
time indices), ``encoding_bits`` (per demo), ``log_likelihood`` (Σ log p(τ | Θ)),
``iterations``, ``method``, ``objective`` (tempered evidence), ``start`` and ``alternatives``
(the runs of ``--init auto``), ``active_transitions`` (per demo), ``n_candidates`` (per demo),
``history``; with ground truth also ``boundary_f1``, ``boundary_precision``, ``boundary_recall``
(tolerance ``boundary_tolerance`` samples) and ``ari`` (per-sample labels).

``--plot`` draws the first demonstrations coloured by primitive and every primitive as mean ± 2
standard deviations (Figures 3.8–3.12).  This module also provides the segmentation stage of
``pgm demo`` (ProbS against the EM-GMM baseline on the letters task).
"""

from __future__ import annotations

from . import add_output_options

DEFAULT_HEURISTIC = "velocity-extrema:min_gap=3"


def register(sub):
    p = sub.add_parser("segment", help="segment demonstrations and learn a primitive library (ProbS)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="F.npz", help="demonstrations (demo_000, ...; optional candidates_000, ...)")
    src.add_argument("--task", metavar="NAME", help="built-in task: letters, chair, lasa, table-tennis")
    p.add_argument("--translation-invariant", action="store_true",
                   help="compare segments up to translation (on by default for letters and lasa)")
    p.add_argument("--heuristic", metavar="H", default=None,
                   help=f"candidate heuristic NAME[:key=value,...] when no candidates are given "
                        f"(default {DEFAULT_HEURISTIC}); with --task it replaces the task's candidates")
    p.add_argument("--method", default="probs", choices=("probs", "em-gmm", "svi"), help="inference algorithm")
    p.add_argument("--n-basis", type=int, default=None, metavar="B", help="basis functions per segment (default 15)")
    p.add_argument("--temperature", type=float, default=None, metavar="K",
                   help="E-step likelihood temperature (default: derived from the data, see inference.probs)")
    p.add_argument("--transition-prob", type=float, default=0.2, metavar="P",
                   help="prior probability p_c that a candidate is a transition (eq. 3.8)")
    p.add_argument("--max-iter", type=int, default=30, metavar="N", help="maximum ProbS iterations")
    p.add_argument("--init", default=None, choices=("auto", "prior", "annealed", "over-segmentation", "rests"),
                   help="ProbS start (default: the task's, else auto = the best of the prior, annealed and "
                        "over-segmentation runs by the tempered evidence; rests for one fixed sequence of phases)")
    p.add_argument("--words", default=None, metavar="W,W,...", help="letters task: the words to write")
    p.add_argument("--tolerance", type=int, default=None, metavar="N",
                   help="boundary tolerance in samples for boundary_f1 (default: the task's, 3 for "
                        "letters, chair and lasa, 10 for table-tennis)")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def parse_heuristic(text: str) -> tuple[str, dict]:
    """``"name:key=value,key=value"`` -> ``(name, params)`` (numbers parsed, lists by ``+``)."""
    from ..errors import ConfigError

    name, _, rest = text.partition(":")
    params = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"heuristic parameter {item!r} must look like key=value")
        params[key.strip()] = _number(value.strip())
    return name.strip(), params


def _number(v: str):
    if "+" in v:
        return [_number(p) for p in v.split("+")]
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def _inputs(args):
    """Demonstrations, candidates, translation flag and the task (or None) from the arguments."""
    from ..errors import ConfigError, DataError
    from ..segments import find_candidates

    task = None
    if args.data:
        from ..io import load_demos

        demos, candidates = load_demos(args.data)
        ti = bool(args.translation_invariant)
    else:
        from pgm.sim.tasks import load_task

        kwargs = {}
        if args.words:
            if args.task != "letters":
                raise ConfigError("--words only applies to --task letters")
            kwargs["words"] = [w.strip() for w in args.words.split(",") if w.strip()]
        task = load_task(args.task, seed=args.seed, **kwargs)
        if task.candidates is None and args.heuristic is None and task.heuristic:
            task = task.with_candidates()
        demos, candidates = task.demos, task.candidates
        ti = bool(args.translation_invariant or task.translation_invariant)
    if args.heuristic is not None or candidates is None:
        name, params = parse_heuristic(args.heuristic or DEFAULT_HEURISTIC)
        candidates = [find_candidates(x, name, **params) for x in demos]
    for i, x in enumerate(demos):
        if x.shape[0] < 4:
            raise DataError(f"demonstration {i} has only {x.shape[0]} samples; segmentation needs at least 4")
    return demos, candidates, ti, task


def segment(demos, candidates, *, method="probs", translation_invariant=False, seed=0, n_basis=None,
            temperature=None, transition_prob=0.2, max_iter=30, init="auto"):
    """Run ProbS (or a baseline) on demonstrations with candidates; returns (result, graphs)."""
    import torch

    from pgm.inference.probs import ProbS
    from ..segments import SegmentGraph

    torch.manual_seed(seed)
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=transition_prob) for x, c in zip(demos, candidates)]
    kw = {}
    if n_basis is not None:
        kw["n_basis"] = n_basis
    if temperature is not None:
        kw["temperature"] = temperature
    algo = ProbS(method, translation_invariant=translation_invariant, max_iter=max_iter, seed=seed, init=init, **kw)
    return algo.fit(demos, graphs), graphs


def ground_truth_scores(result, task, tolerance=None) -> dict:
    """Boundary precision/recall/F1 and the ARI of per-sample labels against a task's truth
    (``tolerance`` in samples, default the task's)."""
    from ..metrics import adjusted_rand_index, boundary_scores, sample_labels

    out = {}
    if task is None or task.true_boundaries is None:
        return out
    if tolerance is None:
        tolerance = task.tolerance
    sc = boundary_scores(result.boundaries(), [b.tolist() for b in task.true_boundaries], tolerance)
    out.update(boundary_f1=sc["f1"], boundary_precision=sc["precision"], boundary_recall=sc["recall"],
               boundary_tolerance=tolerance)
    if task.true_labels is not None:
        truth, pred = [], []
        for seg, x, b, lab in zip(result.segmentations, task.demos, task.true_boundaries, task.true_labels):
            T = x.shape[0]
            edges = [0] + [int(v) for v in b] + [T]
            for i, name in enumerate(lab):
                truth += [name] * (edges[i + 1] - edges[i])
            pred += sample_labels(seg, T).tolist()
        out["ari"] = adjusted_rand_index(truth, pred)
    return out


def run(args) -> dict:
    from ..errors import ConfigError

    if args.max_iter < 1:
        raise ConfigError("--max-iter must be at least 1")
    if not 0.0 < args.transition_prob < 1.0:
        raise ConfigError("--transition-prob must lie strictly between 0 and 1")
    if args.temperature is not None and not args.temperature >= 1.0:
        raise ConfigError("--temperature must be >= 1")
    if args.tolerance is not None and args.tolerance < 0:
        raise ConfigError("--tolerance must be a non-negative number of samples")
    demos, candidates, ti, task = _inputs(args)
    result, graphs = segment(demos, candidates, method=args.method, translation_invariant=ti, seed=args.seed,
                             n_basis=args.n_basis, temperature=args.temperature,
                             transition_prob=args.transition_prob, max_iter=args.max_iter,
                             init=args.init or (task.init if task is not None else "auto"))
    out = {
        "n_primitives": result.n_primitives,
        "demos": [{"segments": [[int(s), int(e), int(k)] for s, e, k in seg]} for seg in result.segmentations],
        "encoding_bits": result.encoding_bits(),
        "log_likelihood": result.log_likelihood,
        "iterations": result.n_iter,
        "method": result.method,
        "converged": result.converged,
        "objective": result.objective,
        "start": result.start,
        "alternatives": list(result.alternatives),
        "translation_invariant": ti,
        "active_transitions": [len(seg) - 1 for seg in result.segmentations],
        "n_candidates": [int(c.numel()) for c in candidates],
        "history": result.history,
    }
    if task is not None:
        out["task"] = task.name
        out.update(ground_truth_scores(result, task, args.tolerance))
    if args.plot:
        plot_segmentation(demos, result, args.plot, dof_names=task.dof_names if task else ())
        if task is not None and task.name == "table-tennis":
            from pgm.sim.table_tennis import plot_cartesian

            plot_cartesian(_segments_by_label(demos, result), _sibling(args.plot, "cartesian"), demos=demos)
    return out


def _sibling(path, tag):
    from pathlib import Path

    p = Path(path)
    return str(p.with_name(f"{p.stem}-{tag}{p.suffix or '.png'}"))


def _segments_by_label(demos, result) -> dict:
    out = {}
    for x, seg in zip(demos, result.segmentations):
        for s, e, k in seg:
            out.setdefault(result.library.name(k), []).append(x[s:e])
    return out


def plot_segmentation(demos, result, path, *, dof_names=(), n_demos: int = 4, title: str | None = None) -> None:
    """Demonstrations coloured by primitive and each primitive's mean ± 2 std (Figs. 3.8–3.12)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from ..io import atomic_write_bytes

    lib = result.library
    K = len(lib)
    D = lib.n_dof
    colours = plt.get_cmap("tab10" if K <= 10 else "tab20")
    nd = min(n_demos, len(demos))
    ncols = max(nd, min(K, 6))
    krows = -(-K // ncols)
    fig, axes = plt.subplots(1 + krows, ncols, figsize=(3.2 * ncols, 2.8 * (1 + krows)), squeeze=False)
    dims = list(range(min(D, 3)))
    for i in range(ncols):
        ax = axes[0, i]
        if i >= nd:
            ax.axis("off")
            continue
        x = demos[i]
        for s, e, k in result.segmentations[i]:
            e2 = min(e + 1, x.shape[0])
            if D == 2:
                ax.plot(x[s:e2, 0], x[s:e2, 1], color=colours(k % colours.N), lw=2)
            else:
                for d in dims:
                    ax.plot(range(s, e2), x[s:e2, d], color=colours(k % colours.N), lw=1.5)
            if s > 0:
                ax.plot(*(x[s, :2] if D == 2 else (s, x[s, 0])), "k|" if D != 2 else "k.", ms=8)
        ax.set_title(f"demo {i}: {len(result.segmentations[i])} segments", fontsize=9)
        if D == 2:
            ax.set_aspect("equal", adjustable="datalim")
    z = torch.linspace(0, 1, 100, dtype=torch.float64)
    for k in range(krows * ncols):
        ax = axes[1 + k // ncols, k % ncols]
        if k >= K:
            ax.axis("off")
            continue
        p = lib[k]
        m = p.mean_at(z)
        sd = p.cov_at(z).diagonal(dim1=-2, dim2=-1).sqrt()
        c = colours(k % colours.N)
        if D == 2:
            ax.plot(m[:, 0], m[:, 1], color=c, lw=2)
            ax.fill_betweenx(m[:, 1], m[:, 0] - 2 * sd[:, 0], m[:, 0] + 2 * sd[:, 0], color=c, alpha=0.2)
            ax.fill_between(m[:, 0], m[:, 1] - 2 * sd[:, 1], m[:, 1] + 2 * sd[:, 1], color=c, alpha=0.2)
            ax.plot(m[0, 0], m[0, 1], "ko", ms=3)
            ax.set_aspect("equal", adjustable="datalim")
        else:
            for d in dims:
                ax.plot(z, m[:, d], color=c, lw=1.5)
                ax.fill_between(z, m[:, d] - 2 * sd[:, d], m[:, d] + 2 * sd[:, d], color=c, alpha=0.2)
            ax.set_xlabel("phase")
        ax.set_title(f"primitive {lib.name(k)} (λ={float(lib.weights[k]):.2f})", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def human(result: dict) -> str:
    lines = [f"{result['n_primitives']} primitives, {result['iterations']} iterations ({result['method']}), "
             f"log-likelihood {result['log_likelihood']:.1f}"]
    bits = result["encoding_bits"]
    lines.append(f"encoding: {sum(bits) / len(bits):.1f} bits per demonstration; "
                 f"active transitions {sum(result['active_transitions']) / len(bits):.1f} "
                 f"of {sum(result['n_candidates']) / len(bits):.1f} candidates")
    if "boundary_f1" in result:
        lines.append(f"boundary F1 {result['boundary_f1']:.3f} (±{result['boundary_tolerance']} samples), "
                     f"ARI {result.get('ari', float('nan')):.3f}")
    for i, d in enumerate(result["demos"][:10]):
        lines.append(f"  demo {i}: " + " ".join(f"[{s},{e})→{k}" for s, e, k in d["segments"]))
    return "\n".join(lines)


def _plot_history(results: dict, path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_write_bytes

    fig, axes = plt.subplots(1, 3, figsize=(12, 3))
    for name, res in results.items():
        it = [h["iteration"] for h in res.history]
        axes[0].plot(it, [h["active_transitions"] for h in res.history], "o-", label=name)
        axes[1].plot(it, [h["n_primitives"] for h in res.history], "o-", label=name)
        axes[2].plot(it, [h["log_likelihood"] for h in res.history], "o-", label=name)
    for ax, title in zip(axes, ("active transitions per demo", "primitives K", "Σ log p(τ | Θ)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("iteration")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def demo_stage(ctx) -> dict:
    """ProbS against the EM-GMM baseline on the letters task (thesis §3.4.1, Figs. 3.7–3.10)."""
    from pgm.sim.letters import WORDS
    from pgm.sim.tasks import load_task

    words = WORDS[::3] if ctx.quick else WORDS
    task = load_task("letters", seed=ctx.seed, words=words)
    out, results = {}, {}
    for method in ("em-gmm", "probs"):
        res, graphs = segment(task.demos, task.candidates, method=method, translation_invariant=True, seed=ctx.seed,
                              max_iter=8 if ctx.quick else 30)
        results[method] = res
        bits = res.encoding_bits()
        scores = ground_truth_scores(res, task)
        out[method] = {"n_primitives": res.n_primitives, "iterations": res.n_iter,
                       "mean_encoding_bits": sum(bits) / len(bits),
                       "active_transitions": sum(len(s) - 1 for s in res.segmentations) / len(bits),
                       "boundary_f1": round(scores["boundary_f1"], 3), "ari": round(scores["ari"], 3),
                       "log_likelihood": round(res.log_likelihood, 1)}
    plot_segmentation(task.demos, results["probs"], ctx.path("segmentation-letters.png"),
                      title="ProbS on the letters task")
    _plot_history(results, ctx.path("segmentation-history.png"))
    best = results["probs"]
    ctx.shared["segmentation"] = {
        "library": best.library,
        "sequences": [tuple(best.library.name(k) for _, _, k in seg) for seg in best.segmentations],
        "task": "letters",
    }
    out["words"] = len(words)
    out["candidates_per_word"] = sum(int(c.numel()) for c in task.candidates) / len(words)
    return out
