"""Candidate heuristics on signals whose transition points are known analytically."""

import math

import pytest
import torch

from pgm import segments
from pgm.errors import ConfigError, DataError

F64 = torch.float64
DT = 0.01


def polyline(corners, n_per_leg=50):
    """Piecewise-linear path through corners at constant speed per leg (corner samples known)."""
    pts, idx = [], []
    for a, b in zip(corners[:-1], corners[1:]):
        s = torch.linspace(0, 1, n_per_leg + 1, dtype=F64)[:-1, None]
        idx.append(len(pts) * 0 + sum(p.shape[0] for p in pts))
        pts.append(torch.tensor(a, dtype=F64) + s * (torch.tensor(b, dtype=F64) - torch.tensor(a, dtype=F64)))
    pts.append(torch.tensor([corners[-1]], dtype=F64))
    return torch.cat(pts), idx[1:]


def test_curvature_finds_corners():
    x, corners = polyline([(0, 0), (1, 0), (1, 1), (0, 1), (0, 2)])
    c = segments.curvature(x, threshold=5.0, dt=DT, smooth=0.02, min_gap=0.1)
    assert c.tolist() == corners
    # straight line: no candidates; circle of radius 2: curvature 0.5 everywhere
    line = torch.linspace(0, 1, 100, dtype=F64)[:, None] * torch.tensor([[1.0, 2.0]], dtype=F64)
    assert segments.curvature(line, threshold=0.1, dt=DT).numel() == 0
    th = torch.linspace(0, math.pi, 200, dtype=F64)
    circle = 2 * torch.stack([torch.cos(th), torch.sin(th)], -1)
    assert segments.curvature(circle, threshold=0.6, dt=DT).numel() == 0


def test_velocity_extrema_of_a_sine():
    t = torch.arange(0, 2.0, DT, dtype=F64)
    x = torch.sin(2 * math.pi * t)[:, None]  # speed |cos| peaks at t = 0.5k, minima at 0.25 + 0.5k
    c = segments.velocity_extrema(x, dt=DT)
    expected = [25, 50, 75, 100, 125, 150, 175]
    assert c.tolist() == expected
    assert segments.velocity_extrema(x, dt=DT, kind="min").tolist() == [25, 75, 125, 175]
    assert segments.velocity_extrema(x, dt=DT, kind="max").tolist() == [50, 100, 150]
    assert segments.velocity_extrema(x, dt=DT, min_gap=0.4).tolist() == [25, 75, 125, 175]  # the slow ones kept


def test_low_velocity_rests():
    # move, rest from 100 to 149, move, rest from 250 to 299, move
    v = torch.ones(400, dtype=F64)
    v[100:150] = 0.0
    v[250:300] = 0.0
    x = torch.cumsum(v, 0)[:, None].repeat(1, 2) * DT
    x[:, 1] *= -1
    edges = segments.low_velocity(x, threshold=0.5, dt=DT)
    # central differences: the velocity is exactly zero at samples 100..148 and 250..298
    assert edges.tolist() == [100, 148, 250, 298]
    centres = segments.low_velocity(x, threshold=0.5, dt=DT, mode="center")
    assert centres.tolist() == [124, 274]
    assert segments.low_velocity(x, threshold=0.5, dt=DT, min_duration=1.0).numel() == 0
    # "all DoF below": one moving DoF prevents a rest
    y = x.clone()
    y[:, 1] = torch.arange(400, dtype=F64) * DT
    assert segments.low_velocity(y, threshold=0.5, dt=DT).numel() == 0


def test_zero_velocity_crossings():
    t = torch.arange(0, 2.0, DT, dtype=F64)
    x = torch.stack([torch.sin(2 * math.pi * t), torch.zeros_like(t)], -1)
    c = segments.zero_velocity_crossings(x, dt=DT)
    # velocity cos(2 pi t) changes sign after t = 0.25, 0.75, 1.25, 1.75
    assert c.tolist() == [26, 76, 126, 176] or c.tolist() == [25, 75, 125, 175]
    noisy = x + 1e-4 * torch.randn(x.shape, dtype=F64, generator=torch.Generator().manual_seed(0))
    assert segments.zero_velocity_crossings(noisy, dt=DT).numel() > 20
    clean = segments.zero_velocity_crossings(noisy, dt=DT, smooth=0.03, deadband=0.1, min_gap=0.2)
    assert clean.numel() == 4 and (clean - torch.tensor([25, 75, 125, 175])).abs().max() <= 2


def test_combine_and_find_candidates():
    a = torch.tensor([10, 50, 90])
    b = torch.tensor([12, 70, 0, 99])
    assert segments.combine(a, b).tolist() == [0, 10, 12, 50, 70, 90, 99]
    assert segments.combine(a, b, n_samples=100).tolist() == [10, 12, 50, 70, 90]
    assert segments.combine(a, b, min_gap=0.05, dt=DT, n_samples=100).tolist() == [10, 50, 70, 90]
    x, corners = polyline([(0, 0), (1, 0), (1, 1)])
    assert segments.find_candidates(x, "curvature", threshold=5.0, dt=DT, smooth=0.02).tolist() == corners
    assert torch.equal(segments.find_candidates(x, "zero_velocity_crossings", dt=DT),
                       segments.zero_velocity_crossings(x, dt=DT))
    with pytest.raises(ConfigError, match="unknown candidate heuristic"):
        segments.find_candidates(x, "magic")
    with pytest.raises(ConfigError, match="does not take"):
        segments.find_candidates(x, "curvature", threshold=1.0, bogus=3)
    with pytest.raises(ConfigError):
        segments.find_candidates(x, "curvature")  # missing threshold


def test_candidates_are_sorted_unique_interior_and_usable():
    g = torch.Generator().manual_seed(1)
    x = torch.cumsum(torch.randn(300, 3, dtype=F64, generator=g), 0)
    for name, kw in [("curvature", dict(threshold=0.5)), ("velocity-extrema", {}),
                     ("low-velocity", dict(threshold=0.8)), ("zero-velocity-crossings", {})]:
        c = segments.find_candidates(x, name, **kw)
        assert c.dtype == torch.long
        assert (c[1:] > c[:-1]).all() and (c > 0).all() and (c < 299).all()
        segments.SegmentGraph(300, c)  # accepted as a graph


def test_bad_trajectories():
    with pytest.raises(DataError, match="too short"):
        segments.curvature(torch.zeros(2, 2, dtype=F64), threshold=1.0)
    x = torch.zeros(10, 2, dtype=F64)
    x[4, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        segments.velocity_extrema(x)
    with pytest.raises(ConfigError, match="dt"):
        segments.velocity_extrema(torch.zeros(10, 2, dtype=F64), dt=0.0)
