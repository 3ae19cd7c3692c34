"""``pgm sample GRAMMAR -n N --seed S``: sentences and parse trees drawn from a grammar.

JSON (``--json``)::

    {"samples": [{"sentence": [...], "tree": "(START ...)", "log_probability": log π(T)}, ...],
     "method": "compiled" | "pyro", "seed": S}

Without ``--json`` one sentence per line.  ``--method compiled`` (default) uses the vectorised
sampler :func:`pgm.compiled.sample`; ``--method pyro`` traces the Pyro program
:func:`pgm.models.grammar_program` once per tree (the definition; slower); both through
:func:`pgm.inference.tasks.sample_trees`.  A grammar whose trees
exceed ``--max-depth`` / ``--max-length`` is an error (exit 2) naming the limit.
"""

from __future__ import annotations

from . import add_output_options


def register(sub):
    from ..compiled import DEFAULT_MAX_DEPTH, DEFAULT_MAX_LENGTH

    p = sub.add_parser("sample", help="sample sentences and parse trees from a grammar")
    p.add_argument("grammar", metavar="GRAMMAR", help="grammar file (pgm text format or NLTK PCFG string)")
    p.add_argument("-n", type=int, default=10, metavar="N", help="number of samples (default 10)")
    p.add_argument("--method", choices=("compiled", "pyro"), default="compiled",
                   help="vectorised sampler (default) or the Pyro program")
    p.add_argument("--max-depth", type=int, default=DEFAULT_MAX_DEPTH, metavar="D",
                   help=f"depth guard: most nonterminal levels of a tree (default {DEFAULT_MAX_DEPTH})")
    p.add_argument("--max-length", type=int, default=DEFAULT_MAX_LENGTH, metavar="L",
                   help=f"most terminals of a sentence (default {DEFAULT_MAX_LENGTH})")
    add_output_options(p, seed=True, plot=False)
    p.set_defaults(run=run, human=human)
    return p


def run(args) -> dict:
    from ..errors import ConfigError
    from ..io import load_grammar

    if args.n < 0:
        raise ConfigError(f"-n must be >= 0, got {args.n}")
    if args.max_depth < 1 or args.max_length < 1:
        raise ConfigError("--max-depth and --max-length must be at least 1")
    from ..budget import check

    # about 1 kB per sampled tree (sentence, tree string, JSON), measured for small trees
    check(args.n * 1024, f"sampling {args.n} trees", "lower -n")
    from ..errors import RecursionLimitError

    from pgm.inference.tasks import sample_trees

    grammar = load_grammar(args.grammar)
    try:
        samples = sample_trees(grammar, args.n, args.seed, args.method, args.max_depth, args.max_length)
    except RecursionLimitError:
        raise RecursionLimitError(
            f"a sampled tree exceeded --max-depth {args.max_depth} or --max-length {args.max_length} "
            f"(the grammar may recurse forever); raise the limits") from None
    return {"samples": samples, "method": args.method, "seed": args.seed}


def human(result: dict) -> str:
    return "\n".join(" ".join(s["sentence"]) for s in result["samples"])
