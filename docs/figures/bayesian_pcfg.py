"""The Bayesian PCFG of docs/bayesian-pcfg.md fitted by SVI: the recovery figure.

Draws 300 sentences from a small recursive grammar with known production probabilities, fits
the ten-line Pyro model (Dirichlet(1) priors per nonterminal, sentences observed through
``SentenceDistribution``) by SVI with an ``AutoDelta`` guide (MAP), writes
``docs/img/bayesian-pcfg-svi.png`` (true against recovered probabilities; the loss, i.e. the
negative ELBO, per step) atomically, and prints one JSON object: the true and recovered
probabilities per production and the largest absolute error.  It also reports the
maximum-likelihood estimate: in this grammar every parse tree of a sentence uses each production
equally often (k blocks always take k - 1 times S -> S S), so the MLE is the relative frequency
of the productions in any one tree per sentence (the Viterbi tree here).  With a Dirichlet(1)
prior the MAP point is that MLE, so ``recovered`` matching ``mle`` shows the fit converged and
the remaining error against ``true`` is the sampling error of the sentences.

Usage::

    python docs/figures/bayesian_pcfg.py [--out PATH] [--seed S] [--steps N] [--sentences N]
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.infer.autoguide import AutoDelta

from pgm import Grammar
from pgm.grammar import derivation_from_tree
from pgm.io import atomic_write_bytes
from pgm.parse import earley
from pgm.models.sentence import SentenceDistribution

ROOT = Path(__file__).resolve().parents[2]
TRUTH = """
S -> S S [0.3] | A [0.7]
A -> a [0.5] | b [0.2] | c A [0.3]
"""


def model(grammar, n, data=None):
    probs = torch.cat([
        pyro.sample(f"probs_{a}", dist.Dirichlet(torch.ones(len(grammar.rules[a]), dtype=torch.float64)))
        for a in grammar.nonterminals], -1)
    with pyro.plate("sentences", n):
        return pyro.sample("obs", SentenceDistribution(grammar, probs, max_length=64), obs=data)


def fit(grammar, data, steps: int, seed: int):
    pyro.set_rng_seed(seed)
    pyro.clear_param_store()
    guide = AutoDelta(model)
    svi = SVI(model, guide, pyro.optim.Adam({"lr": 0.1}), Trace_ELBO())
    n = data.shape[0]
    losses = [svi.step(grammar, n, data) for _ in range(steps)]
    point = guide.median(grammar, n, data)
    return torch.cat([point[f"probs_{a}"] for a in grammar.nonterminals]).detach(), losses


def count_mle(grammar, sentences) -> torch.Tensor:
    """Relative production frequencies over one (Viterbi) tree per sentence."""
    counts = torch.zeros(len(grammar.productions), dtype=torch.float64)
    for s in sentences:
        tree, _ = earley(grammar, s).viterbi()
        counts += torch.bincount(torch.tensor(derivation_from_tree(grammar, tree)),
                                 minlength=counts.shape[0]).double()
    lhs = grammar.lhs_tensor()
    return counts / torch.zeros(len(grammar.nonterminals), dtype=torch.float64).index_add(0, lhs, counts)[lhs]


def draw(grammar, recovered, losses, path: Path) -> None:
    from matplotlib.figure import Figure

    true = grammar.prob_tensor()
    labels = [f"{p.lhs} → {' '.join(p.rhs)}" for p in grammar.productions]
    fig = Figure(figsize=(10, 3.6))
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    x = torch.arange(len(labels)).numpy()
    ax1.bar(x - 0.2, true.numpy(), 0.4, label="true")
    ax1.bar(x + 0.2, recovered.numpy(), 0.4, label="recovered (SVI, MAP)")
    ax1.set_xticks(x)
    ax1.set_xticklabels(labels, fontsize=8)
    ax1.set_ylabel("production probability")
    ax1.set_ylim(0, 1)
    ax1.legend(fontsize=8)
    err = float((recovered - true).abs().max())
    ax1.set_title(f"{len(labels)} probabilities, max |error| = {err:.3f}", fontsize=9)
    ax2.plot(range(1, len(losses) + 1), losses)
    ax2.set_xlabel("SVI step")
    ax2.set_ylabel("loss (−ELBO)")
    ax2.set_title("Trace_ELBO, AutoDelta guide", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    atomic_write_bytes(path, buf.getvalue())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "bayesian-pcfg-svi.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--sentences", type=int, default=300)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    grammar = Grammar.from_text(TRUTH)
    data = SentenceDistribution(grammar, max_length=64).sample(
        (args.sentences,), generator=torch.Generator().manual_seed(args.seed))
    t0 = time.perf_counter()
    recovered, losses = fit(grammar, data, args.steps, args.seed)
    seconds = time.perf_counter() - t0
    draw(grammar, recovered, losses, args.out)
    true = grammar.prob_tensor()
    mle = count_mle(grammar, SentenceDistribution(grammar).decode(data))
    try:
        shown = str(args.out.resolve().relative_to(ROOT))
    except ValueError:
        shown = str(args.out)
    out = {
        "figure": shown,
        "sentences": args.sentences,
        "steps": args.steps,
        "fit_seconds": round(seconds, 2),
        "final_loss": losses[-1],
        "productions": [f"{p.lhs} -> {' '.join(p.rhs)}" for p in grammar.productions],
        "true": true.tolist(),
        "recovered": [round(v, 6) for v in recovered.tolist()],
        "max_abs_error": float((recovered - true).abs().max()),
        "mle": [round(v, 6) for v in mle.tolist()],
        "max_abs_difference_to_mle": float((recovered - mle).abs().max()),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
