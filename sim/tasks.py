"""The registry of every built-in task, as data.

Each task is a :class:`TaskSpec`: a name, a kind, the ``module:function`` that builds its data
(imported only when the task is loaded) and its settings.  Kinds:

* ``"segmentation"`` — demonstrations with ground truth for ``pgm segment`` (letters, chair,
  lasa, table-tennis); the loader returns a :class:`SegmentationTask`.
* ``"demos"`` — simulated demonstrations with ground truth for ``pgm sim demos`` (tictactoe,
  toolbox, table-tennis); also a :class:`SegmentationTask`.
* ``"induction"`` — primitive sequences for ``pgm induce`` (tictactoe turns, toolbox): the true
  labels of the simulated demonstrations, the ProMP connectivity and the search settings
  (priors' η, operator weights, steps, chains, initial grammar); an :class:`InductionTask`.
* ``"rl"`` — reward tasks for ``pgm learn`` (anbn, tictactoe, cleaning) with their learner
  settings (iterations, samples, trials; NPG's Rprop rates and trust region, REINFORCE's rate);
  an :class:`RLTask` whose ``stages`` are the models' tasks (:mod:`pgm.models`; cleaning: the
  curriculum over the number of markers).

Public API::

    from pgm.sim import tasks
    tasks.names(kind="rl")                    # ['anbn', 'tictactoe', 'cleaning']
    spec = tasks.get("toolbox", kind="induction")
    task = spec.load(seed=0)                  # or tasks.load("toolbox", kind="induction")

The algorithms that run a task (:mod:`pgm.inference.tasks`) take the loaded objects, never
names, so ``pgm.inference`` does not depend on this module.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import torch

from pgm.errors import ConfigError


@dataclass(frozen=True)
class SegmentationTask:
    """Demonstrations of one task, with ground truth where known.

    Attributes
    ----------
    name: task name (``letters``, ``chair``, ...).
    demos: list of ``(T_i, D)`` float64 tensors.
    candidates: per demo a sorted long tensor of interior candidate indices, or ``None`` to let
        ``heuristic`` find them.
    heuristic: name of the candidate heuristic in :mod:`pgm.segments` and its keyword arguments.
    true_boundaries: per demo, a sorted long tensor of the interior true transition indices.
    true_labels: per demo, the list of primitive names of its true segments, in order.
    translation_invariant: whether segments should be compared up to translation.
    dt: the sampling interval in seconds.
    dof_names: names of the D columns.
    init: the ProbS start suited to the task (:class:`inference.probs.ProbS` ``init``):
        ``"auto"``, or ``"rests"`` for demonstrations of one fixed sequence of phases.
    tolerance: boundary tolerance in samples for scoring (:func:`pgm.metrics.boundary_f1`): how
        far a found transition may lie from the true one — about the precision of the task's
        candidate heuristic.
    meta: anything else a generator wants to keep (words, seeds, ...).
    """

    name: str
    demos: list[torch.Tensor]
    candidates: list[torch.Tensor] | None = None
    heuristic: str | None = None
    heuristic_params: dict[str, Any] = field(default_factory=dict)
    true_boundaries: list[torch.Tensor] | None = None
    true_labels: list[list[str]] | None = None
    translation_invariant: bool = False
    dt: float = 0.01
    dof_names: tuple[str, ...] = ()
    tolerance: int = 3
    init: str = "auto"
    meta: dict[str, Any] = field(default_factory=dict)

    def with_candidates(self) -> "SegmentationTask":
        """This task with every demonstration's candidates found by its own ``heuristic``
        (:func:`pgm.segments.find_candidates` with ``heuristic_params``)."""
        if self.heuristic is None:
            raise ConfigError(f"task {self.name!r} names no candidate heuristic")
        from pgm.segments import find_candidates

        return dataclasses.replace(
            self, candidates=[find_candidates(x, self.heuristic, **self.heuristic_params) for x in self.demos])


@dataclass
class InductionTask:
    """Sequences, connectivity and the search settings of one grammar-induction problem.

    Attributes
    ----------
    name: task name (``tictactoe``, ``toolbox``, or ``data`` for a user's file).
    sequences: the primitive sequences (tuples of terminal names).
    eta_rules, eta_productions, eta_length: the priors' η_R, desired productions per rule and
        η_r (:func:`pgm.models.grammar_prior.make_prior`).
    weights: the operator weights η_op (merge, split, chunk, insert).
    steps: MH steps per chain.
    primitive_connectivity: a :class:`pgm.connectivity.PrimitiveConnectivity` restricting the
        operators, or ``None`` (unrestricted).
    chains: independent MH chains (one score cache).
    init: MH's initial grammar: ``"lgg"`` (GR 4.6) or ``"beam"`` (the beam-search grammar).
    """

    name: str
    sequences: list
    eta_rules: float
    eta_productions: float
    eta_length: float
    weights: dict
    steps: int
    primitive_connectivity: object = None
    extra: dict = field(default_factory=dict)
    chains: int = 1
    init: str = "lgg"


@dataclass(frozen=True)
class RLTask:
    """A reward task: its models (one task, or a curriculum of stages) and learner settings.

    ``stages`` are objects following the :class:`pgm.models.task.Task` protocol (e.g.
    :class:`pgm.models.anbn.AnbnTask`); ``settings`` are the :data:`REGISTRY` entry's settings
    (``iterations``, ``samples``, ``trials``, ``npg``, ``reinforce``, ``record_params``)."""

    name: str
    stages: tuple
    settings: Mapping[str, Any]


@dataclass(frozen=True)
class TaskSpec:
    """One registered task: ``load(seed, **kwargs)`` calls ``loader`` (``"module:function"``)
    with ``*args``, ``seed`` and the keyword arguments."""

    name: str
    kind: str
    loader: str
    description: str
    args: tuple = ()
    settings: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def load(self, seed: int = 0, **kwargs):
        """Build the task's data (demonstrations, sequences or models) for ``seed``."""
        module_name, func = self.loader.split(":")
        return getattr(importlib.import_module(module_name), func)(*self.args, seed=seed, **kwargs)


KINDS = ("segmentation", "demos", "induction", "rl")
# how an unknown name of each kind is reported (the CLI's messages)
_UNKNOWN = {"segmentation": "unknown segmentation task {name!r} (known: {known})",
            "demos": "unknown demonstration task {name!r} (known: {known})",
            "induction": "unknown induction task {name!r} (known: {known})",
            "rl": "unknown task {name!r} (choose one of {known})"}

_UNIFORM_OPERATORS = {"merge": 1.0, "split": 1.0, "chunk": 1.0, "insert": 1.0}
# the induction settings of a user's sequences file (``pgm induce --data``)
DATA_INDUCTION_SETTINGS = MappingProxyType(dict(eta_rules=5.0, eta_productions=2.0, eta_length=3.0,
                                                weights=_UNIFORM_OPERATORS, steps=400))


def _spec(name, kind, loader, description, args=(), **settings) -> TaskSpec:
    return TaskSpec(name, kind, loader, description, tuple(args), MappingProxyType(settings))


REGISTRY: tuple[TaskSpec, ...] = (
    # --- segmentation (pgm segment --task) ---------------------------------------------------
    _spec("chair", "segmentation", "pgm.sim.chair:make_task", "robot wrist assembling a chair (§3.4)"),
    _spec("lasa", "segmentation", "pgm.sim.lasa:make_task", "words written with LASA handwriting letters"),
    _spec("letters", "segmentation", "pgm.sim.letters:make_task", "handwritten words of the letters a, u, y (§3.4.1)"),
    _spec("table-tennis", "segmentation", "pgm.sim.table_tennis:make_task", "table tennis strokes (§3.4.3)"),
    # --- demonstrations (pgm sim demos --task) -----------------------------------------------
    _spec("tictactoe", "demos", "pgm.sim.demos:tictactoe_demos", "Panda tic-tac-toe turns (GR 4.6)"),
    _spec("toolbox", "demos", "pgm.sim.demos:toolbox_demos", "Panda toolbox handovers (§4.7.2)"),
    _spec("table-tennis", "demos", "pgm.sim.tasks:table_tennis_demos", "table tennis strokes (§3.4.3)"),
    # --- grammar induction (pgm induce --task) -----------------------------------------------
    # tictactoe: 8 independent chains of 400 steps (one score cache): the posterior is flat around
    # its non-generalising mode, and one chain visits a small grammar of GR 4.7's fit in 3 of 8
    # seeds (8 chains: 6 of 8; docs/induction.md)
    _spec("tictactoe", "induction", "pgm.sim.tasks:make_induction_task", "15 simulated tic-tac-toe turns (§4.7.1)",
          ("tictactoe",), eta_rules=5.0, eta_productions=2.0, eta_length=3.0, weights=_UNIFORM_OPERATORS,
          steps=400, chains=8),
    # toolbox: MH starts from the beam-search grammar (the plain chain from GR 4.6, init="lgg",
    # does not abstract the board and screw turns in 400 steps; docs/induction.md)
    _spec("toolbox", "induction", "pgm.sim.tasks:make_induction_task", "3 simulated toolbox handovers (§4.7.2)",
          ("toolbox",), eta_rules=9.0, eta_productions=2.0, eta_length=2.0,
          weights={"merge": 1.0, "split": 1.0, "chunk": 2.0, "insert": 2.0}, steps=400, init="beam"),
    # --- reinforcement learning (pgm learn --task) -------------------------------------------
    # iterations, samples, trials (cleaning: iterations per curriculum stage, samples per board);
    # npg: Rprop initial and largest rates (tictactoe also a trust region per state, so that the
    # opening does not commit first); reinforce: the constant learning rate
    _spec("anbn", "rl", "pgm.sim.tasks:make_anbn_task", "a^n b^n with a desired length (§5.2.1)",
          iterations=100, samples=500, trials=50, npg=dict(rate_init=0.2, rate_max=1.0),
          reinforce=dict(learning_rate=1e-2), record_params=True),
    _spec("tictactoe", "rl", "pgm.sim.tasks:make_tictactoe_task", "tic-tac-toe against a blocking opponent (§5.2.2)",
          iterations=150, samples=100, trials=10,
          npg=dict(rate_init=1.0, rate_max=2.0, min_prob=1e-4, max_kl=0.3),
          reinforce=dict(learning_rate=5e-2), record_params=False),
    _spec("cleaning", "rl", "pgm.sim.tasks:make_cleaning_task", "bimanual board cleaning, curriculum (§5.2.3)",
          iterations=25, samples=4, trials=1, npg=dict(rate_init=0.5, rate_max=1.0),
          reinforce=dict(learning_rate=2e-2), record_params=False),
)


def names(kind: str | None = None) -> list[str]:
    """The registered task names of ``kind`` in registry order (all kinds: each name once)."""
    if kind is not None and kind not in KINDS:
        raise ConfigError(f"unknown task kind {kind!r} (known: {', '.join(KINDS)})")
    return list(dict.fromkeys(s.name for s in REGISTRY if kind is None or s.kind == kind))


def get(name: str, kind: str | None = None) -> TaskSpec:
    """The :class:`TaskSpec` named ``name`` (of ``kind``; required when several kinds share it)."""
    found = [s for s in REGISTRY if s.name == name and (kind is None or s.kind == kind)]
    if not found:
        if kind is None:
            raise ConfigError(f"unknown task {name!r} (known: {', '.join(names())})")
        raise ConfigError(_UNKNOWN[kind].format(name=name, known=", ".join(names(kind))))
    if len(found) > 1:
        raise ConfigError(f"task {name!r} exists as {', '.join(s.kind for s in found)}; name the kind")
    return found[0]


def load(name: str, kind: str | None = None, seed: int = 0, **kwargs):
    """``get(name, kind).load(seed, **kwargs)``."""
    return get(name, kind).load(seed=seed, **kwargs)


def task_names() -> list[str]:
    """The segmentation tasks' names (sorted)."""
    return sorted(names("segmentation"))


def load_task(name: str, seed: int = 0, **kwargs) -> SegmentationTask:
    """Generate the named segmentation task's demonstrations with ground truth."""
    return load(name, "segmentation", seed=seed, **kwargs)


# --- loaders ----------------------------------------------------------------------------------
def table_tennis_demos(seed: int = 0, n: int | None = None) -> SegmentationTask:
    """The table-tennis strokes (:func:`pgm.sim.table_tennis.make_task`), ``n`` of them if given."""
    from pgm.sim.table_tennis import make_task

    return make_task(seed=seed) if n is None else make_task(seed=seed, n_demos=n)


def load_demo_task(name: str, seed: int = 0, n: int | None = None) -> SegmentationTask:
    """A demonstration task (kind ``demos``) with ``n`` demonstrations (default per task)."""
    return load(name, "demos", seed=seed, n=n)


def save_task_npz(task: SegmentationTask, path) -> None:
    """Write a task's demonstrations with their ground truth: the .npz format of DESIGN.md
    (``demo_000``, ...) plus ``boundaries_000``, ... (true interior boundaries), ``labels_json``
    (a JSON string: one list of primitive names per demo), ``dof_names_json`` and ``dt``."""
    import numpy as np

    from pgm.io import save_demos

    extra = {f"boundaries_{i:03d}": b.numpy() for i, b in enumerate(task.true_boundaries)}
    extra["labels_json"] = np.array(json.dumps(task.true_labels))
    extra["dof_names_json"] = np.array(json.dumps(list(task.dof_names)))
    extra["dt"] = np.array(task.dt)
    # what the pipeline needs to segment the file like the task (candidate heuristic, ProbS
    # settings, categories): read back by load_task_npz
    extra["task_json"] = np.array(json.dumps({
        "name": task.name, "heuristic": task.heuristic, "heuristic_params": task.heuristic_params,
        "tolerance": task.tolerance, "translation_invariant": task.translation_invariant, "init": task.init,
        "categories": task.meta.get("categories"), "probs": task.meta.get("probs")}))
    save_demos(path, task.demos, **extra)


def load_data_task(path, find_candidates: bool = False) -> tuple:
    """``(demos, candidates, task)`` of a demonstrations file (``pgm segment --data``): ``task``
    is :func:`load_task_npz`'s (``None`` without ground truth), its demonstrations and candidates
    then come from it."""
    from pgm.io import load_demos

    task = load_task_npz(path, find_candidates)
    if task is None:
        return (*load_demos(path), None)
    return task.demos, task.candidates, task


def load_task_npz(path, find_candidates: bool = False) -> SegmentationTask | None:
    """The task written by :func:`save_task_npz` (demonstrations, ground truth, heuristic, ProbS
    settings, categories), or ``None`` for an .npz without ground truth (plain demonstrations).
    With ``find_candidates`` a file without candidates gets its heuristic's (``with_candidates``)."""
    import numpy as np

    from pgm.errors import FileFormatError
    from pgm.io import _load_npz, load_demos

    demos, candidates = load_demos(path)
    arrays = _load_npz(path)
    if "labels_json" not in arrays:
        return None
    try:
        labels = json.loads(str(arrays["labels_json"][()]))
        info = json.loads(str(arrays["task_json"][()])) if "task_json" in arrays else {}
        bounds = [torch.as_tensor(np.asarray(arrays[f"boundaries_{i:03d}"]), dtype=torch.long) for i in range(len(demos))]
    except (KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(path, f"bad ground truth ({exc})") from None
    if len(labels) != len(demos) or any(len(l) != len(b) + 1 for l, b in zip(labels, bounds)):
        raise FileFormatError(path, "labels_json does not match the demonstrations' boundaries")
    meta = {k: info[k] for k in ("categories", "probs") if info.get(k) is not None}
    task = SegmentationTask(name=info.get("name", "data"), demos=demos, candidates=candidates,
                            heuristic=info.get("heuristic"), heuristic_params=dict(info.get("heuristic_params") or {}),
                            true_boundaries=bounds, true_labels=[list(l) for l in labels],
                            translation_invariant=bool(info.get("translation_invariant", False)),
                            dt=float(arrays["dt"]) if "dt" in arrays else 0.01, tolerance=int(info.get("tolerance", 3)),
                            init=info.get("init", "auto"), meta=meta)
    return task.with_candidates() if find_candidates and candidates is None and task.heuristic else task


def library_connectivity(segments: dict, sequences, categories, n_basis: int = 8):
    """Fit one ProMP per label (``segments``: label -> segments) and compute the categories and
    connectivity of the primitives (§4.3–4.4, :func:`pgm.connectivity.primitive_connectivity`)."""
    from pgm.connectivity import primitive_connectivity
    from pgm.promp import Library, ProMP

    labels = tuple(sorted(segments))
    lib = Library(tuple(ProMP.fit(segments[n], n_basis=n_basis) for n in labels), names=labels)
    return primitive_connectivity(lib, sequences, categories)


def induction_task(sequences, primitive_connectivity=None, *, name: str = "data", **settings) -> InductionTask:
    """An :class:`InductionTask` for given sequences with :data:`DATA_INDUCTION_SETTINGS`
    (overridden by ``settings``)."""
    settings = {**DATA_INDUCTION_SETTINGS, **settings}
    settings["weights"] = dict(settings["weights"])
    return InductionTask(name, list(sequences), primitive_connectivity=primitive_connectivity, **settings)


def make_induction_task(name: str, seed: int = 0, *, connectivity: bool = True) -> InductionTask:
    """A built-in induction task: the true label sequences of the simulated demonstrations
    (:func:`pgm.sim.demos.make_demos`) and, with ``connectivity``, one ProMP per label for the
    categories and connectivity; the search settings are the registry's."""
    from pgm.sim.demos import make_demos, segments_by_label, sequences

    settings = dict(get(name, "induction").settings)
    settings["weights"] = dict(settings["weights"])
    demos = make_demos(name, seed=seed)
    seqs = sequences(demos)
    pc = library_connectivity(segments_by_label(demos), seqs, demos.meta["categories"]) if connectivity else None
    return InductionTask(name, seqs, primitive_connectivity=pc, **settings)


def load_induction_task(name: str, seed: int = 0, *, connectivity: bool = True) -> InductionTask:
    """The registered induction task ``name`` (see :func:`make_induction_task`)."""
    return load(name, "induction", seed=seed, connectivity=connectivity)


def make_anbn_task(seed: int = 0, desired_length: float = 10.0) -> RLTask:
    """a^n b^n (GR 5.1) with the reward for the desired length d (:class:`pgm.models.anbn.AnbnTask`)."""
    import math

    from pgm.models.anbn import AnbnTask

    if not (desired_length > 0 and math.isfinite(desired_length)):
        raise ConfigError(f"--desired-length must be positive, got {desired_length}")
    return RLTask("anbn", (AnbnTask(desired_length=desired_length),), get("anbn", "rl").settings)


def make_tictactoe_task(seed: int = 0) -> RLTask:
    """Tic-tac-toe against the blocking opponent (:class:`pgm.models.tictactoe.TicTacToeTask`)."""
    from pgm.models.tictactoe import TicTacToeTask

    return RLTask("tictactoe", (TicTacToeTask(),), get("tictactoe", "rl").settings)


def make_cleaning_task(seed: int = 0, markers=range(2, 10), collision_penalty: float = 5.0,
                       max_markers: int = 9) -> RLTask:
    """Bimanual cleaning on the cell's collision map (:func:`pgm.sim.collision.collision_map`):
    a curriculum of :class:`pgm.models.cleaning.CleaningTask` stages, 2 to 9 markers
    (``max_markers`` < 9: on the sub-grammar of the boards with at most that many markers)."""
    from pgm.models.cleaning import CleaningTask
    from pgm.sim.collision import collision_map

    cmap = collision_map()
    stages = tuple(CleaningTask(cmap, markers=mk, collision_penalty=collision_penalty, max_markers=max_markers)
                   for mk in markers)
    return RLTask("cleaning", stages, get("cleaning", "rl").settings)
