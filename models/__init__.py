"""Pyro models: ProMP mixture, segmented-trajectory distribution, grammar programs, attribute
grammars and the concrete task grammars.  Names are imported lazily::

    from models import grammar_program, promp_mixture_model, SegmentedTrajectory
"""

from pgm._lazy import lazy_exports

_EXPORTS = {
    "grammar_program": "models.program",
    "GrammarProgram": "models.program",
    "trace_to_tree": "models.program",
    "tree_to_trace_data": "models.program",
    "tree_log_prob": "models.program",
    "promp_mixture_model": "models.promp_mixture",
    "mixture_params": "models.promp_mixture",
    "SegmentedTrajectory": "models.segmentation",
    "AnbnTask": "models.anbn",
    "TicTacToeTask": "models.tictactoe",
    "CleaningTask": "models.cleaning",
    "GrammarPoissonPrior": "models.grammar_prior",
    "MDLPrior": "models.grammar_prior",
    "PoissonMDLPrior": "models.grammar_prior",
    "AvgPoissonPrior": "models.grammar_prior",
    "make_prior": "models.grammar_prior",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
