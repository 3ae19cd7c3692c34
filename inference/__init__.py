"""Inference algorithms over the models: ProbS EM, weighted EM-GMM, G-means, inside-outside,
grammar MH (one step: :func:`mh_step`; and beam search), natural policy gradient (and
REINFORCE).  Each takes a model and data and returns a result object with the fitted model and
a per-iteration history.  Names are imported lazily, from this package or from ``pgm`` itself::

    from pgm.inference import ProbS, InsideOutside, GrammarMH, NPG

Always import this package as ``pgm.inference`` (its folder is ``inference/`` in the repository).
"""

from pgm._lazy import lazy_exports

_EXPORTS = {
    "InsideOutside": "pgm.inference.inside_outside",
    "InsideOutsideResult": "pgm.inference.inside_outside",
    "ProbS": "pgm.inference.probs",
    "BPARHMM": "pgm.inference.bp_ar_hmm",
    "GrammarMH": "pgm.inference.induction",
    "BeamSearch": "pgm.inference.induction",
    "GrammarScorer": "pgm.inference.induction",
    "IncrementalScorer": "pgm.inference.incremental",
    "DataDrivenSearch": "pgm.inference.search",
    "MCTSearch": "pgm.inference.mcts",
    "mh_step": "pgm.inference.induction",
    "NPG": "pgm.inference.npg",
    "Reinforce": "pgm.inference.npg",
    "curriculum": "pgm.inference.npg",
    # running a task end to end (the library side of pgm segment / induce / learn)
    "segment": "pgm.inference.tasks",
    "induce": "pgm.inference.tasks",
    "learn": "pgm.inference.tasks",
    "learn_library": "pgm.inference.pipeline",
    "posterior_traces": "pgm.inference.tasks",
    "recover_probabilities": "pgm.inference.tasks",
    "sample_trees": "pgm.inference.tasks",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
