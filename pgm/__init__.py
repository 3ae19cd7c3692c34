"""pgm — parsing motion and composing behaviour.

Core types and exact math: ProMPs, segment graphs, grammars, parsing, parse trees, I/O,
errors and statistical test helpers.  Names are imported lazily, so ``import pgm`` is cheap::

    from pgm import ProMP, Grammar, SegmentGraph, Tree
"""

from ._lazy import lazy_exports

__version__ = "0.1.0"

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

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
