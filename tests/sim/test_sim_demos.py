"""Simulated demonstrations: counts, continuity, and labels that line up with boundaries."""

from collections import Counter

import pytest
import torch

from pgm.errors import ConfigError
from pgm.sim import demos, robots, scenes

F64 = torch.float64

GR46 = {
    ("pick_far", "close", "place_right", "open", "home"): 5,
    ("pick_near", "close", "place_right", "open", "home"): 3,
    ("pick_far", "close", "place_left", "open", "home"): 4,
    ("pick_near", "close", "place_left", "open", "home"): 3,
}


@pytest.fixture(scope="module")
def ttt():
    return demos.make_demos("tictactoe", seed=3)


@pytest.fixture(scope="module")
def ttt_clean():
    return demos.make_demos("tictactoe", seed=4, noise=0.0)


@pytest.fixture(scope="module")
def toolbox():
    return demos.make_demos("toolbox", seed=5, noise=0.0)


def test_tictactoe_counts_are_the_thesis_observations(ttt):
    assert len(ttt.demos) == 15
    assert Counter(tuple(l) for l in ttt.true_labels) == GR46
    assert ttt.meta["categories"] == {"arm": list(range(7)), "hand": [7, 8]}
    for x, b, lab in zip(ttt.demos, ttt.true_boundaries, ttt.true_labels):
        assert x.dtype == F64 and x.shape[1] == 9
        assert b.dtype == torch.long and len(b) == len(lab) - 1
        assert (b[1:] > b[:-1]).all() and b[0] > 0 and b[-1] < x.shape[0] - 1


def test_toolbox_orders(toolbox):
    assert len(toolbox.demos) == 3
    for lab, order in zip(toolbox.true_labels, demos.TOOLBOX_ORDERS):
        assert len(lab) == 40
        parts = "".join("B" if l == "take_board" else "S" for l in lab if l.startswith("take_"))
        assert parts == order
        for k in range(8):
            name = "board" if order[k] == "B" else "screw"
            assert lab[5 * k: 5 * k + 5] == [f"take_{name}", f"close_{name}", f"give_{name}", f"open_{name}", "home"]
    assert sorted(set(demos.TOOLBOX_ORDERS)) == ["BBSBSBSS", "BSBSBSBS", "SBSBSBSB"]


@pytest.mark.parametrize("which, noise", [("ttt", demos.NOISE_STD), ("ttt_clean", 0.0), ("toolbox", 0.0)])
def test_demonstrations_are_continuous(which, noise, request):
    task = request.getfixturevalue(which)
    for x, b in zip(task.demos, task.true_boundaries):
        step = (x[1:] - x[:-1]).abs().amax(-1)  # (T-1,)
        assert step.max() < 0.1  # no jumps anywhere: < 5 rad/s at 50 Hz
        # at the boundaries the motion is at rest (primitives start and end with zero velocity),
        # up to the sensor noise (differences of two samples: std sqrt(2) noise, 9 DoFs)
        assert step[b - 1].max() < 1e-3 + 8 * noise and step[b].max() < 1e-3 + 8 * noise


def _segments(task, i):
    x, b = task.demos[i], task.true_boundaries[i]
    edges = [0] + b.tolist() + [x.shape[0] - 1]
    return [(task.true_labels[i][k], x[edges[k]: edges[k + 1] + 1]) for k in range(len(edges) - 1)]


def test_labels_line_up_with_boundaries(ttt_clean, toolbox):
    """Arm segments move the arm and not the fingers, hand segments the reverse, and every arm
    segment ends where its label says (forward kinematics of its last sample)."""
    arm = robots.panda()
    fields = scenes.field_positions()
    home_pos = arm.fk(arm.rest)[0]
    for task in (ttt_clean, toolbox):
        for i in range(len(task.demos)):
            for label, seg in _segments(task, i):
                moved_arm = (seg[:, :7] - seg[0, :7]).abs().max()
                moved_hand = (seg[:, 7:] - seg[0, 7:]).abs().max()
                if task.meta["primitive_category"][label] == "arm":
                    assert moved_arm > 0.05 and moved_hand < 1e-9, label
                else:
                    assert moved_arm < 1e-9 and moved_hand > 0.005, label
                end = arm.fk(seg[-1])[0]
                if label in ("pick_near", "pick_far", "take_screw", "take_board"):
                    site = scenes.site_position("near" if label in ("pick_near", "take_screw") else "far")
                    if label.startswith("take"):  # the toolbox parts keep their own sites
                        xy = demos.TOOLBOX_SITES["near" if label == "take_screw" else "far"]
                        site = torch.tensor([*xy, scenes.GRASP_HEIGHT], dtype=torch.float64)
                    assert (end - site)[:2].norm() < 0.03 and abs(end[2] - site[2]) < 1e-3, label
                elif label in ("place_left", "place_right"):
                    col = 0 if label == "place_left" else 2
                    d = (fields - end).norm(dim=-1)
                    assert int(d.argmin()) % 3 == col and d.min() < 1e-3, label
                elif label in ("give_board", "give_screw"):
                    assert (end - scenes.site_position("handover")).norm() < 0.06
                elif label == "home":
                    assert (end - home_pos).norm() < 1e-6
                elif label.startswith("close"):
                    assert seg[-1, 7] < demos.FINGER_OPEN - 0.01


def test_seeds_and_sizes():
    a = demos.make_demos("tictactoe", seed=1, n=4)
    b = demos.make_demos("tictactoe", seed=1, n=4)
    c = demos.make_demos("tictactoe", seed=2, n=4)
    assert len(a.demos) == 4
    assert all(torch.equal(x, y) for x, y in zip(a.demos, b.demos))
    assert not all(x.shape == y.shape and torch.equal(x, y) for x, y in zip(a.demos, c.demos))
    assert len(demos.make_demos("toolbox", seed=0, n=1).demos) == 1


def test_unknown_task_and_bad_n():
    with pytest.raises(ConfigError, match="unknown demonstration task"):
        demos.make_demos("chess")
    with pytest.raises(ConfigError):
        demos.make_demos("tictactoe", n=0)


def test_segments_by_label_feed_promp_fit(ttt_clean):
    from pgm.promp import ProMP

    segs = demos.segments_by_label(ttt_clean)
    assert set(segs) == {"pick_near", "pick_far", "close", "place_left", "place_right", "open", "home"}
    assert len(segs["home"]) == 15 and len(segs["pick_far"]) == 9
    promp = ProMP.fit(segs["pick_far"], n_basis=8)
    mean = promp.mean(50)
    # the mean pick motion starts at home and ends above the table at the far supply
    arm = robots.panda()
    assert (arm.fk(mean[0])[0] - arm.fk(arm.rest)[0]).norm() < 0.02
    assert (arm.fk(mean[-1])[0] - scenes.site_position("far")).norm() < 0.03


# ---------------------------------------------------------------- table tennis
@pytest.fixture(scope="module")
def tennis():
    from pgm.sim.tasks import load_task

    return load_task("table-tennis", seed=0)


def test_table_tennis_task_shape_and_labels(tennis):
    assert tennis.name == "table-tennis" and len(tennis.demos) == 16 and tennis.dt == 0.01
    assert tennis.heuristic == "low_velocity" and "threshold" in tennis.heuristic_params
    swings = Counter()
    for x, b, lab in zip(tennis.demos, tennis.true_boundaries, tennis.true_labels):
        assert x.shape[1] == 7 and x.dtype == F64 and len(b) == len(lab) - 1
        assert lab[0].startswith("wait") and lab[-1].startswith("wait")
        assert all(l in ("wait-forehand", "wait-backhand") for l in lab[::2])
        assert all(l in ("forehand", "backhand") for l in lab[1::2])
        assert all(w == f"wait-{s}" for s, w in zip(lab[1::2], lab[2::2]))  # the arm waits on the swing's side
        swings.update(lab[1::2])
    assert swings["forehand"] > 5 and swings["backhand"] > 5


def test_table_tennis_waits_are_still_and_swings_move(tennis):
    for i in range(len(tennis.demos)):
        x, b = tennis.demos[i], tennis.true_boundaries[i]
        edges = [0] + b.tolist() + [x.shape[0] - 1]
        for k, label in enumerate(tennis.true_labels[i]):
            seg = x[edges[k]: edges[k + 1] + 1]
            span = (seg - seg[0]).abs().amax()
            if label.startswith("wait"):
                assert span < 0.03 + 6 * 2e-4  # the thesis: waiting primitives move at most 0.03 rad
            else:
                assert span > 0.3


def test_low_velocity_candidates_cover_the_true_boundaries(tennis):
    from pgm.segments import find_candidates

    n_true = n_cand = 0
    for x, b in zip(tennis.demos, tennis.true_boundaries):
        c = find_candidates(x, tennis.heuristic, **tennis.heuristic_params)
        n_true += len(b)
        n_cand += len(c)
        assert ((c[None, :] - b[:, None]).abs().amin(1) <= 10).all()  # within 0.1 s
    assert n_cand >= n_true  # an over-segmentation, as ProbS expects


def test_plot_cartesian(tennis, tmp_path):
    from pgm.sim.table_tennis import plot_cartesian

    segs = demos.segments_by_label(tennis)
    out = tmp_path / "tt.png"
    plot_cartesian({k: v[:3] for k, v in segs.items()}, out, demos=tennis.demos[:1])
    assert out.stat().st_size > 5000
    from pgm.errors import DataError

    with pytest.raises(DataError):
        plot_cartesian({"bad": [torch.zeros(5, 3, dtype=F64)]}, out)


def test_fewer_tictactoe_demos_mix_the_sequences():
    task = demos.make_demos("tictactoe", seed=0, n=30)
    counts = Counter(tuple(l) for l in task.true_labels)
    assert counts == Counter({k: 2 * v for k, v in GR46.items()})
    small = demos.make_demos("tictactoe", seed=0, n=6)
    assert len({tuple(l) for l in small.true_labels}) >= 2


def _true_segment_weights(task, n_basis):
    from pgm.inference.probs import project_graph_segments
    from pgm.promp import RBFBasis
    from pgm.segments import SegmentGraph

    Ws, labels = [], []
    for x, b, lab in zip(task.demos, task.true_boundaries, task.true_labels):
        W, _ = project_graph_segments(x, SegmentGraph(x.shape[0], b.tolist(), max_skip=0), RBFBasis(n_basis), 1e-4, True)
        Ws.append(W)
        labels += lab
    return torch.cat(Ws), labels


def test_sides_layout_lets_gmeans_tell_the_seven_primitives_apart():
    """The cause of merged primitives (issue 13): a place starts where its pick ended, so with the
    "board" layout place_left/place_right differ less than each one's spread and G-means keeps them
    together; the "sides" layout's via points separate them, and G-means on the true segments (the
    weight space ProbS clusters) finds exactly the seven true primitives."""
    from pgm.inference.gmeans import gmeans

    nb = demos.PROBS_SETTINGS["n_basis"]
    for layout in ("board", "sides"):
        W, labels = _true_segment_weights(demos.make_demos("tictactoe", seed=0, columns=layout), nb)
        lab = torch.tensor([sorted(set(labels)).index(n) for n in labels])
        centre = {k: W[lab == k].mean(0) for k in range(7)}
        spread = {k: float(((W[lab == k] - centre[k]) ** 2).sum(1).mean().sqrt()) for k in range(7)}
        left, right = sorted(set(labels)).index("place_left"), sorted(set(labels)).index("place_right")
        gap = float((centre[left] - centre[right]).norm())
        gm = gmeans(W, alpha=1e-4)
        pairs = set(zip(lab.tolist(), gm.labels.tolist()))
        if layout == "board":
            assert gap < max(spread[left], spread[right])
            assert gm.k < 7
        else:
            assert gap > max(spread[left], spread[right])
            assert gm.k == 7 and len(pairs) == 7  # a bijection between true and found clusters


def test_sides_layout_carries_stones_past_the_side_via_points():
    task = demos.make_demos("tictactoe", seed=1, n=4, columns="sides", noise=0.0)
    arm = robots.panda()
    for i in range(len(task.demos)):
        for label, seg in _segments(task, i):
            if label.startswith("place"):
                path = arm.fk(seg)[0]
                via = torch.tensor(demos.SIDE_VIA[label], dtype=torch.float64)
                assert float((path - via).norm(dim=-1).min()) < 0.05, label
            if label.startswith("pick"):
                site = scenes.site_position("near" if label == "pick_near" else "far")
                end = arm.fk(seg[-1])[0]
                assert float((end - site)[:2].abs().max()) <= demos.STONE_JITTER + 1e-3


def test_sides_layout_uses_each_place_primitives_fields_evenly():
    """Layout "sides": a place primitive's fields are used up before any repeats, so 7-8
    placements cover its 6 fields (columns 0-1 or 1-2, every row) and never crowd two rows."""
    for seed in range(2):
        task = demos.make_demos("tictactoe", seed=seed, columns="sides", noise=0.0)
        for name, cols in demos.COLUMNS["sides"].items():
            used = [t["field"] for t, lab in zip(task.meta["turns"], task.true_labels) if lab[2] == name]
            counts = Counter(used)
            assert set(counts) == {3 * r + c for r in range(3) for c in cols}
            assert max(counts.values()) - min(counts.values()) <= 1


def test_sides_layout_gives_every_transition_a_rest_candidate():
    """The task's rest heuristic finds a candidate within ±3 samples of every true transition of
    the pipeline's demonstrations (layout "sides", its sensor noise), so ProbS can place every
    boundary; and the margin is the noise: at NOISE_STD, twice the layout's, the speed of some
    transitions stays above the rest threshold."""
    from pgm.segments import low_velocity

    name, params = demos.REST_HEURISTIC
    assert name == "low-velocity"
    hit = {}
    for noise in (None, demos.NOISE_STD):
        found = total = 0
        for seed in (0, 1):
            task = demos.make_demos("tictactoe", seed=seed, columns="sides", noise=noise)
            for x, b in zip(task.demos, task.true_boundaries):
                c = low_velocity(x, dt=task.dt, **params)
                found += sum(int((c - int(t)).abs().min()) <= 3 for t in b.tolist())
                total += len(b)
        hit[noise] = (found, total)
    assert hit[None][0] == hit[None][1]
    assert hit[demos.NOISE_STD][0] < hit[demos.NOISE_STD][1]
