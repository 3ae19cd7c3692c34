"""The pipeline's library-level chain and the glue between its stages (thesis Fig. 1.1).

demonstrations → candidates (the task's heuristic) → ProbS → a *named* primitive library and
one primitive sequence per demonstration → grammar induction with connectivity from that
library (§4.4) → (attributes, NPG strategy and execution: :mod:`pgm.models.attributes`,
:func:`pgm.inference.tasks.learn`, :mod:`pgm.sim.play`).  Each stage's result is written by
:mod:`pgm.io` and read back by the next (``pgm segment --out-library/--out-sequences``,
``pgm induce --library --out-grammar``, ``pgm learn --out-policy``, ``pgm sim play``).

* :func:`learn_library` — segment a task's demonstrations and name the primitives;
* :func:`majority_names` — on simulated data with ground truth, each learned primitive is named
  by a majority vote of the true labels over the samples of its MAP segments (so the name is a
  *reading* of the truth, reported as such); :func:`generic_names` otherwise (``p0``, ``p1``,
  ... in order of first use), which the user maps with ``--keywords``;
* :func:`equal_up_to_names` — whether two lists of sequences are the same up to a bijective
  renaming of the symbols;
* :func:`induce_grammar` — the induction stage on learned sequences with the library's
  connectivity (:func:`pgm.connectivity.primitive_connectivity`);
* :func:`language_equals` — whether a grammar's language is exactly a given set of sentences;
* :func:`refit_library` — the executed library in absolute positions.

The policy file of ``pgm learn --out-policy`` is :func:`pgm.io.save_policy` /
:func:`pgm.io.load_policy`.

This package does not import :mod:`pgm.sim`; the tasks are duck-typed (the attributes named in
each docstring; :class:`pgm.sim.tasks.SegmentationTask` and ``InductionTask`` have them).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from pgm.errors import ConfigError, DataError

#: ProbS settings used when a task names none (``task.meta["probs"]`` overrides them)
DEFAULT_PROBS = {"method": "probs", "max_iter": 30, "init": "auto"}
MAJORITY = "majority vote of the true labels over each primitive's MAP segments (simulated ground truth)"
GENERIC = "generic names p0, p1, ... in order of first use (map them with --keywords)"

__all__ = ["LibraryResult", "learn_library", "majority_names", "generic_names", "equal_up_to_names", "name_result",
           "write_library_files", "read_library_files", "check_sequences", "task_probs_settings",
           "write_segmentation_files",
           "induce_grammar", "language_equals", "refit_library"]


@dataclass(frozen=True)
class LibraryResult:
    """What the segmentation stage hands on: the named ``library``, one primitive ``sequences``
    per demonstration, the ProbS ``segmentation`` result, how the primitives were named
    (``naming``), the ``dof_sets`` of the categories and the headline ``figures``."""

    library: object
    sequences: list
    segmentation: object
    naming: str
    dof_sets: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)


def _sample_labels(true_boundaries, true_labels, T: int) -> list[str]:
    edges = [0] + [int(v) for v in true_boundaries] + [T]
    if len(true_labels) != len(edges) - 1:
        raise DataError(f"{len(true_labels)} true labels for {len(edges) - 1} true segments")
    out = []
    for i, name in enumerate(true_labels):
        out += [str(name)] * (edges[i + 1] - edges[i])
    return out


def majority_names(segmentations, lengths, true_boundaries, true_labels, n_primitives: int) -> tuple[str, ...]:
    """Name primitive ``k`` by the true label that covers most samples of the MAP segments
    labelled ``k`` (``segmentations``: per demo ``[(start, stop, k), ...]``; ``lengths``: samples
    per demo).  A name claimed by several primitives goes to the one with most samples; the
    others get ``NAME_2``, ``NAME_3``, ...; an unused primitive is ``unused_K``."""
    votes = [Counter() for _ in range(n_primitives)]
    for seg, T, b, lab in zip(segmentations, lengths, true_boundaries, true_labels):
        truth = _sample_labels(b, lab, int(T))
        for s, e, k in seg:
            votes[int(k)].update(truth[int(s):int(e)])
    best = [(v.most_common(1)[0] if v else (None, 0)) for v in votes]
    names = [None] * n_primitives
    taken: Counter = Counter()
    for k in sorted(range(n_primitives), key=lambda k: -best[k][1]):
        name = best[k][0] or f"unused_{k}"
        taken[name] += 1
        names[k] = name if taken[name] == 1 else f"{name}_{taken[name]}"
    return tuple(names)


def generic_names(segmentations, n_primitives: int) -> tuple[str, ...]:
    """``p0, p1, ...`` in the order the primitives are first used (unused ones last)."""
    order = list(dict.fromkeys(int(k) for seg in segmentations for _, _, k in seg))
    order += [k for k in range(n_primitives) if k not in order]
    names = [None] * n_primitives
    for i, k in enumerate(order):
        names[k] = f"p{i}"
    return tuple(names)


def equal_up_to_names(a: Sequence[Sequence[str]], b: Sequence[Sequence[str]]) -> bool:
    """True when ``b`` is ``a`` with every symbol renamed by one bijection."""
    if len(a) != len(b):
        return False
    fwd, bwd = {}, {}
    for x, y in zip(a, b):
        if len(x) != len(y):
            return False
        for s, t in zip(x, y):
            if fwd.setdefault(s, t) != t or bwd.setdefault(t, s) != s:
                return False
    return True


def _probs_settings(task, overrides) -> dict:
    settings = {**DEFAULT_PROBS, **dict(getattr(task, "meta", {}).get("probs", {}))}
    settings.setdefault("init", getattr(task, "init", "auto"))
    settings.update(overrides or {})
    return settings


def learn_library(task, *, seed: int = 0, settings: Mapping | None = None, names: Sequence[str] | None = None) -> LibraryResult:
    """Segment ``task``'s demonstrations with ProbS and name the primitives.

    ``task`` provides ``demos``, ``candidates`` (or ``heuristic`` + ``with_candidates()``),
    ``translation_invariant``, ``meta`` (``"probs"``: ProbS settings of
    :func:`pgm.inference.tasks.segment`; ``"categories"``: DoF sets) and optionally the ground
    truth ``true_boundaries``/``true_labels`` (then names by :func:`majority_names`).
    ``names`` overrides the naming (one per primitive)."""
    from pgm.metrics import ground_truth_scores
    from pgm.promp import Library

    from .tasks import segment

    if task.candidates is None:
        task = task.with_candidates()
    st = _probs_settings(task, settings)
    ti = bool(st.pop("translation_invariant", task.translation_invariant))
    result, _ = segment(task.demos, task.candidates, translation_invariant=ti, seed=seed, **st)
    K = result.n_primitives
    truth = task.true_boundaries is not None and task.true_labels is not None
    names, naming = name_result(result, task, names)
    library = refit_library(task.demos, result, names) if ti else Library(result.library.promps, result.library.weights, names)
    seqs = [tuple(names[int(k)] for _, _, k in seg) for seg in result.segmentations]
    figures = {"n_primitives": K, "iterations": result.n_iter, "naming": naming,
               "mean_candidates": sum(int(c.numel()) for c in task.candidates) / len(task.demos)}
    if truth:
        sc = ground_truth_scores(result, task)
        figures.update(boundary_f1=sc["boundary_f1"], ari=sc["ari"],
                       sequences_equal_truth=equal_up_to_names(seqs, [tuple(t) for t in task.true_labels]),
                       n_true_primitives=len({n for lab in task.true_labels for n in lab}))
    dof_sets = {k: list(v) for k, v in dict(getattr(task, "meta", {}).get("categories") or {}).items()}
    return LibraryResult(library, seqs, result, naming, dof_sets or {"all": list(range(library.n_dof))}, figures)


def name_result(result, task=None, names: Sequence[str] | None = None) -> tuple[tuple, str]:
    """``(names, naming)`` for a segmentation ``result``: the given ``names``, else by
    :func:`majority_names` when ``task`` has ground truth, else :func:`generic_names`."""
    K = result.n_primitives
    if names is not None:
        names = tuple(str(n) for n in names)
        if len(names) != K:
            raise ConfigError(f"{len(names)} names for {K} learned primitives")
        return names, "given by the user"
    if task is not None and task.true_boundaries is not None and task.true_labels is not None:
        return majority_names(result.segmentations, [x.shape[0] for x in task.demos], task.true_boundaries,
                              task.true_labels, K), MAJORITY
    return generic_names(result.segmentations, K), GENERIC


def refit_library(demos, result, names, n_basis: int = 10):
    """The library handed on to execution: one ProMP per learned primitive fitted on the
    demonstrations' samples of its MAP segments (``x[start:stop + 1]``, absolute positions), with
    the mixing weights of ``result``.  A translation-invariant segmentation describes segment
    *shapes*; a robot executes absolute joint positions, so the executed primitives are refitted."""
    from pgm.promp import Library, ProMP

    pieces = {k: [] for k in range(result.n_primitives)}
    for x, seg in zip(demos, result.segmentations):
        for s, e, k in seg:
            pieces[int(k)].append(x[int(s): min(int(e) + 1, x.shape[0])])
    promps = []
    for k in range(result.n_primitives):
        if not pieces[k]:
            raise DataError(f"primitive {names[k]!r} has no segment to fit")
        promps.append(ProMP.fit(pieces[k], n_basis=n_basis))
    return Library(tuple(promps), result.library.weights, tuple(names))


def write_library_files(result, names, dof_sets, library_path=None, sequences_path=None, header: str | None = None,
                        library=None) -> dict:
    """Write a segmentation ``result`` as the pipeline's files: the library with ``names`` and the
    categories' ``dof_sets`` (:func:`pgm.io.save_library`) and one line of primitive names per
    demonstration (:func:`pgm.io.save_sequences`), each atomically; returns what was written."""
    from pgm.io import save_library, save_sequences
    from pgm.promp import Library

    if library is None:
        library = Library(result.library.promps, result.library.weights, tuple(names))
    seqs = [tuple(names[int(k)] for _, _, k in seg) for seg in result.segmentations]
    out = {}
    if library_path is not None:
        save_library(library_path, library, categories={k: list(v) for k, v in dof_sets.items()})
        out["library"] = str(library_path)
    if sequences_path is not None:
        save_sequences(sequences_path, seqs, header=header)
        out["sequences"] = str(sequences_path)
    return out


def task_probs_settings(task, given: Mapping) -> dict:
    """The task's ProbS settings (``task.meta["probs"]``) for the options of ``pgm segment`` left
    at their defaults in ``given`` (``n_basis``, ``temperature``, ``init`` None;
    ``transition_prob`` 0.2)."""
    st = dict(getattr(task, "meta", {}).get("probs") or {}) if task is not None else {}
    out = {k: st[k] for k in ("n_basis", "temperature", "init") if k in st and given.get(k) is None}
    if "transition_prob" in st and given.get("transition_prob") == 0.2:
        out["transition_prob"] = st["transition_prob"]
    return out


def write_segmentation_files(result, task, demos, translation_invariant: bool, library_path=None,
                             sequences_path=None) -> dict:
    """``pgm segment --out-library/--out-sequences``: name the primitives (:func:`name_result`),
    refit them in absolute positions when segments were compared up to translation
    (:func:`refit_library`) and write both files; returns ``files``, ``primitive_names``, ``naming``
    (nothing, ``{}``, when neither path is given)."""
    if library_path is None and sequences_path is None:
        return {}
    names, naming = name_result(result, task)
    meta = getattr(task, "meta", None) or {}
    dofs = meta.get("categories") or {"all": list(range(demos[0].shape[1]))}
    lib = refit_library(demos, result, names) if translation_invariant else None
    files = write_library_files(result, names, dofs, library_path, sequences_path,
                                header=f"pgm segment: primitive names by {naming}", library=lib)
    return {"files": files, "primitive_names": list(names), "naming": naming}


def read_library_files(library_path, sequences_path=None) -> tuple:
    """``(library, dof_sets, sequences)`` read back from the pipeline's files (``sequences`` is
    ``None`` without a path); a sequence naming a primitive the library lacks is a DataError."""
    from pgm.io import load_library, load_library_categories, load_sequences

    library = load_library(library_path)
    if library.names is None:
        raise DataError(f"{library_path}: the library has no primitive names")
    dof_sets = load_library_categories(library_path) or {"all": list(range(library.n_dof))}
    seqs = None
    if sequences_path is not None:
        seqs = load_sequences(sequences_path)
        check_sequences(seqs, library, str(sequences_path))
    return library, dof_sets, seqs


def check_sequences(sequences, library, source: str = "sequences") -> None:
    """DataError naming the first primitive of ``sequences`` that ``library`` does not have."""
    names = set(library.names or ())
    if not names:
        raise DataError("the library has no primitive names to match the sequences")
    for i, seq in enumerate(sequences):
        for s in seq:
            if s not in names:
                raise DataError(f"{source}: line {i + 1} names primitive {s!r}, which is not in the library "
                                f"({', '.join(sorted(names))})")


def induce_grammar(task, library, dof_sets: Mapping[str, Sequence[int]], *, seed: int = 0, **kwargs):
    """Grammar induction (:func:`pgm.inference.tasks.induce`) on ``task.sequences`` with the
    categories and connectivity of ``library`` (§4.3–4.4); returns ``(InductionResult,
    PrimitiveConnectivity)``.  ``task`` provides what ``induce`` needs (an ``InductionTask``)."""
    from pgm.connectivity import primitive_connectivity

    from .tasks import induce

    check_sequences(task.sequences, library)
    dofs = {k: [int(d) for d in v] for k, v in dof_sets.items()}
    bad = [d for v in dofs.values() for d in v if not 0 <= d < library.n_dof]
    if bad:
        raise DataError(f"category DoF {bad[0]} does not exist in a library of {library.n_dof} DoFs")
    pc = primitive_connectivity(library, task.sequences, dofs)
    task = dataclasses.replace(task, primitive_connectivity=pc) if dataclasses.is_dataclass(task) else task
    result, _ = induce(task, pc.connectivity, seed=seed, **kwargs)
    return result, pc


def language_equals(grammar, sentences, tol: float = 1e-9) -> bool:
    """True when ``grammar`` gives every sentence of ``sentences`` positive probability and their
    probabilities sum to one (so it produces nothing else)."""
    from pgm.errors import UnknownTerminalError
    from pgm.parse import log_probability

    uniq = sorted({tuple(s) for s in sentences})
    try:
        lp = log_probability(grammar, uniq)
    except UnknownTerminalError:
        return False
    if not bool((lp > float("-inf")).all()):
        return False
    return abs(float(lp.exp().sum()) - 1.0) < max(tol, 1e-6)
