"""``pgm induce``: grammar induction from primitive sequences (thesis §4.5, §4.7).

::

    pgm induce --task tictactoe --seed 0 --json
    pgm induce --data turns.txt --prior mdl --seed 1 --json --held-out held.txt
    pgm induce --data turns.txt --method mh --steps 400 --seed 1 --json --plot induce.png
    pgm induce --data turns.txt --library lib.json --categories arm=0-6,hand=7-8 --seed 0

Tasks (:mod:`pgm.sim.tasks`, kind ``induction``): ``tictactoe`` (15 simulated turns, 4 unique
sequences; η_R = 5, 2 productions per rule, η_r = 3; operator weights 1; 8 chains of 400 steps)
and ``toolbox`` (3 simulated sequences of 40 primitives; 9, 2, 2; split/merge weight 1,
chunk/insert 2; 400 steps from the beam-search grammar).  Their sequences are the true labels of
the simulated demonstrations; one ProMP per label gives the categories and connectivity.  With
``--data`` connectivity is unrestricted unless ``--library`` names the terminals.  The default
method is the data-driven search with ``--data`` (docs/induction-search.md), the thesis chain
(``--method mh``) with ``--task``; all run through :func:`pgm.inference.tasks.induce`; ``--plot``
draws :func:`pgm.plots.plot_induction`.  Settings and measurements: docs/induction.md.
"""

from __future__ import annotations

import dataclasses
import math

from ..errors import ConfigError, DataError
from . import add_output_options, add_task_argument
from .induce_json import human, result_dict  # noqa: F401 (the JSON shape and text of pgm induce)


def _parse_categories(text: str | None, n_dof: int) -> dict:
    if not text:
        return {"all": list(range(n_dof))}
    out = {}
    for part in text.split(","):
        if "=" not in part:
            raise ConfigError(f"--categories expects NAME=DOFS[,NAME=DOFS], got {part!r}")
        name, spec = part.split("=", 1)
        dofs = []
        for item in spec.split("+"):
            try:
                lo, _, hi = item.partition("-")
                a, b = int(lo), int(hi or lo)
            except ValueError:
                raise ConfigError(f"--categories: cannot read DoFs {spec!r}") from None
            if not 0 <= a <= b < n_dof:  # checked before expanding (0-1000000000 exhausted memory)
                raise ConfigError(f"--categories: DoFs {item!r} are not within 0..{n_dof - 1}")
            dofs.extend(range(a, b + 1))
        out[name.strip()] = dofs
    return out


def _parse_weights(text: str | None):
    if not text:
        return None
    out = {}
    for part in text.split(","):
        try:
            op, w = part.split("=")
            out[op.strip()] = float(w)
        except ValueError:
            raise ConfigError(f"--weights expects op=w[,op=w], got {part!r}") from None
    return out


def register(sub):
    from pgm.inference.tasks import INDUCTION_INITS, INDUCTION_METHODS

    p = sub.add_parser("induce", help="induce a PCFG from primitive sequences (search or MH over grammar space)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="F.txt", help="sequences file: one demonstration per line")
    add_task_argument(src, "induction")
    p.add_argument("--prior", default="grammar-poisson",
                   choices=("grammar-poisson", "mdl", "poisson-mdl", "avg-poisson"))
    p.add_argument("--steps", type=int, default=None, help="with --method search: MH polish steps (default 60); "
                   "with mh: MH steps (task default, else 400); with mcts: tree iterations (default 30)")
    p.add_argument("--method", default=None, choices=INDUCTION_METHODS, help="search (default with --data: "
                   "data-driven rewrites, then --steps MH polish steps), mh (the thesis chain; default with "
                   "--task, --chains or --init), beam (baseline) or mcts (tree search over the rewrites)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="with --method mcts: stop after this many seconds (alone: no iteration bound)")
    p.add_argument("--held-out", metavar="F.txt", help="left-out sequences: report their log-likelihood")
    p.add_argument("--library", metavar="L.json", default=None,
                   help="with --data: a primitive library (names = terminals) restricting connectivity")
    p.add_argument("--out-grammar", metavar="G.txt", default=None, help="write the reported grammar (text format)")
    p.add_argument("--categories", default=None, metavar="arm=0-6,hand=7+8",
                   help="with --library: DoF sets of the primitive categories (default: one category)")
    p.add_argument("--eta-rules", type=float, default=None, help="η_R, desired number of rule sets")
    p.add_argument("--eta-productions", type=float, default=None, help="desired productions per rule")
    p.add_argument("--eta-length", type=float, default=None, help="η_r, desired production length")
    p.add_argument("--weights", default=None, metavar="merge=1,split=1,chunk=2,insert=2",
                   help="operator weights η_op")
    p.add_argument("--t0", type=float, default=0.3, help="initial temperature (default 0.3)")
    p.add_argument("--t-end", type=float, default=0.02, help="final temperature (geometric decay, default 0.02)")
    p.add_argument("--beam-width", type=int, default=3)
    p.add_argument("--chains", type=int, default=None,
                   help="independent MH chains of --steps steps each (task default, else 1)")
    p.add_argument("--init", default=None, choices=INDUCTION_INITS,
                   help="MH's initial grammar: lgg (GR 4.6) or beam (the beam-search result); task default, else lgg")
    p.add_argument("--occam-window", type=float, default=1.0,
                   help="report the smallest (MDL) grammar within this many nats of the best posterior "
                        "(default 1; 0 = the MAP grammar)")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def _setup(args):
    """The induction task (registry or ``--data``/``--library``) and its connectivity."""
    from pgm.connectivity import UNRESTRICTED
    from pgm.sim.tasks import induction_task, load_induction_task

    if args.task:
        task = load_induction_task(args.task, seed=args.seed)
        return task, task.primitive_connectivity.connectivity if task.primitive_connectivity else UNRESTRICTED
    from pgm.io import load_sequences

    seqs = load_sequences(args.data)
    if not args.library:
        return induction_task(seqs), UNRESTRICTED
    from pgm.connectivity import primitive_connectivity
    from pgm.io import load_library

    lib = load_library(args.library)
    if lib.names is None:
        raise DataError(f"{args.library}: the library has no primitive names to match the terminals")
    from pgm.inference.pipeline import check_sequences
    from pgm.io import load_library_categories

    check_sequences(seqs, lib, args.data)
    cats = _parse_categories(args.categories, lib.n_dof) if args.categories else load_library_categories(args.library)
    pc = primitive_connectivity(lib, seqs, cats or _parse_categories(None, lib.n_dof))
    return induction_task(seqs, pc), pc.connectivity


def _check(args) -> None:
    for name in ("eta_rules", "eta_productions", "eta_length"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name.replace('_', '-')} must be positive")
    if not (math.isfinite(args.t0) and math.isfinite(args.t_end) and args.t0 > 0 and args.t_end > 0):
        raise ConfigError(f"--t0 and --t-end must be positive finite temperatures, got {args.t0} and {args.t_end}")
    if args.steps is not None and args.steps < (1 if args.method == "mcts" else 0):
        raise ConfigError("--steps must be >= 1 with --method mcts (tree iterations)" if args.method == "mcts"
                          else "--steps must be >= 0")
    if args.method != "mh" and (args.chains is not None or args.init is not None):
        raise ConfigError(f"--chains and --init set up the thesis chain: add --method mh (got --method {args.method})")
    if args.beam_width < 1:
        raise ConfigError("--beam-width must be >= 1")
    if args.chains is not None and args.chains < 1:
        raise ConfigError("--chains must be >= 1")
    if not (math.isfinite(args.occam_window) and args.occam_window >= 0):
        raise ConfigError("--occam-window must be >= 0")
    if args.time_limit is not None and (args.method != "mcts" or not (math.isfinite(args.time_limit)
                                                                        and args.time_limit > 0)):
        raise ConfigError(f"--time-limit takes positive seconds and only goes with --method mcts, "
                          f"got {args.time_limit} with --method {args.method}")


def run(args) -> dict:
    from pgm.inference.tasks import held_out_scores, induce
    from pgm.io import load_sequences

    chain = args.task or args.chains is not None or args.init is not None   # the defaults --help states
    args.method = args.method or ("mh" if chain else "search")
    _check(args)
    weights = _parse_weights(args.weights)
    if weights is not None:
        from pgm.inference.operators import ProposalSpace

        ProposalSpace(weights)  # validates the operator names and weights
    task, conn = _setup(args)
    held_out = load_sequences(args.held_out) if args.held_out else None  # a bad file fails before the search
    from ..budget import check, induction_bytes

    check(induction_bytes(task.sequences), f"inducing a grammar from sequences of up to {max(map(len, task.sequences))} symbols",
          "split long sequences")
    task = dataclasses.replace(task, **{name: getattr(args, name) for name in ("eta_rules", "eta_productions",
                                                                              "eta_length")
                                        if getattr(args, name) is not None})
    result, _ = induce(task, conn, prior=args.prior, steps=args.steps, method=args.method, seed=args.seed,
                       t0=args.t0, t_end=args.t_end, beam_width=args.beam_width,
                       weights=weights, chains=args.chains, occam_window=args.occam_window, init=args.init,
                       time_limit=args.time_limit)
    if args.plot:
        _plot(result, task, args.plot)
    out = result_dict(result, args.prior, task)
    out["init"] = (args.init or task.init) if args.method == "mh" else None
    if args.out_grammar:
        from pgm.io import save_grammar

        save_grammar(args.out_grammar, result.grammar)
        out["files"] = {"grammar": args.out_grammar}
    return out if held_out is None else {**out, **held_out_scores(result.grammar, held_out)}


def _plot(result, task, path) -> None:
    from pgm.inference.tasks import posterior_traces

    from ..plots import plot_induction

    plot_induction(posterior_traces(result, task), path, grammar_text=result.grammar.pretty(),
                   title=f"reported grammar ({task.name}, {result.method}, step {result.best_step})")


def demo_stage(ctx) -> dict:
    """Induction on the tic-tac-toe turns labelled from the simulated demonstrations (or from the
    segmentation stage's labels when it segmented tic-tac-toe)."""
    from pgm.connectivity import UNRESTRICTED, plot_connectivity, primitive_connectivity
    from pgm.inference.tasks import induce
    from pgm.sim.tasks import load_induction_task

    task = load_induction_task("tictactoe", seed=ctx.seed)
    seg = ctx.shared.get("segmentation") or {}
    source = "true labels of the simulated demonstrations"
    if seg.get("task") == "tictactoe" and seg.get("sequences"):
        seqs = [tuple(s) for s in seg["sequences"]]
        source = "segmentation labels (pgm segment stage)"
        try:
            pc = primitive_connectivity(seg["library"], seqs, {"arm": list(range(7)), "hand": [7, 8]})
        except (DataError, TypeError, AttributeError):
            pc = None
        task = dataclasses.replace(task, sequences=seqs, primitive_connectivity=pc)
    steps = 150 if ctx.quick else task.steps
    pc = task.primitive_connectivity
    result, _ = induce(task, pc.connectivity if pc is not None else UNRESTRICTED, steps=steps, seed=ctx.seed,
                       chains=2 if ctx.quick else None)
    _plot(result, task, ctx.path("induction_tictactoe.png"))
    if pc is not None:
        plot_connectivity(pc, ctx.path("induction_connectivity.png"), category="arm")
    ctx.shared["induced_grammar"] = result.grammar
    return {"sequences": source, "n_sequences": len(task.sequences), "steps": steps,
            "accepted": result.accepted, "best_step": result.best_step,
            "log_posterior": round(result.log_posterior, 4), "grammar": result.grammar.pretty(),
            "epsilon_overlap": round(pc.epsilon, 3) if pc is not None else None}
