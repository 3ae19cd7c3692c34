"""Collision map of the bimanual cleaning cell (thesis §5.3.3, Figure 5.8).

For every pair (left arm reaching field ``l``, right arm reaching field ``r``) both arms move at
the same time from their home configurations over an approach point down to the field.  The
pair *collides* when, at some time step of the simultaneous motion, a link of the left arm comes
closer than ``margin`` to a link of the right arm.  Two checks compute that distance:

* ``method="capsules"`` (default): an FK capsule model — every link of the Panda is enclosed in
  capsules fitted to its collision mesh (:func:`panda_capsules`), placed by one batched forward
  kinematics pass over all 81 pairs × time steps, and all left/right capsule pairs are compared
  with a vectorised segment–segment distance (:func:`segment_distance`).
* ``method="pybullet"``: pybullet's ``getClosestPoints`` between the two arm bodies (their convex
  collision meshes) after resetting both arms' joints at each time step.

The map ``[l, r]`` is a ``(9, 9)`` bool tensor, cached on disk as JSON under ``$PGM_CACHE_DIR``
(default ``~/.cache/pgm``), keyed by all parameters and the cell geometry.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import torch

from pgm.errors import ConfigError

from . import robots as _robots
from . import scenes as _scenes
from .demos import min_jerk

DTYPE = torch.float64
DEFAULT_MARGIN = 0.01  # metres
DEFAULT_STEPS = 24
GRIPPER_YAW = math.pi / 2  # tool x along world y: the hand's long side points away from the robot
_GEOMETRY_VERSION = 5  # bump when the cell, the motions or the capsule model change
# pybullet loads every collision mesh as its convex hull inflated by this collision margin (the
# URDF importer's default), so its distance between two links is the hull distance less 2 mm
# (measured: tests/sim/test_collision_checks.py compares both on sampled link pairs)
BULLET_MARGIN = 0.001
BAND = 5e-4  # hull bounds within this of the decision threshold are left to pybullet
HULL_ITERS = 24  # Frank-Wolfe steps of the hull bounds before a pair is left to pybullet

__all__ = ["segment_distance", "panda_capsules", "capsule_points", "arm_distance", "cell_collisions", "reach_paths",
           "hull_distance_bounds",
           "pair_distances", "collision_data", "collision_map", "plot_collision_map", "cache_dir"]


# ---------------------------------------------------------------------------- geometry
def segment_distance(p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """Distance between segments ``[p0, p1]`` and ``[q0, q1]`` (all ``(..., 3)``, broadcast), ``(...)``.

    Closest points of two segments with the parameters clamped to [0, 1] (Ericson, *Real-Time
    Collision Detection*, §5.1.9), vectorised; degenerate segments (points) are handled.
    """
    eps = 1e-12
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    a_ok = a > eps
    e_ok = e > eps
    denom = a * e - b * b
    safe_a = torch.where(a_ok, a, torch.ones_like(a))
    safe_e = torch.where(e_ok, e, torch.ones_like(e))
    # general case: s from the infinite-line solution (0 when parallel), clamped
    s = torch.where(denom > eps * torch.clamp(a * e, min=1.0), (b * f - c * e) / torch.where(denom > 0, denom, torch.ones_like(denom)), torch.zeros_like(a))
    s = s.clamp(0.0, 1.0)
    t = (b * s + f) / safe_e
    # t outside [0, 1]: clamp t and recompute s
    s = torch.where(t < 0, (-c / safe_a).clamp(0.0, 1.0), torch.where(t > 1, ((b - c) / safe_a).clamp(0.0, 1.0), s))
    t = t.clamp(0.0, 1.0)
    # degenerate segments
    s = torch.where(a_ok, s, torch.zeros_like(s))
    t = torch.where(a_ok, t, (f / safe_e).clamp(0.0, 1.0))
    t = torch.where(e_ok, t, torch.zeros_like(t))
    s = torch.where(e_ok | ~a_ok, s, (-c / safe_a).clamp(0.0, 1.0))
    c1 = p0 + s.unsqueeze(-1) * d1
    c2 = q0 + t.unsqueeze(-1) * d2
    return (c1 - c2).norm(dim=-1)


def _read_obj_vertices(path: Path) -> torch.Tensor:
    verts = [list(map(float, line.split()[1:4])) for line in path.read_text().splitlines() if line.startswith("v ")]
    return torch.tensor(verts, dtype=DTYPE)


def _rpy_matrix(r, p, y) -> torch.Tensor:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return torch.tensor([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                         [-sp, cp * sr, cp * cr]], dtype=DTYPE)


def _fit_capsule_axis(v: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """A capsule along ``axis`` enclosing the points ``v (M, 3)``: the axis passes through the
    centre of the points' bounding box in the perpendicular plane, the radius is the largest
    distance from it, and the end points are pulled in as far as the caps still enclose every
    point (a point at axial coordinate t and distance d needs t ∈ [a − √(r²−d²), b + √(r²−d²)])."""
    # orthonormal frame (axis, u, w)
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=DTYPE)
    if abs(float(axis @ helper)) > 0.9:
        helper = torch.tensor([0.0, 1.0, 0.0], dtype=DTYPE)
    u = torch.linalg.cross(axis, helper)
    u = u / u.norm()
    w = torch.linalg.cross(axis, u)
    pu, pw, t = v @ u, v @ w, v @ axis
    cu, cw = 0.5 * (pu.max() + pu.min()), 0.5 * (pw.max() + pw.min())
    perp = torch.sqrt((pu - cu) ** 2 + (pw - cw) ** 2)
    r = float(perp.max()) + 1e-4
    s = torch.sqrt((r**2 - perp**2).clamp_min(0.0))
    lo, hi = float((t + s).min()), float((t - s).max())
    if lo > hi:
        lo = hi = 0.5 * (lo + hi)
    centre = cu * u + cw * w
    return centre + lo * axis, centre + hi * axis, r


def _fit_capsules(v: torch.Tensor, parts: int) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """Cover the convex hull of the points ``v`` by ``parts`` capsules: try each principal
    direction, cut the hull into equal-length slabs along it, fit one capsule per slab around the
    slab's vertices (so it encloses that piece of the hull: pybullet collides the mesh's convex
    hull, and capsules around the mesh vertices of each slab alone need not contain it); keep the
    direction whose capsules have the least total volume."""
    _, edges = _hull(v)
    _, _, vh = torch.linalg.svd(v - v.mean(0), full_matrices=False)
    best, best_volume = None, math.inf
    for axis in vh:
        t = v @ axis
        edges_t = torch.linspace(float(t.min()), float(t.max()), parts + 1, dtype=DTYPE)
        caps = []
        for k in range(parts):
            pts = _slab_points(v, edges, t, float(edges_t[k]), float(edges_t[k + 1]))
            if pts.shape[0] == 0:
                continue
            caps.append(_fit_capsule_axis(pts, axis))
        volume = sum(math.pi * r**2 * float((b - a).norm()) + 4 / 3 * math.pi * r**3 for a, b, r in caps)
        if volume < best_volume:
            best, best_volume = caps, volume
    return best


def _hull(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertices ``(H, 3)`` and edges ``(E, 2)`` (indices into them) of the convex hull of ``v``."""
    import numpy as np
    from scipy.spatial import ConvexHull

    hull = ConvexHull(v.numpy())
    tri = hull.simplices
    edges = np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]]), axis=1), axis=0)
    return v, torch.as_tensor(edges, dtype=torch.long)


def _slab_points(v: torch.Tensor, edges: torch.Tensor, t: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """The vertices of (convex hull) ∩ {lo <= t <= hi}: hull vertices inside the slab plus the
    points where hull edges cross its two planes (a convex set is the hull of these)."""
    inside = v[(t >= lo) & (t <= hi)]
    cuts = [inside]
    ta, tb = t[edges[:, 0]], t[edges[:, 1]]
    for plane in (lo, hi):
        cross = (ta - plane) * (tb - plane) < 0
        if bool(cross.any()):
            e = edges[cross]
            lam = ((plane - t[e[:, 0]]) / (t[e[:, 1]] - t[e[:, 0]])).unsqueeze(-1)
            cuts.append(v[e[:, 0]] + lam * (v[e[:, 1]] - v[e[:, 0]]))
    return torch.cat(cuts)


# how many capsules cover each link's mesh (bent links need several)
_SPLIT = {"panda_link0": 2, "panda_link1": 2, "panda_link2": 2, "panda_link3": 2, "panda_link4": 2,
          "panda_link5": 3, "panda_link6": 2, "panda_link7": 2, "panda_hand": 3}


@lru_cache(maxsize=None)
def panda_capsules() -> tuple[tuple[str, tuple, tuple, float], ...]:
    """Capsules around the Panda's links fitted to its collision meshes.

    Returns tuples ``(link_name, end_a (3,), end_b (3,), radius)`` with the end points in the
    link's frame (metres).  Each capsule encloses every vertex of its part of the mesh.
    """
    urdf = Path(_robots.panda().urdf)
    root = ET.parse(urdf).getroot()
    out = []
    for link in root.findall("link"):
        name = link.get("name")
        for col in link.findall("collision"):
            mesh = col.find("geometry/mesh")
            if mesh is None:
                continue
            fname = mesh.get("filename").replace("package://", "")
            v = _read_obj_vertices(urdf.parent / fname)
            origin = col.find("origin")
            if origin is not None:
                xyz = [float(x) for x in origin.get("xyz", "0 0 0").split()]
                rpy = [float(x) for x in origin.get("rpy", "0 0 0").split()]
                v = v @ _rpy_matrix(*rpy).T + torch.tensor(xyz, dtype=DTYPE)
            for a, b, r in _fit_capsules(v, _SPLIT.get(name, 1)):
                out.append((name, tuple(a.tolist()), tuple(b.tolist()), r))
    return tuple(out)


@lru_cache(maxsize=1)
def _hull_vertices() -> tuple[tuple[str, ...], torch.Tensor, torch.Tensor]:
    """The convex hull of each capsule-carrying link's collision mesh, in the link's frame:
    ``(links, vertices (L, 3, V), capsule_link (C,))`` — every hull vertex as a column (a link with fewer than
    ``V`` repeats its own, which changes no support point), and the link index of every capsule
    of :func:`panda_capsules`.  These hulls are what pybullet collides (it loads each mesh as a
    convex hull, inflated by :data:`BULLET_MARGIN`)."""
    import numpy as np
    from scipy.spatial import ConvexHull

    urdf = Path(_robots.panda().urdf)
    root = ET.parse(urdf).getroot()
    caps = panda_capsules()
    links = tuple(dict.fromkeys(c[0] for c in caps))
    pts = {name: [] for name in links}
    for link in root.findall("link"):
        name = link.get("name")
        if name not in pts:
            continue
        for col in link.findall("collision"):
            mesh = col.find("geometry/mesh")
            if mesh is None:
                continue
            v = _read_obj_vertices(urdf.parent / mesh.get("filename").replace("package://", ""))
            origin = col.find("origin")
            if origin is not None:
                xyz = [float(x) for x in origin.get("xyz", "0 0 0").split()]
                rpy = [float(x) for x in origin.get("rpy", "0 0 0").split()]
                v = v @ _rpy_matrix(*rpy).T + torch.tensor(xyz, dtype=DTYPE)
            pts[name].append(v)
    hulls = []
    for name in links:
        v = torch.cat(pts[name])
        hulls.append(v[torch.as_tensor(ConvexHull(v.numpy()).vertices.astype(np.int64))])
    size = max(h.shape[0] for h in hulls)
    out = torch.stack([h[torch.arange(size) % h.shape[0]].T for h in hulls]).contiguous()
    index = {name: k for k, name in enumerate(links)}
    return links, out, torch.tensor([index[c[0]] for c in caps])


def hull_distance_bounds(A: torch.Tensor, B: torch.Tensor, below: float = -math.inf, above: float = math.inf,
                         iters: int = HULL_ITERS, groups: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Certified bounds ``(upper (K,), lower (K,))`` of the distance between the convex hulls of
    the point sets ``A (K, 3, Va)`` and ``B (K, 3, Vb)`` (points as columns), batched over ``K``
    pairs.

    Frank–Wolfe with exact line search on the Minkowski difference ``A − B`` (whose support
    point in a direction is one vertex of ``A`` minus one of ``B``): the iterate ``x`` is always a
    difference of two hull points, so ``|x|`` is an upper bound; for the unit direction
    ``u = x/|x|``, the gap ``min_{a∈A} u·a − max_{b∈B} u·b`` along that separating axis is a lower
    bound (0 when the hulls overlap: the distance is then 0 and ``upper`` goes to 0).  A pair
    stops as soon as ``upper < below`` or ``lower > above`` (all it has to decide), else after
    ``iters`` steps; decided pairs leave the batch every few steps.  ``groups (K,)``: when given,
    a pair also stops once another pair of its group has ``upper < below`` (a caller that only
    asks "does any pair of the group come closer than ``below``?"); its bounds stay valid."""
    K = A.shape[0]
    upper = torch.full((K,), math.inf, dtype=A.dtype)
    lower = torch.zeros(K, dtype=A.dtype)
    live = torch.arange(K)
    x = A[:, :, 0] - B[:, :, 0]
    a_pts, b_pts = A, B
    up, lo = upper.clone(), lower.clone()  # the live pairs' bounds
    for step in range(iters):
        xr = x.unsqueeze(1)  # (k, 1, 3)
        ia = torch.bmm(xr, a_pts).argmin(-1, keepdim=True).expand(-1, 3, 1)
        ib = torch.bmm(xr, b_pts).argmax(-1, keepdim=True).expand(-1, 3, 1)
        s = (a_pts.gather(2, ia) - b_pts.gather(2, ib)).squeeze(-1)  # support point of A - B towards -x
        xx = (x * x).sum(-1)
        nx = xx.sqrt()
        up = torch.minimum(up, nx)
        xs = (x * s).sum(-1)
        lo = torch.maximum(lo, xs / nx.clamp_min(1e-300))
        # exact line search on |x + g (s - x)|: g = (x·x − x·s) / |x − s|²
        dd = xx - 2 * xs + (s * s).sum(-1)
        gamma = ((xx - xs) / dd.clamp_min(1e-300)).clamp(0.0, 1.0)
        x = torch.lerp(x, s, gamma.unsqueeze(-1))
        if step % 4 == 3 or step == iters - 1:
            up = torch.minimum(up, x.norm(dim=-1))
            upper[live], lower[live] = up, lo
            keep = (up >= below) & (lo <= above)
            if groups is not None:
                g = groups[live]
                hit = torch.zeros(int(groups.max()) + 1, dtype=torch.bool)
                hit[g[up < below]] = True
                keep &= ~hit[g]
            if not bool(keep.all()):
                live, x, a_pts, b_pts, up, lo = live[keep], x[keep], a_pts[keep], b_pts[keep], up[keep], lo[keep]
            if live.numel() == 0:
                break
    return upper, lower


def _hull_decisions(pose_left, pose_right, n, i, j, d, threshold: float):
    """Decide ``pybullet distance < threshold − 2·BULLET_MARGIN`` per flagged configuration from
    the hulls of the links whose capsules are close (``n``, ``i``, ``j``, ``d``: the flat capsule
    pairs of :func:`_close_pairs` and their distances).  Each (configuration, left link, right
    link) is one pair of :func:`hull_distance_bounds`; ``threshold`` is on the hull distance.
    First round: the link pair of each configuration's closest capsule pair (it proves most
    contacts); second round: every link pair of the configurations that round left open.
    Returns ``(contact, undecided)`` bools over all configurations: a contact when one link
    pair's upper bound is below ``threshold − BAND``; undecided when no pair proves a contact and
    some pair's lower bound is not above ``threshold + BAND``."""
    links, verts, cap_link = _hull_vertices()
    N, L = pose_left.shape[0], len(links)
    contact = torch.zeros(N, dtype=torch.bool)
    undecided = torch.zeros(N, dtype=torch.bool)
    best = torch.full((N,), math.inf, dtype=DTYPE).scatter_reduce(0, n, d, reduce="amin")
    first = d <= best[n]
    for sel in (first, None):
        if sel is None:  # round 2: all link pairs of configurations not yet proven in contact
            sel = ~contact[n]
            if not bool(sel.any()):
                break
            undecided[:] = False
        code = torch.unique((n[sel] * L + cap_link[i[sel]]) * L + cap_link[j[sel]])  # one per (config, link, link)
        kn, kl = torch.div(code, L * L, rounding_mode="floor"), code % (L * L)
        ka, kb = torch.div(kl, L, rounding_mode="floor"), kl % L
        Ta, Tb = pose_left[kn, ka], pose_right[kn, kb]  # (K, 4, 4)
        A = torch.bmm(Ta[:, :3, :3], verts[ka]) + Ta[:, :3, 3:]  # (K, 3, V) world points as columns
        B = torch.bmm(Tb[:, :3, :3], verts[kb]) + Tb[:, :3, 3:]
        upper, lower = hull_distance_bounds(A, B, below=threshold - BAND, above=threshold + BAND, groups=kn)
        contact[kn[upper < threshold - BAND]] = True
        undecided[kn[lower <= threshold + BAND]] = True
    return contact, undecided & ~contact


def capsule_points(robot: _robots.Robot, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World end points of the robot's capsules for ``q (..., n)``: ``(a (..., C, 3), b (..., C, 3),
    radius (C,))`` — one batched forward-kinematics pass."""
    caps = panda_capsules()
    links = tuple(dict.fromkeys(c[0] for c in caps))
    return _capsules_at(robot.link_poses(q, links))  # (..., L, 4, 4)


def _capsules_at(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`capsule_points` from the poses of the capsule-carrying links (in
    :func:`panda_capsules` order of first appearance)."""
    caps = panda_capsules()
    links = tuple(dict.fromkeys(c[0] for c in caps))
    index = {name: i for i, name in enumerate(links)}
    sel = torch.tensor([index[c[0]] for c in caps])
    R = poses[..., sel, :3, :3]
    t = poses[..., sel, :3, 3]
    a = torch.tensor([c[1] for c in caps], dtype=DTYPE)
    b = torch.tensor([c[2] for c in caps], dtype=DTYPE)
    # R @ a as a broadcast multiply and a sum (batched 3x3 products are one tiny kernel each)
    pa = (R * a.unsqueeze(-2)).sum(-1) + t
    pb = (R * b.unsqueeze(-2)).sum(-1) + t
    return pa, pb, torch.tensor([c[3] for c in caps], dtype=DTYPE)


def arm_distance(robot_a: _robots.Robot, qa: torch.Tensor, robot_b: _robots.Robot, qb: torch.Tensor,
                 upto: float | None = None) -> torch.Tensor:
    """Smallest surface distance between two arms' capsule models, ``(...)`` for ``qa, qb (..., n)``
    (negative when capsules overlap).

    ``upto``: only distances below it matter (a collision check with a margin): the result is
    ``min(distance, upto)``, exact wherever the distance is below ``upto``.  A broad phase then
    skips every capsule pair whose bounding spheres (centre the segment's midpoint, radius half
    its length plus the capsule radius) are ``upto`` or more apart — a lower bound of their
    distance, so no pair that could be closer is skipped — and the exact segment distance runs
    only on the remaining pairs, gathered into one flat batch."""
    with _robots._few_threads():  # small, memory-bound kernels: the thread count is chosen
        a0, a1, ra = capsule_points(robot_a, qa)
        b0, b1, rb = capsule_points(robot_b, qb)
        if upto is None:
            d = segment_distance(a0.unsqueeze(-2), a1.unsqueeze(-2), b0.unsqueeze(-3), b1.unsqueeze(-3))  # (..., Ca, Cb)
            d = d - ra.unsqueeze(-1) - rb
            return d.flatten(-2).amin(-1)
        n, i, j, d = _close_pairs(a0, a1, ra, b0, b1, rb, upto)
        out = torch.full((_n_configs(a0),), float(upto), dtype=DTYPE)
        if n.numel():
            out = out.scatter_reduce(0, n, d, reduce="amin")
        return out.reshape(a0.shape[:-2])


def _n_configs(points: torch.Tensor) -> int:
    return math.prod(points.shape[:-2])


def _close_pairs(a0, a1, ra, b0, b1, rb, upto: float):
    """Capsule pairs closer than ``upto``: flat ``(config, capsule_a, capsule_b, distance)``
    tensors, the broad phase of :func:`arm_distance` (bounding spheres) then exact distances."""
    Ca, Cb = a0.shape[-2], b0.shape[-2]
    a0, a1 = a0.reshape(-1, Ca, 3), a1.reshape(-1, Ca, 3)
    b0, b1 = b0.reshape(-1, Cb, 3), b1.reshape(-1, Cb, 3)
    ma, mb = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    rho_a = 0.5 * (a1 - a0).norm(dim=-1) + ra  # (N, Ca)
    rho_b = 0.5 * (b1 - b0).norm(dim=-1) + rb
    gap = torch.cdist(ma, mb) - rho_a.unsqueeze(-1) - rho_b.unsqueeze(-2)  # (N, Ca, Cb) lower bounds
    n, i, j = (gap < upto).nonzero(as_tuple=True)
    d = segment_distance(a0[n, i], a1[n, i], b0[n, j], b1[n, j]) - ra[i] - rb[j]
    keep = d < upto
    return n[keep], i[keep], j[keep], d[keep]


def cell_collisions(q_left: torch.Tensor, q_right: torch.Tensor, margin: float = DEFAULT_MARGIN, *,
                    scene=None, stats: dict | None = None) -> torch.Tensor:
    """Do the cleaning cell's arms come closer than ``margin`` at ``(q_left[i], q_right[i])``?
    ``(N,)`` bool, pybullet's answer (``getClosestPoints(left, right, margin)`` non-empty).

    pybullet's distance between two links is the distance of their meshes' convex hulls less
    ``2·BULLET_MARGIN``, so the question is whether some link pair's hull distance is below
    ``θ = margin + 2·BULLET_MARGIN``.  Three stages, all batched over the configurations:

    1. capsules (which enclose the hulls): a configuration whose capsules all stay ``θ + BAND``
       apart is free (most are; the broad phase of :func:`arm_distance`);
    2. for every link pair of a flagged configuration with close capsules, certified bounds of
       the hull distance (:func:`hull_distance_bounds`): an upper bound below ``θ − BAND`` is a
       contact, lower bounds above ``θ + BAND`` on all its pairs make the configuration free;
    3. pybullet (one whole-body ``getClosestPoints``) only for the configurations left
       undecided, whose hull distance lies within ``BAND`` of ``θ`` or converges slowly.

    ``scene``: an open ``scenes.cleaning_scene(objects=False)`` to reuse (one is opened and
    closed otherwise).  ``stats``: a dict to receive the counts ``configurations``, ``flagged``
    (by the capsules), ``hull_contacts``, ``hull_free`` and ``pybullet`` (asked)."""
    arms = _scenes.cleaning_robots()
    q_left = torch.as_tensor(q_left, dtype=DTYPE).reshape(-1, arms["left"].n_dof)
    q_right = torch.as_tensor(q_right, dtype=DTYPE).reshape(-1, arms["right"].n_dof)
    if q_left.shape[0] != q_right.shape[0]:
        raise ConfigError(f"q_left has {q_left.shape[0]} configurations but q_right has {q_right.shape[0]}")
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ConfigError(f"margin must be a non-negative number of metres, got {margin}")
    threshold = float(margin) + 2 * BULLET_MARGIN  # on the hull distance
    links = _hull_vertices()[0]
    out = torch.zeros(q_left.shape[0], dtype=torch.bool)
    ask = torch.zeros(0, dtype=torch.long)
    with _robots._few_threads():
        pl = arms["left"].link_poses(q_left, links)
        pr = arms["right"].link_poses(q_right, links)
        a0, a1, ra = _capsules_at(pl)
        b0, b1, rb = _capsules_at(pr)
        n, i, j, d = _close_pairs(a0, a1, ra, b0, b1, rb, threshold + BAND)
        if n.numel():
            out, undecided = _hull_decisions(pl, pr, n, i, j, d, threshold)
            ask = undecided.nonzero().flatten()
    if stats is not None:
        flagged = int(torch.unique(n).numel())
        stats.update(configurations=int(q_left.shape[0]), flagged=flagged, hull_contacts=int(out.sum()),
                     hull_free=flagged - int(out.sum()) - int(ask.numel()), pybullet=int(ask.numel()))
    if ask.numel() == 0:
        return out
    p = _scenes._bullet()
    own = scene is None
    scene = _scenes.cleaning_scene(objects=False) if own else scene
    try:
        left, right = scene.arms["left"], scene.arms["right"]
        for k in ask.tolist():
            scene.set_q("left", q_left[k])
            scene.set_q("right", q_right[k])
            out[k] = bool(p.getClosestPoints(left.body, right.body, margin, physicsClientId=scene.client))
    finally:
        if own:
            scene.close()
    return out


# ---------------------------------------------------------------------------- motions
def reach_keyframes(robot: _robots.Robot, targets: torch.Tensor, approach: float = _scenes.APPROACH_HEIGHT) -> tuple[torch.Tensor, torch.Tensor]:
    """IK key configurations for reaching ``targets (F, 3)`` from above with the gripper pointing
    down: ``(approach_q (F, n), grasp_q (F, n))``."""
    down = _robots.rotation_down(GRIPPER_YAW)
    above = targets + torch.tensor([0.0, 0.0, approach], dtype=DTYPE)
    q_above = robot.ik(above, down).q
    q_grasp = robot.ik(targets, down, q0=q_above).q
    return q_above, q_grasp


def reach_paths(robot: _robots.Robot, targets: torch.Tensor, n_steps: int = DEFAULT_STEPS, home: torch.Tensor | None = None) -> torch.Tensor:
    """Joint-space reaching motions ``(F, n_steps, n)``: home → approach point (first half) →
    grasp (second half), each leg a minimum-jerk interpolation."""
    if n_steps < 2:
        raise ConfigError(f"n_steps must be at least 2, got {n_steps}")
    home = robot.rest if home is None else home
    q_above, q_grasp = reach_keyframes(robot, targets)
    s = torch.linspace(0, 2, n_steps, dtype=DTYPE)
    first = min_jerk(s).view(1, -1, 1)  # min_jerk clamps its phase to [0, 1]
    second = min_jerk(s - 1).view(1, -1, 1)
    return home + first * (q_above - home).unsqueeze(1) + second * (q_grasp - q_above).unsqueeze(1)


@lru_cache(maxsize=8)
def _cell_paths(n_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    arms = _scenes.cleaning_robots()
    fields = _scenes.field_positions()
    homes = _scenes.cleaning_homes()
    return (reach_paths(arms["left"], fields, n_steps, homes["left"]),
            reach_paths(arms["right"], fields, n_steps, homes["right"]))


def pair_distances(method: str = "capsules", n_steps: int = DEFAULT_STEPS, pairs=None) -> torch.Tensor:
    """Smallest distance (m) between the arms along each simultaneous reach.

    Returns ``(9, 9)`` float64 ``[l, r]`` (or ``(P,)`` for ``pairs``, a list of ``(l, r)``).
    ``method``: ``"capsules"`` (FK capsule model, all pairs and steps in one batch) or
    ``"pybullet"`` (``getClosestPoints`` per pair and step; distances beyond 0.3 m are reported
    as 0.3).
    """
    left_paths, right_paths = _cell_paths(n_steps)
    if pairs is None:
        ls, rs = torch.meshgrid(torch.arange(9), torch.arange(9), indexing="ij")
        ls, rs = ls.reshape(-1), rs.reshape(-1)
    else:
        ls = torch.tensor([p[0] for p in pairs], dtype=torch.long)
        rs = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    if method == "capsules":
        arms = _scenes.cleaning_robots()
        with _robots._few_threads(0):  # a few thousand tiny kernels: one thread is faster
            d = arm_distance(arms["left"], left_paths[ls], arms["right"], right_paths[rs]).amin(-1)
    elif method == "pybullet":
        d = _pybullet_distances(left_paths, right_paths, ls, rs)
    else:
        raise ConfigError(f"unknown collision method {method!r} (known: capsules, pybullet)")
    return d.reshape(9, 9) if pairs is None else d


def _pybullet_distances(left_paths, right_paths, ls, rs, horizon: float = 0.3) -> torch.Tensor:
    p = _scenes._bullet()

    from pgm.progress import progress

    out = torch.full((len(ls),), horizon, dtype=DTYPE)
    with _scenes.cleaning_scene(objects=False) as scene:
        left, right = scene.arms["left"], scene.arms["right"]
        for k in progress(range(len(ls)), total=len(ls), desc="pybullet collision checks"):
            best = horizon
            for t in range(left_paths.shape[1]):
                scene.set_q("left", left_paths[ls[k], t])
                scene.set_q("right", right_paths[rs[k], t])
                pts = p.getClosestPoints(left.body, right.body, distance=horizon, physicsClientId=scene.client)
                if pts:
                    best = min(best, min(pt[8] for pt in pts))
            out[k] = best
    return out


# ---------------------------------------------------------------------------- the map + cache
def cache_dir() -> Path:
    """The on-disk cache folder: ``$PGM_CACHE_DIR`` or ``~/.cache/pgm``."""
    return Path(os.environ.get("PGM_CACHE_DIR") or Path.home() / ".cache" / "pgm")


def _cache_key(params: dict) -> str:
    text = json.dumps(params, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _digest(params: dict, out: dict) -> str:
    text = json.dumps({"params": params, **out}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _valid_entry(data, params: dict):
    """The cached result in ``data`` if it is a well-formed, self-consistent entry for exactly
    ``params`` (9x9 booleans equal to ``distances < margin``, finite distances, matching counts
    and a matching SHA-256 of the content), else None (the caller recomputes)."""
    if not isinstance(data, dict) or data.get("params") != params or not isinstance(data.get("sha256"), str):
        return None
    out = {k: v for k, v in data.items() if k not in ("params", "sha256")}
    cmap, dist = out.get("collision_map"), out.get("distances")

    def grid(x, kind):
        return (isinstance(x, list) and len(x) == 9 and all(isinstance(row, list) and len(row) == 9 for row in x)
                and all(isinstance(v, kind) and not (kind is bool) ^ isinstance(v, bool) for row in x for v in row))

    if not grid(cmap, bool) or not grid(dist, (int, float)):
        return None
    if not all(math.isfinite(v) for row in dist for v in row):
        return None
    margin = params["margin"]
    if any(cmap[l][r] != (dist[l][r] < margin) for l in range(9) for r in range(9)):
        return None
    if (out.get("n_collisions") != sum(v for row in cmap for v in row) or out.get("margin") != margin
            or out.get("method") != params["method"] or out.get("n_steps") != params["n_steps"]
            or not isinstance(out.get("pybullet_checks"), int) or not 0 <= out["pybullet_checks"] <= 81):
        return None
    if _digest(params, out) != data["sha256"]:
        return None
    return out


def _load_cache(path: Path, params: dict):
    """A valid cached result for ``params`` at ``path`` or None (missing, unreadable, not
    JSON, malformed, inconsistent, for other inputs, or edited: all mean recompute)."""
    try:
        if not path.is_file() or path.stat().st_size > 1_000_000:
            return None
        return _valid_entry(json.loads(path.read_text(encoding="utf-8")), params)
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return None


def _save_cache(path: Path, params: dict, out: dict) -> None:
    """Write the entry atomically (pgm.io); a read-only or odd cache folder is not an error."""
    from pgm.errors import PgmError
    from pgm.io import atomic_write_text

    try:
        atomic_write_text(path, json.dumps({"params": params, **out, "sha256": _digest(params, out)}))
    except (OSError, PgmError):
        pass


def collision_data(margin: float = DEFAULT_MARGIN, cache: bool = True, method: str = "exact",
                   n_steps: int = DEFAULT_STEPS) -> dict:
    """Compute (or load from the disk cache) the collision map and its distances.

    ``method``:

    * ``"exact"`` (default): the capsule model first — it encloses every link's hull, so a pair
      whose capsules stay ``margin + 2·BULLET_MARGIN + BAND`` apart is certainly free in pybullet
      (which inflates each hull by ``BULLET_MARGIN``) — then pybullet's ``getClosestPoints`` for
      the remaining pairs only.  Gives exactly the pybullet map with fewer pybullet queries.
    * ``"pybullet"``: pybullet for all 81 pairs.
    * ``"capsules"``: the capsule model alone (conservative: it may report extra collisions).

    Returns a JSON-able dict: ``collision_map`` (9×9 bools ``[l][r]``), ``distances`` (9×9 m;
    for pairs cleared by the capsule model the capsule distance, a lower bound), ``n_collisions``,
    ``margin``, ``method``, ``n_steps``, ``pybullet_checks`` (pairs sent to pybullet), ``cached``.
    """
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ConfigError(f"margin must be a non-negative number of metres, got {margin}")
    if method not in ("exact", "pybullet", "capsules"):
        raise ConfigError(f"unknown collision method {method!r} (known: exact, pybullet, capsules)")
    if int(n_steps) < 2:
        raise ConfigError(f"n_steps must be at least 2, got {n_steps}")
    params = {"what": "cleaning-collision-map", "method": method, "n_steps": int(n_steps), "margin": float(margin),
              "version": _GEOMETRY_VERSION, "bases": _scenes.CLEANING_BASES, "homes": _scenes.CLEANING_HOMES,
              "board": [_scenes.BOARD_CENTER, _scenes.FIELD_SPACING, _scenes.GRASP_HEIGHT, _scenes.APPROACH_HEIGHT],
              "gripper_yaw": GRIPPER_YAW}
    params = json.loads(json.dumps(params))
    path = cache_dir() / f"collision-{_cache_key(params)}.json"
    if method != "pybullet":  # the capsule pass batches all 81 pairs x n_steps (~100 kB each, measured)
        from pgm.budget import check

        check(81 * int(n_steps) * 100_000, f"the capsule collision check with {int(n_steps)} steps", "lower --steps")
    out = _load_cache(path, params) if cache else None
    if out is not None:
        return {**out, "cached": True}
    if method == "pybullet":
        d = pair_distances("pybullet", n_steps)
        checks = 81
    else:
        d = pair_distances("capsules", n_steps)
        checks = 0
        if method == "exact":
            # pybullet's distance is the hull distance less 2·BULLET_MARGIN; capsules enclose the hulls
            near = margin + 2 * BULLET_MARGIN + BAND
            suspects = [(l, r) for l in range(9) for r in range(9) if bool(d[l, r] < near)]
            if suspects:
                exact = pair_distances("pybullet", n_steps, pairs=suspects)
                for (l, r), v in zip(suspects, exact.tolist()):
                    d[l, r] = v
            checks = len(suspects)
    cmap = d < margin
    out = {"collision_map": cmap.tolist(), "distances": d.tolist(), "n_collisions": int(cmap.sum()),
           "margin": float(margin), "method": method, "n_steps": int(n_steps), "pybullet_checks": checks}
    if cache:
        _save_cache(path, params, out)
    out["cached"] = False
    return out


def collision_map(margin: float = DEFAULT_MARGIN, cache: bool = True, method: str = "exact",
                  n_steps: int = DEFAULT_STEPS) -> torch.Tensor:
    """The cleaning cell's collision map: ``(9, 9)`` bool, ``[l, r]`` True when the left arm
    reaching field ``l`` and the right arm reaching field ``r`` at the same time come closer than
    ``margin`` metres at one of ``n_steps`` time steps (Figure 5.8; fields indexed ``3·row + col``).
    Cached on disk (see :func:`collision_data`, which also explains ``method``)."""
    return torch.tensor(collision_data(margin, cache, method, n_steps)["collision_map"], dtype=torch.bool)


def plot_collision_map(cmap: torch.Tensor, path, title: str | None = None) -> None:
    """Draw a map like Figure 5.8: a white 3×3 outer grid for the left arm's field, inside each
    outer cell a black 3×3 inner grid for the right arm's field; red = collision, green = free."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cmap = torch.as_tensor(cmap, dtype=torch.bool)
    img = torch.zeros(9, 9, 3)
    for l in range(9):
        for r in range(9):
            y, x = 3 * (l // 3) + r // 3, 3 * (l % 3) + r % 3
            img[y, x] = torch.tensor([0.85, 0.15, 0.15]) if cmap[l, r] else torch.tensor([0.2, 0.7, 0.3])
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.imshow(img.numpy(), extent=(0, 9, 9, 0))
    for k in range(10):
        ax.plot([0, 9], [k, k], color="black", lw=0.8)
        ax.plot([k, k], [0, 9], color="black", lw=0.8)
    for k in (0, 3, 6, 9):
        ax.plot([0, 9], [k, k], color="white", lw=4)
        ax.plot([k, k], [0, 9], color="white", lw=4)
    ax.set_xticks([1.5, 4.5, 7.5], ["col 1", "col 2", "col 3"])
    ax.set_yticks([1.5, 4.5, 7.5], ["row 1", "row 2", "row 3"])
    ax.set_title(title or f"collision map: left field (outer) × right field (inner), {int(cmap.sum())}/81 collide", fontsize=8)
    fig.tight_layout()
    _save_fig(fig, path)
    plt.close(fig)


def _save_fig(fig, path) -> None:
    from pgm.io import atomic_write_figure

    atomic_write_figure(fig, path, dpi=120)
