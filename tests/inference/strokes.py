"""Test data shared by the ProbS temperature tests: minimum-jerk strokes whose speed dips to 0
between them (so the signal temperature is known exactly)."""

import torch

DT = torch.float64


def minimum_jerk_strokes(n: int = 5, L: int = 40) -> torch.Tensor:
    """``n`` minimum-jerk strokes of ``L`` samples each in 2-D, alternating direction; (n L, 2)."""
    tau = torch.linspace(0, 1, L + 1, dtype=DT)[:-1]
    s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
    pieces, pos = [], torch.zeros(2, dtype=DT)
    for k in range(n):
        d = torch.tensor([1.0, (-1.0) ** k], dtype=DT)
        pieces.append(pos + s[:, None] * d)
        pos = pos + d
    return torch.cat(pieces)
