"""Words chained from real handwriting: the LASA shapes as letters.

Each "letter" is one of the 7 recorded demonstrations of a LASA handwriting shape (real human
variation in speed, size and form, millimetres), downsampled; a word writes its letters one after
the other, each translated so that it starts where the previous one ended, so the word is one
continuous pen trajectory.  LASA recordings start and end at rest, so letter junctions are
slow, sharply turning points; the candidate transitions come from the curvature heuristic, which
also fires inside the letters (about 10 candidates per three-letter word).  Letters appear at many places, so segments
are compared up to translation (``translation_invariant=True``).
"""

from __future__ import annotations

import itertools

import torch

from pgm.errors import ConfigError

from .tasks import SegmentationTask

DEFAULT_ALPHABET = ("GShape", "NShape", "Sshape")


def make_task(seed: int = 0, alphabet: tuple[str, ...] = DEFAULT_ALPHABET, *, n_letters: int = 3,
              n_words: int | None = None, downsample: int = 10, candidates: bool = True) -> SegmentationTask:
    """Words over ``alphabet`` (LASA shape names), all ``len(alphabet) ** n_letters`` of them or
    ``n_words`` drawn at random; each letter instance is a randomly chosen LASA demonstration."""
    from pgm.datasets import lasa_shape

    if n_letters < 1:
        raise ConfigError("n_letters must be at least 1")
    shapes = {name: [d[::downsample].clone() for d in lasa_shape(name)] for name in alphabet}
    g = torch.Generator().manual_seed(int(seed))
    words = list(itertools.product(alphabet, repeat=n_letters))
    if n_words is not None:
        idx = torch.randperm(len(words), generator=g)[:n_words].tolist()
        words = [words[i] for i in sorted(idx)]
    demos, bounds, labels = [], [], []
    for word in words:
        pen = torch.zeros(2, dtype=torch.float64)
        parts, b, n = [], [], 0
        for li, name in enumerate(word):
            demo = shapes[name][int(torch.randint(len(shapes[name]), (), generator=g))]
            piece = demo - demo[0] + pen
            if li > 0:
                piece = piece[1:]  # the junction sample is shared
                b.append(n - 1)
            parts.append(piece)
            n += piece.shape[0]
            pen = piece[-1]
        demos.append(torch.cat(parts))
        bounds.append(torch.tensor(b, dtype=torch.long))
        labels.append(list(word))
    params = dict(_HEURISTIC)
    task = SegmentationTask(
        name="lasa", demos=demos, heuristic="curvature", heuristic_params=params,
        true_boundaries=bounds, true_labels=labels, translation_invariant=True, dt=0.01 * downsample,
        dof_names=("x [mm]", "y [mm]"), meta={"words": [" ".join(w) for w in words], "alphabet": list(alphabet)},
    )
    return task.with_candidates() if candidates else task


_HEURISTIC = {"threshold": 0.1, "min_gap": 4}  # 1/mm and samples: about 10 candidates per word
