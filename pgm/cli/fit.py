"""``pgm fit GRAMMAR SEQUENCES``: re-estimate production probabilities with inside-outside.

SEQUENCES is a text file, one demonstration per line, terminals separated by spaces, ``#``
comments.  JSON (``--json``)::

    {"grammar": "<re-estimated grammar, text format>", "log_likelihood": LL,
     "history": [LL_0, LL_1, ...], "iterations": N, "converged": bool, "n_sequences": S}

With ``--prior P`` (one of the induction priors, hyper-parameters ``--eta-rules``,
``--eta-productions``, ``--eta-length``) the JSON also has ``log_prior``, ``log_likelihood`` and
``log_posterior`` (= their sum) of the re-estimated grammar under that prior: the score
``pgm induce`` maximises, so a hypothesis grammar can be held against an induced one.

Without ``--json`` the re-estimated grammar is printed in the thesis' style.  ``--plot P.png``
draws the log-likelihood per EM iteration.  A sequence the grammar cannot produce is an error
(exit 2) naming it.
"""

from __future__ import annotations

from . import add_output_options


def register(sub):
    p = sub.add_parser("fit", help="re-estimate a grammar's probabilities from sequences (inside-outside)")
    p.add_argument("grammar", metavar="GRAMMAR", help="grammar file (pgm text format or NLTK PCFG string)")
    p.add_argument("sequences", metavar="SEQUENCES", help="sequences file: one per line, terminals separated by spaces")
    p.add_argument("--iterations", type=int, default=100, metavar="N", help="most EM iterations (default 100)")
    p.add_argument("--tol", type=float, default=1e-9, help="relative log-likelihood tolerance (default 1e-9)")
    p.add_argument("--pseudocount", type=float, default=0.0, help="added to every expected count (default 0)")
    p.add_argument("--prior", default=None, choices=("grammar-poisson", "mdl", "poisson-mdl", "avg-poisson"),
                   help="also report log_prior and log_posterior under this grammar prior")
    p.add_argument("--eta-rules", type=float, default=5.0, help="with --prior: η_R (default 5)")
    p.add_argument("--eta-productions", type=float, default=2.0, help="with --prior: productions per rule (default 2)")
    p.add_argument("--eta-length", type=float, default=3.0, help="with --prior: η_r, production length (default 3)")
    add_output_options(p, seed=False, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def run(args) -> dict:
    from pgm.inference.tasks import reestimate

    from ..io import load_grammar, load_sequences

    if args.iterations < 0:
        from ..errors import ConfigError

        raise ConfigError(f"--iterations must be >= 0, got {args.iterations}")
    grammar = load_grammar(args.grammar)
    seqs = load_sequences(args.sequences)
    res = reestimate(grammar, seqs, max_iterations=args.iterations, tol=args.tol,
                     pseudocount=args.pseudocount)
    out = {"grammar": res.grammar.to_text(), "log_likelihood": res.log_likelihood,
           "history": res.history["log_likelihood"], "iterations": res.iterations, "converged": res.converged,
           "n_sequences": len(seqs)}
    if args.prior:
        from pgm.inference.tasks import prior_score

        out.update(prior_score(res.grammar, res.log_likelihood, args.prior, eta_rules=args.eta_rules,
                               eta_productions=args.eta_productions, eta_length=args.eta_length))
    if hasattr(res.grammar, "pretty"):
        out["pretty"] = res.grammar.pretty()
    if args.plot:
        from ..treeplot import plot_em_history

        plot_em_history({"inside-outside": res.history["log_likelihood"]}, path=args.plot)
        out["plot"] = args.plot
    return out


def human(result: dict) -> str:
    lines = [result.get("pretty") or result["grammar"],
             "",
             f"log-likelihood: {result['log_likelihood']:.6f} after {result['iterations']} EM iteration(s)"
             f" ({'converged' if result['converged'] else 'not converged'}) on {result['n_sequences']} sequence(s)"]
    if result.get("prior"):
        lines.append(f"log prior ({result['prior']}): {result['log_prior']:.6f}; "
                     f"log posterior: {result['log_posterior']:.6f}")
    if result.get("plot"):
        lines.append(f"plot: {result['plot']}")
    return "\n".join(lines)
