"""Segmentation tasks with ground truth, looked up by name.

A task generator returns a :class:`SegmentationTask`: demonstrations, optional candidate
transition points, the heuristic that finds candidates when none are given, and the true
boundaries and labels for scoring.  Generators live in their own modules and are registered
here by import path, so that ``load_task(name)`` imports only what it needs.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import Any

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


# name -> "module:function"; the function takes ``seed`` (and optional keyword arguments).
SEGMENTATION_TASKS = {
    "letters": "pgm.sim.letters:make_task",
    "chair": "pgm.sim.chair:make_task",
    "lasa": "pgm.sim.lasa:make_task",
    "table-tennis": "pgm.sim.table_tennis:make_task",
}


def task_names() -> list[str]:
    return sorted(SEGMENTATION_TASKS)


def load_task(name: str, seed: int = 0, **kwargs) -> SegmentationTask:
    """Generate the named task's demonstrations with ground truth."""
    try:
        target = SEGMENTATION_TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown segmentation task {name!r} (known: {', '.join(task_names())})") from None
    module_name, func = target.split(":")
    return getattr(importlib.import_module(module_name), func)(seed=seed, **kwargs)
