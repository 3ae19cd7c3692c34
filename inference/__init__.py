"""Inference algorithms over the models: ProbS EM, weighted EM-GMM, G-means, inside-outside,
grammar MH (and beam search), natural policy gradient (and REINFORCE).  Each takes a model and
data and returns a result object with the fitted model and a per-iteration history::

    from inference import ProbS, InsideOutside, GrammarMH, NPG
"""

from pgm._lazy import lazy_exports

_EXPORTS = {
    "InsideOutside": "inference.inside_outside",
    "InsideOutsideResult": "inference.inside_outside",
    "ProbS": "inference.probs",
    "GrammarMH": "inference.induction",
    "BeamSearch": "inference.induction",
    "GrammarScorer": "inference.induction",
    "NPG": "inference.npg",
    "Reinforce": "inference.npg",
    "curriculum": "inference.npg",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
