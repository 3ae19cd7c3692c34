"""Handwritten three-letter words over {a, u, y} (the writing task of §3.4.1).

Every word is one continuous 2-D pen trajectory (board coordinates in centimetres, 100 Hz).  A
letter is a few *strokes* between cusps — points where the pen stops and turns sharply — and each
stroke is a smooth Catmull-Rom curve through jittered control points, traversed with a
the speed of a human writer (the power law v ∝ κ^(-β): slow in tight turns, fast on straight
parts, at rest where letters meet).  Letters are joined
continuously: each letter ends at rest on the baseline (``y`` after closing the loop of its
descender) and the next one's lead-in stroke starts there.

Human-like variation per word: position on the board, size, width, slant, a small rotation,
control-point jitter, stroke durations (speed) and sensor noise.

The true transitions are the cusps between letters; the candidate transitions come from the
curvature heuristic of :mod:`pgm.segments` (cusps and tight turns: the boundaries plus false
candidates inside the letters, about 11 per word).  Letters are compared across positions on
the board, so the task asks for ``translation_invariant`` segment likelihoods.
"""

from __future__ import annotations

import itertools
import math

import torch

from pgm.errors import ConfigError

from .tasks import SegmentationTask

ALPHABET = ("a", "u", "y")

# Strokes of each letter in letter coordinates (x-height 1, baseline y = 0, origin at the
# lead-in's start).  The first point of the first stroke is replaced by the pen position.
_LETTERS = {
    "a": [
        [(0.0, 0.0), (0.35, 0.5), (0.78, 0.85)],
        [(0.78, 0.85), (0.5, 1.02), (0.22, 0.85), (0.12, 0.42), (0.3, 0.04), (0.55, 0.06), (0.74, 0.5),
         (0.82, 1.0)],
        [(0.82, 1.0), (0.8, 0.45), (0.92, 0.0)],
    ],
    "u": [
        [(0.0, 0.0), (0.08, 0.5), (0.18, 1.0)],
        [(0.18, 1.0), (0.15, 0.4), (0.3, 0.03), (0.5, -0.01), (0.68, 0.3), (0.8, 1.0)],
        [(0.8, 1.0), (0.78, 0.45), (0.92, 0.0)],
    ],
    "y": [
        [(0.0, 0.0), (0.2, 0.75), (0.3, 1.0)],
        [(0.3, 1.0), (0.42, 0.55), (0.55, 0.2), (0.68, 0.6), (0.78, 1.0)],
        [(0.78, 1.0), (0.74, 0.15), (0.64, -0.42), (0.48, -0.6), (0.44, -0.38), (0.62, -0.16), (0.92, 0.0)],
    ],
}
_ADVANCE = 1.0  # letter origin spacing (letter units)

WORDS = tuple("".join(w) for w in itertools.product(ALPHABET, repeat=3))


def _catmull_rom(points: torch.Tensor, per_span: int = 40) -> torch.Tensor:
    """Dense samples (M, 2) of the Catmull-Rom spline through points (P, 2)."""
    p = torch.cat([points[:1], points, points[-1:]])
    t = torch.linspace(0, 1, per_span + 1, dtype=torch.float64)[:-1, None]
    spans = []
    for i in range(1, p.shape[0] - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        spans.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                            + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    spans.append(points[-1:])
    return torch.cat(spans)


def _traverse(curve: torch.Tensor, n: int) -> torch.Tensor:
    """n + 1 samples along a dense curve with a minimum-jerk arc-length profile."""
    seg = (curve[1:] - curve[:-1]).norm(dim=-1)
    arc = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(seg, 0)])
    tau = torch.linspace(0, 1, n + 1, dtype=torch.float64)
    s = (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5) * arc[-1]
    idx = torch.searchsorted(arc, s).clamp(1, arc.shape[0] - 1)
    a0, a1 = arc[idx - 1], arc[idx]
    f = ((s - a0) / (a1 - a0).clamp_min(1e-12))[:, None]
    return curve[idx - 1] * (1 - f) + curve[idx] * f


def _traverse_power_law(curve: torch.Tensor, n: int, beta: float) -> torch.Tensor:
    """n + 1 samples along a dense curve, like a writer: the speed follows the power law
    ``v ∝ κ^(-β)`` (slower in tight turns; β = 1/3 is the classical two-thirds law) under a
    bell-shaped envelope that starts and ends at rest."""
    seg = (curve[1:] - curve[:-1]).norm(dim=-1).clamp_min(1e-12)
    arc = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(seg, 0)])
    d1 = torch.gradient(curve, spacing=(arc,), dim=0)[0]
    d2 = torch.gradient(d1, spacing=(arc,), dim=0)[0]
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).abs() / d1.norm(dim=-1).clamp_min(1e-9) ** 3
    u = arc / arc[-1]
    env = (u * (1 - u)).clamp_min(0) ** 0.5 + 1e-3
    speed = env * (kappa + 1.0 / arc[-1]) ** (-beta)
    v_mid = 0.5 * (speed[1:] + speed[:-1])
    t = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(seg / v_mid, 0)])
    tt = torch.linspace(0, float(t[-1]), n + 1, dtype=torch.float64)
    idx = torch.searchsorted(t, tt).clamp(1, t.shape[0] - 1)
    f = ((tt - t[idx - 1]) / (t[idx] - t[idx - 1]).clamp_min(1e-12))[:, None]
    return curve[idx - 1] * (1 - f) + curve[idx] * f


def write_word(word: str, generator: torch.Generator, *, dt: float = 0.01, height: float = 3.0,
               noise: float = 0.01):
    """One pen trajectory of ``word``.

    Returns ``(x (T, 2) float64 cm, boundaries list[int])``: the interior indices where each
    letter after the first starts (the pen stops there).
    """
    def u(lo, hi):
        return lo + (hi - lo) * float(torch.rand((), generator=generator, dtype=torch.float64))

    def nrm(scale, shape=()):
        return scale * torch.randn(shape, generator=generator, dtype=torch.float64)

    size = height * u(0.85, 1.15)
    width = u(0.9, 1.1)
    slant = u(0.1, 0.35)
    rot = float(nrm(0.03))
    origin = torch.tensor([u(0.0, 40.0), u(0.0, 25.0)], dtype=torch.float64)
    speed = u(0.8, 1.25)  # overall writing speed factor

    pieces, boundaries = [], []
    pen = None
    n_total = 0
    for li, letter in enumerate(word):
        if letter not in _LETTERS:
            raise ConfigError(f"letter {letter!r} is not in the alphabet {ALPHABET}")
        shift = torch.tensor([li * _ADVANCE, 0.0], dtype=torch.float64)
        # one smooth movement through all control points of the letter's strokes
        pts = torch.cat([torch.tensor(st if i == 0 else st[1:], dtype=torch.float64)
                         for i, st in enumerate(_LETTERS[letter])])
        pts = pts + nrm(0.025, pts.shape)
        pts = pts * torch.tensor([width, 1.0], dtype=torch.float64) + shift
        if pen is not None:
            pts[0] = pen
        pen = pts[-1].clone()
        curve = _catmull_rom(pts)
        length = float((curve[1:] - curve[:-1]).norm(dim=-1).sum()) * size
        duration = 0.2 * length ** 0.6 * u(0.85, 1.15) / speed
        samples = _traverse_power_law(curve, max(int(round(duration / dt)), 10), u(0.25, 0.4))
        if pieces:
            samples = samples[1:]  # the junction sample is shared with the previous letter
            boundaries.append(n_total - 1)
        pieces.append(samples)
        n_total += samples.shape[0]
    local = torch.cat(pieces)
    c, s = math.cos(rot), math.sin(rot)
    shear = torch.tensor([[1.0, 0.0], [slant, 1.0]], dtype=torch.float64)  # x += slant * y
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    x = (local @ shear) @ R.T * size + origin
    x = x + nrm(noise, x.shape)
    return x, boundaries


def make_task(seed: int = 0, words: tuple[str, ...] | list[str] | None = None, *, n_repeats: int = 1,
              candidates: bool = True, curvature_threshold: float | None = None) -> SegmentationTask:
    """The letters task: the 27 words over {a, u, y} (or ``words``), each written ``n_repeats``
    times with fresh variation.

    ``candidates``: compute candidate transitions with the curvature heuristic (requires
    :mod:`pgm.segments`); otherwise leave them to the caller.  True boundaries are the letter
    junctions; true labels the letters.
    """
    words = WORDS if words is None else tuple(words)
    for w in words:
        if not w or any(ch not in ALPHABET for ch in w):
            raise ConfigError(f"word {w!r} must use only the letters {', '.join(ALPHABET)}")
    g = torch.Generator().manual_seed(int(seed))
    demos, bounds, labels, names = [], [], [], []
    for _ in range(n_repeats):
        for w in words:
            x, b = write_word(w, g)
            demos.append(x)
            bounds.append(torch.tensor(b, dtype=torch.long))
            labels.append(list(w))
            names.append(w)
    params = dict(_HEURISTIC)
    if curvature_threshold is not None:
        params["threshold"] = curvature_threshold
    task = SegmentationTask(
        name="letters", demos=demos, heuristic="curvature", heuristic_params=params,
        true_boundaries=bounds, true_labels=labels, translation_invariant=True, dt=0.01,
        dof_names=("x [cm]", "y [cm]"), meta={"words": names},
    )
    return task.with_candidates() if candidates else task


_HEURISTIC: dict = {"threshold": 5.0, "dt": 0.01, "smooth": 0.01, "min_gap": 0.05}
