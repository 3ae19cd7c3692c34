"""``pgm parse GRAMMAR WORD...``: the probability of a sentence, its trees and its Viterbi parse.

JSON (``--json``)::

    {"sentence": [...], "probability": P, "log_probability": log P or null,
     "n_trees": N or null (infinite, see "infinite_trees"), "infinite_trees": bool,
     "viterbi": {"tree": "(START ...)", "probability": p} or null,
     "prefix_probability": P(a sentence starts with WORD...),
     "kbest": [{"tree", "probability"}, ...]   (only with --kbest K)}

``--sentences FILE`` parses every line of FILE (one sentence per line, terminals separated by
spaces, ``#`` comments) in one batch (:func:`pgm.parse.parse_corpus`)::

    {"n_sentences": N, "sentences": [{"sentence", "probability", "log_probability",
     "viterbi"}, ...]}

``--plot P.png`` draws the Viterbi tree like thesis Figure 4.7.  This module also provides the
grammar stage of ``pgm demo`` (sample from a thesis grammar, parse, re-estimate).
"""

from __future__ import annotations

import math

from . import add_output_options


def register(sub):
    p = sub.add_parser("parse", help="parse a sentence: probability, number of trees, Viterbi tree")
    p.add_argument("grammar", metavar="GRAMMAR", help="grammar file (pgm text format or NLTK PCFG string)")
    p.add_argument("words", metavar="WORD", nargs="*", help="the sentence, one terminal per argument")
    p.add_argument("--kbest", type=int, default=0, metavar="K", help="also list the K most probable trees")
    p.add_argument("--sentences", metavar="FILE", default=None,
                   help="parse every line of FILE (one sentence per line) in one batch instead of WORD...")
    add_output_options(p, seed=False, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def run(args) -> dict:
    from ..errors import ConfigError
    from ..io import load_grammar
    from ..parse import earley, prefix_log_probability

    if args.kbest < 0:
        raise ConfigError(f"--kbest must be >= 0, got {args.kbest}")
    if args.sentences is not None:
        return _run_many(args)
    grammar = load_grammar(args.grammar)
    words = list(args.words)
    _check_budget(grammar, words, args.kbest)
    forest = earley(grammar, words)
    lp = forest.log_inside()
    n = forest.n_trees()
    vit = forest.viterbi()
    out = {
        "sentence": words,
        "probability": math.exp(lp) if math.isfinite(lp) else 0.0,
        "log_probability": lp if math.isfinite(lp) else None,
        "n_trees": None if n == math.inf else n,
        "infinite_trees": n == math.inf,
        "viterbi": None if vit is None else {"tree": str(vit[0]), "probability": math.exp(vit[1])},
        "prefix_probability": math.exp(prefix_log_probability(grammar, words)),
    }
    if args.kbest:
        out["kbest"] = [{"tree": str(t), "probability": math.exp(v)} for t, v in forest.kbest(args.kbest)]
    if args.plot:
        if vit is None:
            from ..errors import InfeasibleError

            raise InfeasibleError(f"nothing to plot: {' '.join(words)!r} has no parse tree")
        from ..treeplot import plot_tree

        plot_tree(vit[0], grammar, path=args.plot, title=f"P = {out['probability']:.4g}")
        out["plot"] = args.plot
    return out


def _run_many(args) -> dict:
    from ..errors import ConfigError
    from ..io import load_grammar, load_sequences
    from ..parse import parse_corpus

    if args.words or args.kbest or args.plot:
        raise ConfigError("--sentences parses a file: give no WORD, --kbest or --plot with it")
    grammar = load_grammar(args.grammar)
    sentences = load_sequences(args.sentences)
    for s in sentences:
        _check_budget(grammar, s, 0)
    per = parse_corpus(grammar, sentences)
    return {"n_sentences": len(per), "sentences": per}


def _check_budget(grammar, words, kbest: int) -> None:
    """The chart's memory, extrapolated from the chart of the first words (linear for left and
    right recursion, quadratic or cubic for ambiguous grammars), against the budget."""
    from ..budget import check
    from ..parse import chart_bytes_estimate

    check(chart_bytes_estimate(grammar, words), f"parsing {len(words)} words with {len(grammar.productions)} productions",
          "parse a shorter sentence")
    check(kbest * (len(words) + 1) * 200, f"listing {kbest} trees", "lower --kbest")


def human(result: dict) -> str:
    if "sentences" in result:
        return "\n".join(f"{r['probability']:.6g}  {' '.join(r['sentence'])}  "
                         f"{r['viterbi']['tree'] if r['viterbi'] else '(no parse)'}" for r in result["sentences"])
    n = "infinitely many" if result["infinite_trees"] else str(result["n_trees"])
    lines = [f"sentence:    {' '.join(result['sentence'])}",
             f"probability: {result['probability']:.6g}",
             f"trees:       {n}",
             f"prefix:      {result['prefix_probability']:.6g} (probability that a sentence starts like this)"]
    if result["viterbi"] is None:
        lines.append("viterbi:     (no parse)")
    else:
        lines.append(f"viterbi:     {result['viterbi']['tree']}  [{result['viterbi']['probability']:.6g}]")
    for k, item in enumerate(result.get("kbest", []), 1):
        lines.append(f"  {k:2d}. {item['tree']}  [{item['probability']:.6g}]")
    if result.get("plot"):
        lines.append(f"plot:        {result['plot']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# pgm demo stage
# ----------------------------------------------------------------------------------------------
# An ambiguous grammar (several trees per sentence), so that EM has real work to do.
AMBIGUOUS_TEXT = """\
S -> S S (0.3) | a S b (0.2) | a (0.3) | b (0.2)
"""


def demo_stage(ctx) -> dict:
    """Sample from thesis grammars, parse, and re-estimate with inside-outside.

    Figures: ``parsing-tree.png`` (the Viterbi tree of a GR 4.7 sentence, like Figure 4.7) and
    ``parsing-em.png`` (log-likelihood per EM iteration from a uniform start).
    """
    import random

    import torch

    from pgm.inference.tasks import recover_probabilities
    from pgm.models.anbn import GRAMMAR_TEXT as GR51_TEXT  # GR 5.1, c-productions as in THESIS-NOTES
    from pgm.sim.demos import TICTACTOE_GRAMMAR as GR47_TEXT

    from ..grammar import Grammar
    from ..parse import earley
    from ..treeplot import plot_em_history, plot_tree

    results, fits, refs = {}, {}, {}
    n = 300 if ctx.quick else 2000
    gen = torch.Generator().manual_seed(ctx.seed)
    rng = random.Random(ctx.seed)
    for name, text in (("GR 4.7", GR47_TEXT), ("GR 5.1", GR51_TEXT), ("ambiguous", AMBIGUOUS_TEXT)):
        res, sents, err, refs[name] = recover_probabilities(Grammar.from_text(text), n, generator=gen, rng=rng,
                                                            max_iterations=100 if ctx.quick else 300)
        fits[name] = res
        results[f"{name}: max |p_fit - p_true| ({len(sents)} samples)"] = round(err, 4)
        results[f"{name}: log-likelihood fit / true"] = [round(res.log_likelihood, 3), round(refs[name], 3)]
        results[f"{name}: EM iterations"] = res.iterations
    g47 = Grammar.from_text(GR47_TEXT)
    forest = earley(g47, "pick_far close place_left open home".split())
    tree, _ = forest.viterbi()
    results["P(pick_far close place_left open home | GR 4.7) (thesis 0.282)"] = round(math.exp(forest.log_inside()), 6)
    plot_tree(tree, g47, path=ctx.path("parsing-tree.png"), title="GR 4.7: Viterbi parse")
    plot_em_history({k: r.history["log_likelihood"] for k, r in fits.items()}, path=ctx.path("parsing-em.png"), reference=refs)
    ctx.shared["gr47"] = g47
    return results
