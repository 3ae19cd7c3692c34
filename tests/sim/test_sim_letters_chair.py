"""Segmentation tasks with ground truth: letters, chair assembly, LASA words."""

import pytest
import torch

from pgm.errors import ConfigError
from pgm.metrics import boundary_scores
from sim.tasks import load_task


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


def test_chair_demonstrations():
    t = load_task("chair", seed=0)
    assert len(t.demos) == 6 and not t.translation_invariant
    for x, b, lab in zip(t.demos, t.true_boundaries, t.true_labels):
        assert x.shape[1] == 7 and x.dtype == torch.float64
        q = x[:, 3:]
        assert torch.allclose(q.norm(dim=-1), torch.ones(x.shape[0], dtype=torch.float64), atol=1e-12)
        assert bool(((q[1:] * q[:-1]).sum(-1) > 0).all())  # no quaternion sign flips
        assert lab == ["pick", "show", "insert", "return"] and b.numel() == 3
        assert float((x[1:, :3] - x[:-1, :3]).norm(dim=-1).max()) < 0.05  # continuous wrist path (m)
    n = torch.tensor([c.numel() for c in t.candidates], dtype=torch.float64)
    assert 7.0 <= float(n.mean()) <= 12.0  # about 9 per demonstration
    sc = boundary_scores([c.tolist() for c in t.candidates], [b.tolist() for b in t.true_boundaries], 3)
    assert sc["recall"] == 1.0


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
