"""Pyro models: ProMP mixture, segmented-trajectory distribution, grammar programs, attribute
grammars and the concrete task grammars.  Names are imported lazily::

    from pgm.models import grammar_program, promp_mixture_model, SegmentedTrajectory
"""

from pgm._lazy import lazy_exports

_EXPORTS = {
    "grammar_program": "pgm.models.program",
    "GrammarProgram": "pgm.models.program",
    "trace_to_tree": "pgm.models.program",
    "tree_to_trace_data": "pgm.models.program",
    "tree_log_prob": "pgm.models.program",
    "promp_mixture_model": "pgm.models.promp_mixture",
    "mixture_params": "pgm.models.promp_mixture",
    "SegmentedTrajectory": "pgm.models.segmentation",
    "AnbnTask": "pgm.models.anbn",
    "TicTacToeTask": "pgm.models.tictactoe",
    "CleaningTask": "pgm.models.cleaning",
    "GrammarPoissonPrior": "pgm.models.grammar_prior",
    "MDLPrior": "pgm.models.grammar_prior",
    "PoissonMDLPrior": "pgm.models.grammar_prior",
    "AvgPoissonPrior": "pgm.models.grammar_prior",
    "make_prior": "pgm.models.grammar_prior",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
