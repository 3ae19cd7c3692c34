"""Pyro models: ProMP mixture, segmented-trajectory distribution, sentence distribution, grammar
programs, grammar priors and the tasks of chapter 5 (each task's rules, grammar, reward and
rollout, following the :class:`Task` / :class:`Rollout` protocol of :mod:`pgm.models.task`).

Names are imported lazily, from this package or from ``pgm`` itself::

    from pgm.models import grammar_program, promp_mixture_model, SegmentedTrajectory
    from pgm.models import SentenceDistribution, TicTacToeTask, Rollout
    from pgm.models.tictactoe import canonical, evaluate_policy   # a task's rules

Always import this package as ``pgm.models`` (its folder is ``models/`` in the repository).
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
    "SentenceDistribution": "pgm.models.sentence",
    # the task protocol and the tasks of chapter 5
    "Task": "pgm.models.task",
    "Rollout": "pgm.models.task",
    "discounted_return": "pgm.models.task",
    "AnbnTask": "pgm.models.anbn",
    "TicTacToeTask": "pgm.models.tictactoe",
    "CleaningTask": "pgm.models.cleaning",
    # priors over grammars
    "GrammarPoissonPrior": "pgm.models.grammar_prior",
    "MDLPrior": "pgm.models.grammar_prior",
    "PoissonMDLPrior": "pgm.models.grammar_prior",
    "AvgPoissonPrior": "pgm.models.grammar_prior",
    "make_prior": "pgm.models.grammar_prior",
    # attribute grammars (§2.2) and the movement-primitive scheme (§4.6)
    "AttributeGrammar": "pgm.models.attributes",
    "Semantics": "pgm.models.attributes",
    "movement_grammar": "pgm.models.attributes",
    "MovementGrammar": "pgm.models.attributes",
    # sequencing by a first-order transition table (§3.5)
    "TransitionTable": "pgm.models.transitions",
}

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
