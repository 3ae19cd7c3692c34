"""The bimanual cleaning cell's collision map: geometry helpers, the capsule model, pybullet."""

import json
import random

import pybullet as p
import pytest
import torch

from pgm.errors import ConfigError
from pgm.sim import collision, scenes

F64 = torch.float64
STEPS = 8  # a coarse time discretisation keeps the tests fast


def test_segment_distance_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    p0, p1, q0, q1 = (torch.randn(120, 3, generator=g, dtype=F64) for _ in range(4))
    # degenerate (point) segments, and parallel copies shifted perpendicularly by 0.3
    p1[:20] = p0[:20]
    q1[10:30] = q0[10:30]
    shift = torch.linalg.cross(p1[40:60] - p0[40:60], torch.randn(20, 3, generator=g, dtype=F64))
    shift = 0.3 * shift / shift.norm(dim=-1, keepdim=True)
    q0[40:60] = p0[40:60] + shift
    q1[40:60] = p1[40:60] + shift
    d = collision.segment_distance(p0, p1, q0, q1)
    s = torch.linspace(0, 1, 301, dtype=F64)
    a = p0[:, None] + s[None, :, None] * (p1 - p0)[:, None]
    b = q0[:, None] + s[None, :, None] * (q1 - q0)[:, None]
    brute = (a[:, :, None] - b[:, None]).norm(dim=-1).flatten(1).amin(1)
    assert (d <= brute + 1e-9).all()  # the exact minimum is never above a sampled one
    assert (brute - d).max() < 0.03  # and the grid gets close to it
    assert torch.allclose(d[40:60], torch.full((20,), 0.3, dtype=F64))


def test_capsules_enclose_every_mesh_vertex():
    caps = collision.panda_capsules()
    import xml.etree.ElementTree as ET
    from pathlib import Path

    urdf = Path(scenes._robots.panda().urdf)
    root = ET.parse(urdf).getroot()
    checked = 0
    for link in root.findall("link"):
        mesh = link.find("collision/geometry/mesh")
        if mesh is None:
            continue
        name = link.get("name")
        if name == "panda_rightfinger":
            continue  # the same mesh as the left finger, rotated
        v = collision._read_obj_vertices(urdf.parent / mesh.get("filename").replace("package://", ""))
        mine = [c for c in caps if c[0] == name]
        assert mine, name
        a = torch.tensor([c[1] for c in mine], dtype=F64)
        b = torch.tensor([c[2] for c in mine], dtype=F64)
        r = torch.tensor([c[3] for c in mine], dtype=F64)
        d = collision.segment_distance(v[:, None], v[:, None], a[None], b[None]) - r
        assert (d.amin(-1) <= 1e-9).all(), name
        checked += 1
    assert checked >= 10


@pytest.fixture(scope="module")
def cell_paths():
    return collision._cell_paths(STEPS)


@pytest.fixture(scope="module")
def cmap_data(tmp_path_factory):
    import os

    old = os.environ.get("PGM_CACHE_DIR")
    os.environ["PGM_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    try:
        first = collision.collision_data(n_steps=STEPS)
        second = collision.collision_data(n_steps=STEPS)
        files = list(collision.cache_dir().glob("collision-*.json"))
        yield first, second, files
    finally:
        if old is None:
            os.environ.pop("PGM_CACHE_DIR", None)
        else:
            os.environ["PGM_CACHE_DIR"] = old


def _direct_pybullet_pair(l, r, paths, margin):
    """Independent check: load both arms into a fresh client, replay the simultaneous reach."""
    left_paths, right_paths = paths
    cid = p.connect(p.DIRECT)
    try:
        bodies = {}
        for name, robot in scenes.cleaning_robots().items():
            pos, yaw = scenes.CLEANING_BASES[name]
            bodies[name] = p.loadURDF(robot.urdf, pos, p.getQuaternionFromEuler([0, 0, yaw]), useFixedBase=True, physicsClientId=cid)
        movable = [i for i in range(p.getNumJoints(bodies["left"], physicsClientId=cid))
                   if p.getJointInfo(bodies["left"], i, physicsClientId=cid)[2] != p.JOINT_FIXED]
        assert len(movable) == 9
        for t in range(left_paths.shape[1]):
            for name, q in (("left", left_paths[l, t]), ("right", right_paths[r, t])):
                for j, v in zip(movable, q.tolist()):
                    p.resetJointState(bodies[name], j, v, physicsClientId=cid)
            if p.getClosestPoints(bodies["left"], bodies["right"], distance=margin, physicsClientId=cid):
                return True
        return False
    finally:
        p.disconnect(physicsClientId=cid)


def test_collision_map_has_free_and_colliding_pairs_and_agrees_with_pybullet(cmap_data, cell_paths):
    data, _, _ = cmap_data
    cmap = torch.tensor(data["collision_map"])
    assert cmap.shape == (9, 9) and cmap.dtype == torch.bool
    assert 0 < int(cmap.sum()) < 81
    assert data["n_collisions"] == int(cmap.sum())
    assert cmap.diagonal().all()  # both hands in one field always collide
    rng = random.Random(0)
    free = [(l, r) for l in range(9) for r in range(9) if not cmap[l, r]]
    hit = [(l, r) for l in range(9) for r in range(9) if cmap[l, r]]
    sample = rng.sample(free, min(5, len(free))) + rng.sample(hit, 5)
    for l, r in sample:
        assert _direct_pybullet_pair(l, r, cell_paths, data["margin"]) == bool(cmap[l, r]), (l, r)


def test_map_respects_the_mirror_symmetry_of_the_cell(cmap_data):
    # the arms are mirror images: l and r swap under the mirror y -> -y (column c -> 2 - c)
    cmap = torch.tensor(cmap_data[0]["collision_map"])
    mirror = torch.tensor([3 * (i // 3) + 2 - i % 3 for i in range(9)])
    assert (cmap == cmap[mirror][:, mirror].T).float().mean() > 0.9


def test_capsule_model_is_conservative(cell_paths):
    """Capsules enclose the links, so their distance never exceeds pybullet's (where apart)."""
    left_paths, right_paths = cell_paths
    arms = scenes.cleaning_robots()
    pairs = [(0, 8), (0, 2), (3, 5), (6, 7), (2, 6), (1, 1)]
    with scenes.cleaning_scene(objects=False) as scene:
        for l, r in pairs:
            caps = collision.arm_distance(arms["left"], left_paths[l], arms["right"], right_paths[r])
            for t in range(left_paths.shape[1]):
                scene.set_q("left", left_paths[l, t])
                scene.set_q("right", right_paths[r, t])
                pts = p.getClosestPoints(scene.arms["left"].body, scene.arms["right"].body, 0.5, physicsClientId=scene.client)
                d = min(pt[8] for pt in pts) if pts else 0.5
                if d > 0:
                    assert float(caps[t]) <= d + 1e-3, (l, r, t)
                else:
                    assert float(caps[t]) < 1e-3, (l, r, t)  # pybullet contact ⇒ capsule contact


def test_cache_is_used_and_keyed(cmap_data):
    first, second, files = cmap_data
    assert not first["cached"] and second["cached"]
    assert second["collision_map"] == first["collision_map"]
    assert len(files) == 1
    stored = json.loads(files[0].read_text())
    assert stored["params"]["n_steps"] == STEPS and stored["params"]["margin"] == first["margin"]


def test_corrupt_cache_is_recomputed(tmp_path, monkeypatch):
    monkeypatch.setenv("PGM_CACHE_DIR", str(tmp_path))
    a = collision.collision_data(n_steps=STEPS, method="capsules")
    path = next(tmp_path.glob("collision-*.json"))
    path.write_text("{not json")
    b = collision.collision_data(n_steps=STEPS, method="capsules")
    assert not b["cached"] and b["collision_map"] == a["collision_map"]
    assert json.loads(path.read_text())["collision_map"] == a["collision_map"]


def test_bad_parameters_raise():
    with pytest.raises(ConfigError):
        collision.collision_map(margin=-1.0)
    with pytest.raises(ConfigError):
        collision.collision_map(method="magic")


def test_plot(tmp_path):
    out = tmp_path / "map.png"
    collision.plot_collision_map(torch.eye(9, dtype=torch.bool), out)
    assert out.stat().st_size > 1000


def test_capsule_map_never_misses_a_pybullet_collision(cmap_data):
    full = collision.collision_map(method="pybullet", n_steps=STEPS, cache=False)
    caps = collision.collision_map(method="capsules", n_steps=STEPS, cache=False)
    exact = torch.tensor(cmap_data[0]["collision_map"])  # method="exact"
    assert not (full & ~caps).any()  # conservative: every pybullet collision is a capsule collision
    assert torch.equal(exact, full)  # the capsule filter + pybullet gives exactly the pybullet map
