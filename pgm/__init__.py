"""pgm — parsing motion and composing behaviour.

``import pgm`` gives the whole public API, imported lazily (``import pgm`` itself loads neither
torch nor any submodule; a name's module is imported on first use)::

    from pgm import ProMP, Grammar, SegmentGraph, Tree          # core types and exact math
    from pgm import grammar_program, SentenceDistribution, TicTacToeTask  # models
    from pgm import ProbS, InsideOutside, GrammarMH, NPG         # inference
    from pgm import make_demos, collision_map                    # simulation
    import pgm; pgm.models.grammar_program                      # subpackages load on first use

The core modules of ``pgm`` (ProMPs, segment graphs, grammars, parsing, parse trees, I/O,
errors, statistical test helpers) depend on none of the subpackages ``pgm.models``,
``pgm.inference`` and ``pgm.sim``; the names of those are listed below by the subpackage that
exports them and resolved through its own lazy table, so each name's module is written down
once.  The subpackages' folders are ``models/``, ``inference/`` and ``sim/`` in the repository;
always import them as ``pgm.models``, ``pgm.inference``, ``pgm.sim``.
"""

from ._lazy import lazy_exports

def _package_version() -> str:
    """The installed distribution's version (pyproject.toml), so ``pgm --version`` cannot drift."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pgm")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


__version__ = _package_version()

_EXPORTS = {
    # errors
    "PgmError": "pgm.errors",
    "DataError": "pgm.errors",
    "FileFormatError": "pgm.errors",
    "GrammarError": "pgm.errors",
    "UnknownTerminalError": "pgm.errors",
    "RecursionLimitError": "pgm.errors",
    "InfeasibleError": "pgm.errors",
    "ConfigError": "pgm.errors",
    # grammars and trees
    "Grammar": "pgm.grammar",
    "Production": "pgm.grammar",
    "least_general_grammar": "pgm.grammar",
    "tree_from_derivation": "pgm.grammar",
    "derivation_from_tree": "pgm.grammar",
    "enumerate_trees": "pgm.grammar",
    "SampleBatch": "pgm.compiled",
    "log_prob_counts": "pgm.compiled",
    "Tree": "pgm.tree",
    # parsing
    "Forest": "pgm.parse",
    "earley": "pgm.parse",
    "log_probability": "pgm.parse",
    "prefix_log_probability": "pgm.parse",
    "plot_tree": "pgm.treeplot",
    # movement primitives
    "ProMP": "pgm.promp",
    "RBFBasis": "pgm.promp",
    "VonMisesBasis": "pgm.promp",
    "Library": "pgm.promp",
    "project": "pgm.promp",
    "project_segments": "pgm.promp",
    # data files and built-in data
    "load_demos": "pgm.io",
    "save_demos": "pgm.io",
    "load_sequences": "pgm.io",
    "save_sequences": "pgm.io",
    "load_library": "pgm.io",
    "save_library": "pgm.io",
    "load_grammar": "pgm.io",
    "save_grammar": "pgm.io",
    "lasa_shape": "pgm.datasets",
    # segmentation
    "SegmentGraph": "pgm.segments",
    "Connectivity": "pgm.connectivity",
    "primitive_connectivity": "pgm.connectivity",
    "find_candidates": "pgm.segments",
    # progress
    "progress": "pgm.progress",
    "set_progress": "pgm.progress",
}

#: names of the subpackages, resolved through the subpackage's own table (``pgm.models`` etc.)
_SUBPACKAGE_EXPORTS = {
    "pgm.models": (
        "grammar_program", "GrammarProgram", "trace_to_tree", "tree_to_trace_data", "tree_log_prob",
        "promp_mixture_model", "mixture_params", "SegmentedTrajectory", "SentenceDistribution",
        "Task", "Rollout", "discounted_return", "AnbnTask", "TicTacToeTask", "CleaningTask",
        "GrammarPoissonPrior", "MDLPrior", "PoissonMDLPrior", "AvgPoissonPrior", "make_prior",
        "AttributeGrammar", "Semantics", "movement_grammar", "MovementGrammar", "TransitionTable",
    ),
    "pgm.inference": (
        "InsideOutside", "InsideOutsideResult", "ProbS", "BPARHMM", "GrammarMH", "BeamSearch", "GrammarScorer",
        "IncrementalScorer", "DataDrivenSearch", "MCTSearch",
        "mh_step", "NPG", "Reinforce", "curriculum",
        "segment", "induce", "learn", "posterior_traces", "recover_probabilities", "sample_trees",
        "learn_library",
    ),
    "pgm.sim": ("make_demos", "make_scene", "collision_map", "Robot", "panda", "kuka", "render_task",
                "produce_turn", "place_stone", "play_tictactoe", "run_cleaning"),
}
for _package, _names in _SUBPACKAGE_EXPORTS.items():
    for _name in _names:
        if _name in _EXPORTS:
            raise RuntimeError(f"pgm exports {_name!r} twice ({_EXPORTS[_name]} and {_package})")
        _EXPORTS[_name] = _package
del _package, _names, _name

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, submodules=("models", "inference", "sim"))
__all__ = sorted(_EXPORTS)
