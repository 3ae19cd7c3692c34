"""Figures of merit for segmentations (§3.4).

A *segmentation* of one demonstration is a list of ``(start, end, primitive)`` triples with
half-open time ranges ``[start, end)`` that tile ``[0, T)``; its *boundaries* are the interior
starts.  The functions here are plain numbers-in, numbers-out: they do not fit anything.

* :func:`encoding_bits` — N_τ = |S_τ|·⌈log2 |M|⌉ (§3.4.1, "Encoding lengths").
* :func:`active_transitions` — |S_τ| − 1.
* :func:`boundary_scores` / :func:`boundary_f1` — precision, recall and F1 of predicted
  boundaries against true ones, each true boundary matched to at most one prediction within
  ``tolerance`` samples.
* :func:`adjusted_rand_index` — Hubert & Arabie's ARI of two labellings (per-sample primitive
  labels via :func:`sample_labels`).
* :func:`leave_one_out` — the generic leave-one-out loop of §3.4.1 (the model-specific fitting
  and scoring are passed in; ``inference.probs`` provides them for ProbS libraries).
* :func:`ground_truth_scores` — boundary precision/recall/F1 and ARI of a fitted segmentation
  against a task's ground truth (what ``pgm segment --task`` reports).
* :func:`promp_scores` — how well one ProMP describes its demonstrations: coverage by mean ± 2
  standard deviations and leave-one-out log-likelihoods forwards and reversed (eq. 2.5); the one
  function here that fits (a ProMP per held-out demonstration).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from .errors import DataError

Segmentation = Sequence[tuple[int, int, int]]


def encoding_bits(segmentation: Segmentation, n_primitives: int) -> int:
    """Bits to encode one demonstration: ``len(segmentation) * ceil(log2(n_primitives))``."""
    if n_primitives < 1:
        raise DataError("a library needs at least one primitive")
    return len(segmentation) * math.ceil(math.log2(n_primitives))


def active_transitions(segmentation: Segmentation) -> int:
    """Number of transitions used by a segmentation (segments minus one)."""
    return max(len(segmentation) - 1, 0)


def boundaries(segmentation: Segmentation) -> list[int]:
    """Interior boundaries (the starts of all segments but the first)."""
    return [int(s[0]) for s in list(segmentation)[1:]]


def _match_count(pred: Sequence[int], true: Sequence[int], tolerance: float) -> int:
    """Size of a maximum one-to-one matching with |p - t| <= tolerance.

    For points on a line, scanning both sorted lists and matching each true boundary with the
    earliest still-unmatched prediction within tolerance is optimal (exchange argument).
    """
    p = sorted(int(v) for v in pred)
    t = sorted(int(v) for v in true)
    i = matched = 0
    for tv in t:
        while i < len(p) and p[i] < tv - tolerance:
            i += 1
        if i < len(p) and abs(p[i] - tv) <= tolerance:
            matched += 1
            i += 1
    return matched


def boundary_scores(pred: Sequence[Sequence[int]], true: Sequence[Sequence[int]], tolerance: float = 3
                    ) -> dict:
    """Micro-averaged boundary precision, recall and F1 over several demonstrations.

    ``pred`` and ``true`` are per-demo lists of interior boundary indices.  A prediction counts
    as correct if it is matched one-to-one to a true boundary at most ``tolerance`` samples
    away.  Returns ``{"precision", "recall", "f1", "tp", "n_pred", "n_true"}``; with no
    boundaries on either side all three scores are 1.
    """
    if len(pred) != len(true):
        raise DataError(f"{len(pred)} predicted and {len(true)} true boundary lists")
    tp = sum(_match_count(p, t, tolerance) for p, t in zip(pred, true))
    n_pred = sum(len(p) for p in pred)
    n_true = sum(len(t) for t in true)
    precision = tp / n_pred if n_pred else (1.0 if n_true == 0 else 0.0)
    recall = tp / n_true if n_true else (1.0 if n_pred == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "tp": tp, "n_pred": n_pred, "n_true": n_true}


def boundary_f1(pred, true, tolerance: float = 3) -> float:
    """The F1 of :func:`boundary_scores`."""
    return boundary_scores(pred, true, tolerance)["f1"]


def sample_labels(segmentation: Segmentation, n_samples: int | None = None) -> torch.Tensor:
    """Per-sample primitive labels (long (T,)) of a half-open segmentation tiling [0, T)."""
    segs = list(segmentation)
    if not segs:
        raise DataError("empty segmentation")
    T = int(segs[-1][1]) if n_samples is None else int(n_samples)
    out = torch.full((T,), -1, dtype=torch.long)
    for start, end, k in segs:
        out[int(start):int(end)] = int(k)
    if bool((out < 0).any()):
        raise DataError("segmentation does not cover every sample")
    return out


def adjusted_rand_index(labels_true, labels_pred) -> float:
    """Adjusted Rand index (Hubert & Arabie 1985) of two labellings of the same items.

    Labels may be any hashables (e.g. letter names against primitive indices).  1 for identical
    partitions, about 0 for independent ones.
    """
    a = list(labels_true.tolist() if hasattr(labels_true, "tolist") else labels_true)
    b = list(labels_pred.tolist() if hasattr(labels_pred, "tolist") else labels_pred)
    if len(a) != len(b):
        raise DataError(f"labellings of different lengths ({len(a)} and {len(b)})")
    n = len(a)
    if n < 2:
        return 1.0
    ia = {v: i for i, v in enumerate(dict.fromkeys(a))}
    ib = {v: i for i, v in enumerate(dict.fromkeys(b))}
    table = torch.zeros(len(ia), len(ib), dtype=torch.float64)
    table.index_put_((torch.tensor([ia[v] for v in a]), torch.tensor([ib[v] for v in b])),
                     torch.ones(n, dtype=torch.float64), accumulate=True)

    def comb2(x):
        return (x * (x - 1) / 2).sum()

    sum_ij = comb2(table)
    sum_a = comb2(table.sum(1))
    sum_b = comb2(table.sum(0))
    total = n * (n - 1) / 2
    expected = sum_a * sum_b / total
    maximum = 0.5 * (sum_a + sum_b)
    if float(maximum - expected) == 0.0:
        return 1.0
    return float((sum_ij - expected) / (maximum - expected))


def leave_one_out(n: int, fit: Callable[[list[int]], object], score: Callable[[object, int], float]) -> float:
    """Average held-out score: ``1/n Σ_i score(fit(all but i), i)`` (§3.4.1)."""
    if n < 2:
        raise DataError("leave-one-out needs at least two demonstrations")
    total = 0.0
    for i in range(n):
        model = fit([j for j in range(n) if j != i])
        total += float(score(model, i))
    return total / n


def ground_truth_scores(result, task, tolerance: float | None = None) -> dict:
    """Scores of a segmentation result against a task's ground truth.

    ``result`` provides ``segmentations`` (per demo a list of ``(start, end, k)``) and
    ``boundaries()`` (per demo the interior starts), e.g. a ProbS result; ``task`` provides
    ``demos``, ``true_boundaries`` (per demo the interior true transition indices, or ``None``),
    ``true_labels`` (per demo the names of its true segments, or ``None``) and ``tolerance``, e.g. a
    :class:`pgm.sim.tasks.SegmentationTask`.  Returns ``{}`` without ground truth, else
    ``boundary_f1``, ``boundary_precision``, ``boundary_recall``, ``boundary_tolerance`` (samples;
    default the task's) and, with true labels, ``ari``: the adjusted Rand index of the per-sample
    labels (true segment names against fitted primitive indices).
    """
    out = {}
    if task is None or task.true_boundaries is None:
        return out
    if tolerance is None:
        tolerance = task.tolerance
    sc = boundary_scores(result.boundaries(), [[int(v) for v in b] for b in task.true_boundaries], tolerance)
    out.update(boundary_f1=sc["f1"], boundary_precision=sc["precision"], boundary_recall=sc["recall"],
               boundary_tolerance=tolerance)
    if task.true_labels is not None:
        truth, pred = [], []
        for seg, x, b, lab in zip(result.segmentations, task.demos, task.true_boundaries, task.true_labels):
            T = x.shape[0]
            edges = [0] + [int(v) for v in b] + [T]
            if len(lab) != len(edges) - 1:
                raise DataError(f"{len(lab)} true labels for {len(edges) - 1} true segments")
            for i, name in enumerate(lab):
                truth += [name] * (edges[i + 1] - edges[i])
            pred += sample_labels(seg, T).tolist()
        out["ari"] = adjusted_rand_index(truth, pred)
    return out


def promp_scores(demos: Sequence[torch.Tensor], promp, n_basis: int) -> dict:
    """How well ``promp`` (fitted to ``demos``, all of one length T) describes them.

    ``coverage_2std``: the fraction of samples (over all demonstrations) at which every DoF lies
    inside mean ± 2 std; ``loo_loglik_per_sample`` / ``..._reversed``: the mean over held-out demonstrations
    of log p(τ_i | ProMP fitted to the others, ``n_basis`` basis functions) / T, for τ_i and for τ_i
    played backwards (eq. 2.5); ``loo_forward_beats_reverse``: in how many of them forwards scores
    higher, as ``"k/n"``.
    """
    from .promp import ProMP

    if len(demos) < 2:
        raise DataError("promp_scores needs at least two demonstrations")
    T = demos[0].shape[0]
    if any(d.shape[0] != T for d in demos):
        raise DataError("promp_scores needs demonstrations of one length")
    mean, std = promp.mean(T), promp.std(T)
    inside = ((torch.stack(list(demos)) - mean).abs() <= 2 * std).all(-1).double().mean()
    fwd, rev = [], []
    for i in range(len(demos)):
        held_out = ProMP.fit(list(demos[:i]) + list(demos[i + 1:]), n_basis=n_basis)
        fwd.append(float(held_out.log_prob(demos[i])) / T)
        rev.append(float(held_out.log_prob(demos[i].flip(0))) / T)
    return {
        "coverage_2std": round(float(inside), 4),
        "loo_loglik_per_sample": round(sum(fwd) / len(fwd), 3),
        "loo_loglik_per_sample_reversed": round(sum(rev) / len(rev), 3),
        "loo_forward_beats_reverse": f"{sum(f > r for f, r in zip(fwd, rev))}/{len(fwd)}",
    }
