"""``pgm segment``: segment demonstrations into a primitive library (ProbS, thesis ch. 3).

    pgm segment (--data F.npz | --task NAME) [--translation-invariant] [--heuristic H]
                [--method probs|em-gmm|svi|bp-ar-hmm] --seed S --json [--plot P.png]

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
standard deviations (Figures 3.8–3.12, :func:`pgm.plots.plot_segmentation`).  The work is
:func:`pgm.inference.tasks.segment`; the tasks come from :mod:`pgm.sim.tasks`, the scores from
:func:`pgm.metrics.ground_truth_scores`.  This module also provides the segmentation stage of
``pgm demo`` (ProbS against the EM-GMM baseline on the letters task).
"""

from __future__ import annotations

from . import add_output_options, add_task_argument

DEFAULT_HEURISTIC = "velocity-extrema:min_gap=3"


def register(sub):
    p = sub.add_parser("segment", help="segment demonstrations and learn a primitive library (ProbS)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="F.npz", help="demonstrations (demo_000, ...; optional candidates_000, ...)")
    add_task_argument(src, "segmentation")
    p.add_argument("--translation-invariant", action="store_true",
                   help="compare segments up to translation (on by default for letters and lasa)")
    p.add_argument("--heuristic", metavar="H", default=None,
                   help=f"candidate heuristic NAME[:key=value,...] when no candidates are given "
                        f"(default {DEFAULT_HEURISTIC}); with --task it replaces the task's candidates")
    p.add_argument("--method", default="probs", choices=("probs", "em-gmm", "svi", "bp-ar-hmm"),
                   help="inference algorithm (bp-ar-hmm: the beta-process AR-HMM comparator, no candidates)")
    p.add_argument("--svi-steps", type=int, default=None, metavar="N", help="svi: Adam steps per phase (default 150)")
    p.add_argument("--sweeps", type=int, default=None, metavar="N", help="bp-ar-hmm: Gibbs sweeps (default 100)")
    p.add_argument("--n-basis", type=int, default=None, metavar="B", help="basis functions per segment (default 15)")
    p.add_argument("--temperature", type=float, default=None, metavar="K",
                   help="E-step likelihood temperature (default: derived from the data, see inference.probs)")
    p.add_argument("--transition-prob", type=float, default=0.2, metavar="P",
                   help="prior probability p_c that a candidate is a transition (eq. 3.8)")
    p.add_argument("--max-iter", type=int, default=30, metavar="N", help="maximum ProbS iterations")
    p.add_argument("--max-span", type=int, default=None, metavar="N",
                   help="longest segment in samples (bounds the E-step's cost and memory)")
    p.add_argument("--max-skip", type=int, default=None, metavar="N",
                   help="most candidates one segment may skip (0: the over-segmentation only)")
    p.add_argument("--init", default=None, choices=("auto", "prior", "annealed", "over-segmentation", "rests"),
                   help="ProbS start (default: the task's, else auto = the best of the prior, annealed and "
                        "over-segmentation runs by the tempered evidence; rests for one fixed sequence of phases)")
    p.add_argument("--words", default=None, metavar="W,W,...", help="letters task: the words to write")
    p.add_argument("--tolerance", type=int, default=None, metavar="N",
                   help="boundary tolerance in samples for boundary_f1 (default: the task's, 3 for "
                        "letters, chair and lasa, 10 for table-tennis)")
    p.add_argument("--out-library", metavar="L.json", help="write the named library (JSON + sibling .npz)")
    p.add_argument("--out-sequences", metavar="S.txt", help="write one line of primitive names per demonstration")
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
        from pgm.sim.tasks import load_data_task

        demos, candidates, task = load_data_task(args.data, find_candidates=args.heuristic is None)
        ti = bool(args.translation_invariant or (task is not None and task.translation_invariant))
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


def _check(args) -> None:
    from ..errors import ConfigError

    if args.max_iter < 1:
        raise ConfigError("--max-iter must be at least 1")
    for flag, v in (("--svi-steps", args.svi_steps), ("--sweeps", args.sweeps)):
        if v is not None and v < 1:
            raise ConfigError(f"{flag} must be at least 1")
    if not 0.0 < args.transition_prob < 1.0:
        raise ConfigError("--transition-prob must lie strictly between 0 and 1")
    if args.temperature is not None and not args.temperature >= 1.0:
        raise ConfigError("--temperature must be >= 1")
    if args.tolerance is not None and args.tolerance < 0:
        raise ConfigError("--tolerance must be a non-negative number of samples")
    if args.max_span is not None and args.max_span < 1:
        raise ConfigError("--max-span must be a positive number of samples")
    if args.max_skip is not None and args.max_skip < 0:
        raise ConfigError("--max-skip must be a non-negative number of candidates")


def run(args) -> dict:
    from pgm.inference.pipeline import task_probs_settings, write_segmentation_files
    from pgm.inference.tasks import segment

    from ..metrics import ground_truth_scores

    _check(args)
    demos, candidates, ti, task = _inputs(args)
    vars(args).update(task_probs_settings(task, vars(args)))
    from ..budget import check, segmentation_bytes

    check(segmentation_bytes(demos, candidates, args.max_span, args.max_skip),
          f"segmenting with {sum(len(c) for c in candidates)} candidates", "use fewer candidates, --max-span or --max-skip")
    result, _ = segment(demos, candidates, method=args.method, translation_invariant=ti, seed=args.seed,
                        n_basis=args.n_basis, temperature=args.temperature, transition_prob=args.transition_prob,
                        max_iter=args.max_iter, init=args.init or (task.init if task is not None else "auto"),
                        max_span=args.max_span, max_skip=args.max_skip, svi_steps=args.svi_steps, sweeps=args.sweeps)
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
        "history": [r.to_dict() for r in result.history],
    }
    if task is not None:
        out["task"] = task.name
        out.update(ground_truth_scores(result, task, args.tolerance))
    if args.plot:
        _plot(args.plot, demos, result, task)
    out.update(write_segmentation_files(result, task, demos, ti, args.out_library, args.out_sequences))
    return out


def _plot(path, demos, result, task) -> None:
    from pathlib import Path

    from pgm.inference.tasks import segments_by_primitive

    from ..plots import plot_segmentation

    plot_segmentation(demos, result, path, dof_names=task.dof_names if task else ())
    if task is not None and task.name == "table-tennis":
        from pgm.sim.table_tennis import plot_cartesian

        p = Path(path)
        plot_cartesian(segments_by_primitive(demos, result), str(p.with_name(f"{p.stem}-cartesian{p.suffix or '.png'}")),
                       demos=demos)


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


def demo_stage(ctx) -> dict:
    """ProbS against the EM-GMM baseline on the letters task (thesis §3.4.1, Figs. 3.7–3.10)."""
    from pgm.inference.tasks import segment, segmentation_figures
    from pgm.sim.letters import WORDS
    from pgm.sim.tasks import load_task

    from ..plots import plot_segmentation, plot_segmentation_history

    words = WORDS[::3] if ctx.quick else WORDS
    task = load_task("letters", seed=ctx.seed, words=words)
    out, results = {}, {}
    for method in ("em-gmm", "probs"):
        results[method], _ = segment(task.demos, task.candidates, method=method, translation_invariant=True,
                                     seed=ctx.seed, max_iter=8 if ctx.quick else 30)
        out[method] = segmentation_figures(results[method], task)
    plot_segmentation(task.demos, results["probs"], ctx.path("segmentation-letters.png"),
                      title="ProbS on the letters task")
    plot_segmentation_history(results, ctx.path("segmentation-history.png"))
    best = results["probs"]
    ctx.shared["segmentation"] = {
        "library": best.library,
        "sequences": [tuple(best.library.name(k) for _, _, k in seg) for seg in best.segmentations],
        "task": "letters",
    }
    out["words"] = len(words)
    out["candidates_per_word"] = sum(int(c.numel()) for c in task.candidates) / len(words)
    return out
