"""``pgm induce``: grammar induction from primitive sequences (thesis §4.5, §4.7).

::

    pgm induce --task tictactoe --seed 0 --json
    pgm induce --data turns.txt --prior grammar-poisson --steps 400 --seed 1 --json --plot induce.png
    pgm induce --data turns.txt --library lib.json --categories arm=0-6,hand=7-8 --seed 0

Tasks: ``tictactoe`` (15 simulated turns, 4 unique sequences; η_R = 5, 2 productions per rule,
η_r = 3; operator weights 1; 400 steps) and ``toolbox`` (3 simulated sequences of 40 primitives;
9, 2, 2; split/merge weight 1, chunk/insert 2; 400 steps).  Their sequences are the true labels of
the simulated demonstrations (:func:`sim.demos.make_demos`); one ProMP per label gives the
categories and connectivity.  With ``--data`` connectivity is unrestricted unless ``--library``
is given (primitive names must match the terminals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..errors import ConfigError, DataError
from . import add_output_options

METHODS = ("mh", "beam")
INITS = ("lgg", "beam")


@dataclass
class InductionTask:
    """Sequences, connectivity and the search settings of a built-in induction task."""

    name: str
    sequences: list
    eta_rules: float
    eta_productions: float
    eta_length: float
    weights: dict
    steps: int
    primitive_connectivity: object = None
    extra: dict = field(default_factory=dict)
    chains: int = 1
    init: str = "lgg"


TASK_SETTINGS = {
    # tictactoe: 8 independent chains of 400 steps (one score cache): the posterior is flat around
    # its non-generalising mode, and one chain visits a small grammar of GR 4.7's fit in 3 of 8 seeds
    # (8 chains: 6 of 8; docs/readme/induction.md)
    "tictactoe": dict(eta_rules=5.0, eta_productions=2.0, eta_length=3.0,
                      weights={"merge": 1.0, "split": 1.0, "chunk": 1.0, "insert": 1.0}, steps=400, chains=8),
    # toolbox: MH starts from the beam-search grammar (the plain chain from GR 4.6, init="lgg",
    # does not abstract the board and screw turns in 400 steps; docs/readme/induction.md)
    "toolbox": dict(eta_rules=9.0, eta_productions=2.0, eta_length=2.0,
                    weights={"merge": 1.0, "split": 1.0, "chunk": 2.0, "insert": 2.0}, steps=400, init="beam"),
}


def load_induction_task(name: str, seed: int = 0, *, connectivity: bool = True) -> InductionTask:
    """A built-in task: simulated demonstrations → true label sequences (+ ProMP connectivity)."""
    if name not in TASK_SETTINGS:
        raise ConfigError(f"unknown induction task {name!r} (known: {', '.join(TASK_SETTINGS)})")
    from pgm.sim.demos import make_demos, segments_by_label, sequences

    demos = make_demos(name, seed=seed)
    seqs = sequences(demos)
    pc = None
    if connectivity:
        pc = library_connectivity(segments_by_label(demos), seqs, demos.meta["categories"])
    return InductionTask(name, seqs, primitive_connectivity=pc, **TASK_SETTINGS[name])


def library_connectivity(segments: dict, sequences, categories, n_basis: int = 8):
    """Fit one ProMP per label and compute categories and connectivity (§4.3–4.4)."""
    from pgm.connectivity import primitive_connectivity
    from pgm.promp import Library, ProMP

    names = tuple(sorted(segments))
    lib = Library(tuple(ProMP.fit(segments[n], n_basis=n_basis) for n in names), names=names)
    return primitive_connectivity(lib, sequences, categories)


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
                if "-" in item:
                    a, b = item.split("-", 1)
                    dofs.extend(range(int(a), int(b) + 1))
                else:
                    dofs.append(int(item))
            except ValueError:
                raise ConfigError(f"--categories: cannot read DoFs {spec!r}") from None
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
    p = sub.add_parser("induce", help="induce a PCFG from primitive sequences (MH over grammar space)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="F.txt", help="sequences file: one demonstration per line")
    src.add_argument("--task", metavar="NAME", help=f"built-in task ({', '.join(TASK_SETTINGS)})")
    p.add_argument("--prior", default="grammar-poisson",
                   choices=("grammar-poisson", "mdl", "poisson-mdl", "avg-poisson"))
    p.add_argument("--steps", type=int, default=None, help="MH steps (task default, else 400)")
    p.add_argument("--method", default="mh", choices=METHODS, help="mh (default) or beam (baseline)")
    p.add_argument("--library", metavar="L.json", default=None,
                   help="with --data: a primitive library (names = terminals) restricting connectivity")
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
    p.add_argument("--init", default=None, choices=INITS,
                   help="MH's initial grammar: lgg (GR 4.6) or beam (the beam-search result); task default, else lgg")
    p.add_argument("--occam-window", type=float, default=1.0,
                   help="report the smallest (MDL) grammar within this many nats of the best posterior "
                        "(default 1; 0 = the MAP grammar)")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def _setup(args):
    from pgm.connectivity import UNRESTRICTED

    if args.task:
        task = load_induction_task(args.task, seed=args.seed)
        conn = task.primitive_connectivity.connectivity if task.primitive_connectivity else UNRESTRICTED
        return task, conn
    from pgm.io import load_sequences

    seqs = load_sequences(args.data)
    conn = UNRESTRICTED
    pc = None
    if args.library:
        from pgm.connectivity import primitive_connectivity
        from pgm.io import load_library

        lib = load_library(args.library)
        if lib.names is None:
            raise DataError(f"{args.library}: the library has no primitive names to match the terminals")
        cats = _parse_categories(args.categories, lib.promps[0].n_dof)
        pc = primitive_connectivity(lib, seqs, cats)
        conn = pc.connectivity
    task = InductionTask("data", seqs, 5.0, 2.0, 3.0, {op: 1.0 for op in ("merge", "split", "chunk", "insert")},
                         400, pc)
    return task, conn


def induce(task: InductionTask, connectivity, *, prior: str = "grammar-poisson", steps: int | None = None,
           method: str = "mh", seed: int = 0, t0: float = 0.3, t_end: float = 0.02, beam_width: int = 3,
           weights=None, chains: int | None = None, occam_window: float = 1.0, init: str | None = None):
    """Run the search on a task; returns ``(InductionResult, prior object)``.

    ``chains`` and ``init`` default to the task's settings.  ``init``: ``"lgg"`` starts MH from the
    least-general grammar (GR 4.6, the thesis); ``"beam"`` first runs the beam-search baseline and
    starts MH from its grammar (one shared score cache; ``result.initial`` is then the beam's
    grammar).  ``occam_window`` (nats) selects the reported grammar
    (:func:`inference.induction.occam_select`; 0 = the MAP grammar)."""
    from pgm.inference.induction import BeamSearch, GrammarMH, geometric_schedule
    from pgm.models.grammar_prior import make_prior

    pri = make_prior(prior, eta_rules=task.eta_rules, eta_productions=task.eta_productions,
                     eta_length=task.eta_length)
    n = task.steps if steps is None else int(steps)
    if n < 0:
        raise ConfigError("--steps must be >= 0")
    init = task.init if init is None else init
    if init not in INITS:
        raise ConfigError(f"unknown initial grammar {init!r} (choose from {', '.join(INITS)})")
    if method == "mh":
        mh = GrammarMH(pri, steps=n, weights=weights or task.weights, connectivity=connectivity,
                       temperature=geometric_schedule(t0, t_end, max(n, 1)),
                       chains=task.chains if chains is None else chains, occam_window=occam_window)
        scorer = mh.scorer(task.sequences)
        start = None
        if init == "beam":
            start = BeamSearch(pri, width=beam_width, connectivity=connectivity).fit(
                task.sequences, scorer=scorer).grammar
        return mh.fit(task.sequences, init=start, seed=seed, scorer=scorer), pri
    if method == "beam":
        return BeamSearch(pri, width=beam_width, connectivity=connectivity).fit(task.sequences, seed=seed), pri
    raise ConfigError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")


def run(args) -> dict:
    for name in ("eta_rules", "eta_productions", "eta_length"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name.replace('_', '-')} must be positive")
    if args.t0 <= 0 or args.t_end <= 0:
        raise ConfigError("temperatures must be positive")
    if args.steps is not None and args.steps < 0:
        raise ConfigError("--steps must be >= 0")
    if args.beam_width < 1:
        raise ConfigError("--beam-width must be >= 1")
    if args.chains is not None and args.chains < 1:
        raise ConfigError("--chains must be >= 1")
    if not (math.isfinite(args.occam_window) and args.occam_window >= 0):
        raise ConfigError("--occam-window must be >= 0")
    weights = _parse_weights(args.weights)
    if weights is not None:
        from pgm.inference.operators import ProposalSpace

        ProposalSpace(weights)  # validates the operator names and weights
    task, conn = _setup(args)
    for name in ("eta_rules", "eta_productions", "eta_length"):
        if getattr(args, name) is not None:
            setattr(task, name, getattr(args, name))
    result, pri = induce(task, conn, prior=args.prior, steps=args.steps, method=args.method, seed=args.seed,
                         t0=args.t0, t_end=args.t_end, beam_width=args.beam_width,
                         weights=weights, chains=args.chains, occam_window=args.occam_window, init=args.init)
    if args.plot:
        plot_induction(result, task, args.plot)
    out = result_dict(result, args.prior, task)
    out["init"] = (args.init or task.init) if args.method == "mh" else None
    return out


def result_dict(result, prior_name: str, task) -> dict:
    """The JSON shape of DESIGN.md plus extras."""
    h = result.history
    return {
        "grammar": result.grammar.to_text(),
        "pretty": result.grammar.pretty(),
        "log_posterior": result.log_posterior,
        "log_likelihood": result.log_likelihood,
        "log_prior": result.log_prior,
        "best_step": result.best_step,
        "accepted": result.accepted,
        "steps": result.steps,
        "prior": prior_name,
        "method": result.method,
        "task": task.name,
        "n_sequences": len(task.sequences),
        "n_unique_sequences": len(set(task.sequences)),
        "initial_log_posterior": result.initial.log_posterior if result.initial else None,
        "occam_window": result.occam_window,
        "map_grammar": result.map.grammar.to_text() if result.map else None,
        "map_log_posterior": result.map.log_posterior if result.map else None,
        "map_step": result.map_step,
        "history": {
            "op": [r.op for r in h],
            "accepted": [r.accepted for r in h],
            "log_posterior": [r.log_posterior for r in h],
            "log_likelihood": [r.log_likelihood for r in h],
            "log_prior": [r.log_prior for r in h],
        },
    }


def human(res: dict) -> str:
    sel = ""
    if res.get("map_log_posterior") is not None and res["log_posterior"] < res["map_log_posterior"]:
        unit = "nat" if res["occam_window"] == 1 else "nats"
        sel = (f"; the smallest within {res['occam_window']:g} {unit} of the MAP grammar's "
               f"{res['map_log_posterior']:.3f}")
    return (f"best grammar (step {res['best_step']} of {res['steps']}, {res['accepted']} accepted, "
            f"log posterior {res['log_posterior']:.3f}{sel}, prior {res['prior']}):\n{res['pretty']}")


# ---------------------------------------------------------------------------------------------
# Figures 4.6 / 4.9
# ---------------------------------------------------------------------------------------------
def posterior_traces(result, task) -> dict:
    """Log posteriors of the chain's accepted grammars under all four priors, and the likelihood."""
    from pgm.models.grammar_prior import PRIOR_NAMES, make_prior

    priors = {n: make_prior(n, eta_rules=task.eta_rules, eta_productions=task.eta_productions,
                            eta_length=task.eta_length) for n in PRIOR_NAMES}
    recs = [r for r in result.history if r.accepted and r.grammar is not None]
    out = {"step": [r.step for r in recs], "log_likelihood": [r.log_likelihood for r in recs]}
    for n, p in priors.items():
        out[n] = [r.log_likelihood + p.log_prob(r.grammar) for r in recs]
    return out


def plot_induction(result, task, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tr = posterior_traces(result, task)
    panels = [("grammar-poisson", "(a) Grammar Poisson"), ("mdl", "(b) MDL"), ("poisson-mdl", "(c) Poisson + MDL"),
              ("avg-poisson", "(d) Avg. Poisson"), ("log_likelihood", "likelihood")]
    fig = plt.figure(figsize=(13, 8))
    gs = fig.add_gridspec(len(panels), 2, width_ratios=[1.5, 1])
    x = np.arange(len(tr["step"]))
    for k, (key, title) in enumerate(panels):
        ax = fig.add_subplot(gs[k, 0])
        v = np.asarray(tr[key], dtype=float)
        if len(v):
            norm = np.exp(v - np.nanmax(v))
            ax.plot(x, norm, lw=1)
            ax.axvline(int(np.nanargmax(v)), ls="--", color="k", lw=0.8)
        ax.set_ylabel(title, fontsize=8)
        ax.tick_params(labelsize=7)
        if k < len(panels) - 1:
            ax.set_xticklabels([])
    ax.set_xlabel("accepted grammar index")
    ax = fig.add_subplot(gs[:, 1])
    ax.axis("off")
    ax.set_title(f"reported grammar ({task.name}, {result.method}, step {result.best_step})", fontsize=9)
    ax.text(0, 1, result.grammar.pretty(), family="monospace", fontsize=6.5, va="top")
    fig.suptitle("normalised posteriors exp(log p - max) of the traversed grammars (Figures 4.6 / 4.9)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# pgm demo
# ---------------------------------------------------------------------------------------------
def demo_stage(ctx) -> dict:
    """Induction on the tic-tac-toe turns labelled from the simulated demonstrations."""
    from pgm.connectivity import plot_connectivity

    task = load_induction_task("tictactoe", seed=ctx.seed)
    seg = ctx.shared.get("segmentation") or {}
    source = "true labels of the simulated demonstrations"
    if seg.get("task") == "tictactoe" and seg.get("sequences"):
        from pgm.connectivity import primitive_connectivity

        task.sequences = [tuple(s) for s in seg["sequences"]]
        source = "segmentation labels (pgm segment stage)"
        try:
            task.primitive_connectivity = primitive_connectivity(seg["library"], task.sequences,
                                                                 {"arm": list(range(7)), "hand": [7, 8]})
        except (DataError, TypeError, AttributeError):
            task.primitive_connectivity = None
    steps = 150 if ctx.quick else task.steps
    pc = task.primitive_connectivity
    from pgm.connectivity import UNRESTRICTED

    result, _ = induce(task, pc.connectivity if pc is not None else UNRESTRICTED, steps=steps, seed=ctx.seed,
                       chains=2 if ctx.quick else None)
    plot_induction(result, task, ctx.path("induction_tictactoe.png"))
    if pc is not None:
        plot_connectivity(pc, ctx.path("induction_connectivity.png"), category="arm")
    ctx.shared["induced_grammar"] = result.grammar
    return {"sequences": source, "n_sequences": len(task.sequences), "steps": steps,
            "accepted": result.accepted, "best_step": result.best_step,
            "log_posterior": round(result.log_posterior, 4), "grammar": result.grammar.pretty(),
            "epsilon_overlap": round(pc.epsilon, 3) if pc is not None else None}
