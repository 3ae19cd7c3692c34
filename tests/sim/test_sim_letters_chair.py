"""Segmentation tasks with ground truth: letters, chair assembly, LASA words."""

import pytest
import torch

from pgm.errors import ConfigError
from pgm.metrics import boundary_scores
from pgm.sim.chair import _HEURISTIC as CHAIR_HEURISTIC
from pgm.sim.tasks import load_task


@pytest.fixture(scope="module")
def letters():
    return load_task("letters", seed=0)


def test_letters_has_the_27_words(letters):
    assert letters.name == "letters"
    assert sorted(letters.meta["words"]) == sorted({a + b + c for a in "auy" for b in "auy" for c in "auy"})
    assert len(letters.demos) == 27 and letters.translation_invariant
    for x, b, lab, w in zip(letters.demos, letters.true_boundaries, letters.true_labels, letters.meta["words"]):
        assert x.dtype == torch.float64 and x.shape[1] == 2 and bool(torch.isfinite(x).all())
        assert lab == list(w)
        assert b.numel() == 2 and 0 < int(b[0]) < int(b[1]) < x.shape[0] - 1


def test_letters_are_continuous_pen_strokes(letters):
    for x in letters.demos:
        step = (x[1:] - x[:-1]).norm(dim=-1)
        extent = (x.max(0).values - x.min(0).values).norm()
        assert float(step.max()) < 0.1 * float(extent)  # no pen jumps (a letter is ~1/3 of a word)


def test_letters_vary_like_handwriting(letters):
    starts = torch.stack([x[0] for x in letters.demos])
    assert float(starts.std(0).min()) > 3.0  # written at different places on the board (cm)
    lengths = torch.tensor([x.shape[0] for x in letters.demos], dtype=torch.float64)
    assert float(lengths.std() / lengths.mean()) > 0.05  # different speeds
    # size: the height of words without a descender
    sizes = torch.tensor([float(x[:, 1].max() - x[:, 1].min()) for x, w in
                          zip(letters.demos, letters.meta["words"]) if "y" not in w], dtype=torch.float64)
    assert float(sizes.std() / sizes.mean()) > 0.03


def test_letters_candidates_over_segment(letters):
    n = torch.tensor([c.numel() for c in letters.candidates], dtype=torch.float64)
    assert 9.0 <= float(n.mean()) <= 14.0  # about 11 per word, as in the thesis
    sc = boundary_scores([c.tolist() for c in letters.candidates], [b.tolist() for b in letters.true_boundaries], 3)
    assert sc["recall"] == 1.0  # every true boundary is a candidate (C* ⊆ C)
    assert sc["precision"] < 0.4  # and most candidates are false ones inside letters


def test_letters_are_reproducible():
    a = load_task("letters", seed=3, words=["ayu"])
    b = load_task("letters", seed=3, words=["ayu"])
    c = load_task("letters", seed=4, words=["ayu"])
    assert torch.equal(a.demos[0], b.demos[0])
    assert not torch.equal(a.demos[0][:10], c.demos[0][:10])
    with pytest.raises(ConfigError):
        load_task("letters", words=["abc"])


@pytest.fixture(scope="module")
def chair():
    return load_task("chair", seed=0)


def _chair_speed(x):
    # the heuristic's own smoothed wrist speed (m/s)
    from pgm.segments import _velocity

    p = CHAIR_HEURISTIC
    return _velocity(x, p["dims"], p["smooth"], p["dt"])[1].norm(dim=-1)


def test_chair_demonstrations(chair):
    t = chair
    assert len(t.demos) == 6 and not t.translation_invariant and t.dt == 0.02
    for x, b, lab in zip(t.demos, t.true_boundaries, t.true_labels):
        assert x.shape[1] == 7 and x.dtype == torch.float64
        q = x[:, 3:]
        assert torch.allclose(q.norm(dim=-1), torch.ones(x.shape[0], dtype=torch.float64), atol=1e-12)
        assert bool(((q[1:] * q[:-1]).sum(-1) > 0).all())  # no quaternion sign flips
        assert lab == ["pick", "show", "insert", "return"] and b.numel() == 3
        assert 0 < int(b[0]) < int(b[1]) < int(b[2]) < x.shape[0] - 1
        assert float((x[1:, :3] - x[:-1, :3]).norm(dim=-1).max()) < 0.05  # continuous wrist path (m)
        assert 4.0 < x.shape[0] * t.dt < 12.0  # seconds per demonstration, a plausible human pace
    n = torch.tensor([c.numel() for c in t.candidates], dtype=torch.float64)
    assert 7.0 <= float(n.mean()) <= 12.0  # about 9 per demonstration
    sc = boundary_scores([c.tolist() for c in t.candidates], [b.tolist() for b in t.true_boundaries], 3)
    assert sc["recall"] == 1.0


def test_chair_candidates_keep_the_phase_boundaries_across_seeds():
    # C* ⊆ C is what ProbS needs; checked on other seeds than the fixture's
    for seed in (1, 2, 3):
        t = load_task("chair", seed=seed)
        n = sum(c.numel() for c in t.candidates) / len(t.candidates)
        assert 7.0 <= n <= 12.0
        sc = boundary_scores([c.tolist() for c in t.candidates], [b.tolist() for b in t.true_boundaries], 3)
        assert sc["recall"] == 1.0


def test_chair_boundaries_are_stops_between_movements(chair):
    for x, b in zip(chair.demos, chair.true_boundaries):
        v = _chair_speed(x)
        cuts = [0, *b.tolist(), x.shape[0]]
        peaks = [float(v[cuts[i]:cuts[i + 1]].max()) for i in range(4)]
        for j, c in enumerate(b.tolist()):
            # the wrist (nearly) stops at a phase boundary, every phase moves at > 0.2 m/s
            assert float(v[max(0, c - 3):c + 4].min()) < 0.05
            assert min(peaks[j], peaks[j + 1]) > 0.2


def test_chair_phases_vary_like_a_human(chair):
    t = chair
    T = torch.tensor([x.shape[0] for x in t.demos], dtype=torch.float64)
    cuts = torch.stack([torch.cat([torch.zeros(1), b.to(torch.float64), torch.tensor([float(n)])])
                        for b, n in zip(t.true_boundaries, T)])
    shares = (cuts[:, 1:] - cuts[:, :-1]) / T[:, None]  # (6, 4) fraction of the demo per phase
    # phases keep no fixed share of the demonstration's time (timing varies phase by phase)
    assert float((shares.std(0) / shares.mean(0)).min()) > 0.05
    # different legs and holes: the wrist ends the pick and the insert phase at different places
    pick_end = torch.stack([x[int(b[0]), :3] for x, b in zip(t.demos, t.true_boundaries)])
    insert_end = torch.stack([x[int(b[2]), :3] for x, b in zip(t.demos, t.true_boundaries)])
    assert float(torch.cdist(pick_end, pick_end).max()) > 0.08
    assert float(torch.cdist(insert_end, insert_end).max()) > 0.08
    assert sorted(set(t.meta["legs"])) == [0, 1, 2, 3] and sorted(set(t.meta["holes"])) == [0, 1, 2, 3]
    # the wrist turns: the show phase ends far from the pick orientation
    for x, b in zip(t.demos, t.true_boundaries):
        assert abs(float((x[int(b[0]), 3:] * x[int(b[1]), 3:]).sum())) < 0.95


@pytest.mark.slow
def test_chair_true_phases_are_the_better_model(chair):
    # The library fitted to the true phases (cut at the nearest candidates, the segments ProbS can
    # use) explains the demonstrations better, summed over all segmentations of their candidate
    # graphs, than one time-normalised primitive per demonstration -- untempered and at ProbS'
    # tempered E-step -- and, untempered, better than any library that merges two phases.
    from pgm.inference.probs import auto_temperature, library_from_segments
    from pgm.models.segmentation import log_partition, segment_log_factors, segment_log_likelihood
    from pgm.promp import RBFBasis
    from pgm.segments import SegmentGraph

    t = chair
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(t.demos, t.candidates)]
    kappa = auto_temperature(graphs)
    basis = RBFBasis(15)

    def evidence(lib):
        """Σ_τ log Z(τ) untempered and with the segment table divided by κ (ProbS' E-step)."""
        tot = torch.zeros(2, dtype=torch.float64)
        for x, g in zip(t.demos, graphs):
            table = segment_log_likelihood(x, g, lib)
            for i, k in enumerate((1.0, kappa)):
                logf = segment_log_factors(g, table / k, torch.log(lib.weights))
                tot[i] += log_partition(g, logf)[-1] + g.log_prior_constant
        return tot

    def library(cuts_per_demo):
        segs = [[(a, b, i) for i, (a, b) in enumerate(zip([0, *c], [*c, x.shape[0]]))]
                for x, c in zip(t.demos, cuts_per_demo)]
        return library_from_segments(t.demos, segs, basis)[0]

    snapped = [[int(c[(c - v).abs().argmin()]) for v in b.tolist()] for b, c in zip(t.true_boundaries, t.candidates)]
    true_ev, one_ev = evidence(library(snapped)), evidence(library([[] for _ in t.demos]))
    assert float(true_ev[0]) > float(one_ev[0]) + 1000.0
    assert float(true_ev[1]) > float(one_ev[1]) + 20.0
    for j in range(3):
        merged = evidence(library([c[:j] + c[j + 1:] for c in snapped]))
        assert float(true_ev[0]) > float(merged[0])


def test_lasa_words_chain_real_shapes():
    t = load_task("lasa", seed=0, n_words=5)
    assert len(t.demos) == 5 and t.translation_invariant
    for x, b, lab in zip(t.demos, t.true_boundaries, t.true_labels):
        assert x.shape[1] == 2 and b.numel() == len(lab) - 1
        assert float((x[1:] - x[:-1]).norm(dim=-1).max()) < 5.0  # continuous (mm)
    sc = boundary_scores([c.tolist() for c in t.candidates], [b.tolist() for b in t.true_boundaries], 2)
    assert sc["recall"] == 1.0 and sc["precision"] < 0.5


def test_unknown_task():
    with pytest.raises(ConfigError):
        load_task("no-such-task")


def test_tasks_find_their_own_candidates():
    from pgm.segments import find_candidates
    from pgm.sim.tasks import SegmentationTask

    bare = load_task("letters", seed=3, words=["auy", "yua"], candidates=False)
    assert bare.candidates is None
    found = bare.with_candidates()
    assert [c.tolist() for c in found.candidates] == [
        find_candidates(x, "curvature", **bare.heuristic_params).tolist() for x in bare.demos]
    assert [c.tolist() for c in found.candidates] == [
        c.tolist() for c in load_task("letters", seed=3, words=["auy", "yua"]).candidates]
    with pytest.raises(ConfigError, match="no candidate heuristic"):
        SegmentationTask(name="plain", demos=bare.demos).with_candidates()


# --- the task registry ------------------------------------------------------------------------
def test_registry_loads_what_the_generators_make():
    from pgm.sim import tasks
    from pgm.sim.demos import make_demos, sequences
    from pgm.sim.letters import make_task

    a = tasks.load("letters", "segmentation", seed=3, words=["ayu"])
    b = make_task(seed=3, words=["ayu"])
    assert all(torch.equal(x, y) for x, y in zip(a.demos, b.demos)) and a.true_labels == b.true_labels
    ind = tasks.load_induction_task("toolbox", seed=0, connectivity=False)
    assert ind.sequences == sequences(make_demos("toolbox", seed=0)) and ind.primitive_connectivity is None
    settings = tasks.get("toolbox", "induction").settings
    assert (ind.eta_rules, ind.steps, ind.init, ind.weights) == (settings["eta_rules"], settings["steps"],
                                                                 settings["init"], settings["weights"])
    ind.weights["merge"] = 99.0  # a loaded task's settings are its own copy
    assert tasks.get("toolbox", "induction").settings["weights"]["merge"] == 1.0
    demo = tasks.load_demo_task("tictactoe", seed=1, n=2)
    assert len(demo.demos) == 2 and demo.name == "tictactoe"


def test_registry_names_kinds_and_errors():
    from pgm.sim import tasks

    assert set(tasks.names()) == {n for k in tasks.KINDS for n in tasks.names(k)}
    assert tasks.task_names() == sorted(tasks.names("segmentation"))
    for kind in tasks.KINDS:
        for name in tasks.names(kind):
            spec = tasks.get(name, kind)
            assert spec.kind == kind and spec.description
    with pytest.raises(ConfigError, match="unknown induction task 'chess'"):
        tasks.get("chess", "induction")
    with pytest.raises(ConfigError, match="unknown task kind"):
        tasks.names("games")
    with pytest.raises(ConfigError, match="name the kind"):
        tasks.get("table-tennis")
    data = tasks.induction_task([("a", "b")])
    assert data.name == "data" and data.steps == 400 and data.chains == 1 and data.init == "lgg"


def test_rl_tasks_are_models_with_settings():
    from pgm.models.anbn import AnbnTask
    from pgm.sim import tasks

    t = tasks.load("anbn", "rl", desired_length=6.0)
    assert isinstance(t.stages[0], AnbnTask) and t.stages[0].desired_length == 6.0
    assert t.settings is tasks.get("anbn", "rl").settings
    with pytest.raises(ConfigError, match="desired-length"):
        tasks.load("anbn", "rl", desired_length=-1.0)
