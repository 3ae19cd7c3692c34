import json
import os
import pickle

import numpy as np
import pytest
import torch

from pgm.errors import DataError, FileFormatError, GrammarError
from pgm.grammar import Grammar
from pgm.io import (load_demos, load_grammar, load_library, load_sequences, save_demos, save_grammar,
                    save_library, save_sequences)
from pgm.promp import Library, ProMP, RBFBasis, VonMisesBasis

F64 = torch.float64


def _demos():
    g = torch.Generator().manual_seed(0)
    return [torch.randn(T, 3, dtype=F64, generator=g) for T in (12, 30, 7)]


# ---------------------------------------------------------------------------------- demos

def test_demos_round_trip_with_candidates_and_extras(tmp_path):
    demos = _demos()
    cands = [torch.tensor([3, 5, 9]), torch.tensor([], dtype=torch.long), torch.tensor([1, 5])]
    p = tmp_path / "d.npz"
    save_demos(p, demos, cands, labels=np.array([1, 2, 3]))
    back, back_c = load_demos(p)
    assert len(back) == 3 and all(b.dtype == F64 and torch.equal(a, b) for a, b in zip(demos, back))
    assert all(torch.equal(a, b) and b.dtype == torch.long for a, b in zip(cands, back_c))
    assert sorted(np.load(p).files) == sorted(
        ["demo_000", "demo_001", "demo_002", "candidates_000", "candidates_001", "candidates_002", "labels"])
    save_demos(p, demos)
    back, back_c = load_demos(p)
    assert back_c is None and len(back) == 3


def _write(p, **arrays):
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize("arrays,problem", [
    (dict(other=np.zeros(3)), "no demo_000"),
    (dict(demo_000=np.zeros((5, 2)), demo_002=np.zeros((5, 2))), "demo_001 missing"),
    (dict(demo_000=np.zeros(5)), "T x D"),
    (dict(demo_000=np.zeros((1, 2))), "at least 2 samples"),
    (dict(demo_000=np.array([[0.0, np.nan], [1.0, 2.0]])), "NaN"),
    (dict(demo_000=np.zeros((5, 2)), demo_001=np.zeros((5, 3))), "D=3"),
    (dict(demo_000=np.zeros((9, 2)), candidates_000=np.array([-1, 4])), "outside 0..8"),
    (dict(demo_000=np.zeros((9, 2)), candidates_000=np.array([4, 9])), "outside 0..8"),
    (dict(demo_000=np.zeros((9, 2)), candidates_000=np.array([2.5])), "integer"),
    (dict(demo_000=np.zeros((9, 2)), demo_001=np.zeros((9, 2)), candidates_000=np.array([2])), "candidates_001 missing"),
    (dict(demo_000=np.zeros((9, 2)), candidates_000=np.array([2]), candidates_001=np.array([3])), "no matching demo_001"),
])
def test_malformed_demo_files_name_file_and_problem(tmp_path, arrays, problem):
    p = _write(tmp_path / "bad.npz", **arrays)
    with pytest.raises(FileFormatError, match=problem) as info:
        load_demos(p)
    assert str(p) in str(info.value) and info.value.path == str(p)


def test_candidates_may_include_the_ends_and_come_in_any_order(tmp_path):
    p = _write(tmp_path / "c.npz", demo_000=np.zeros((9, 2)), candidates_000=np.array([8, 4, 0, 2, 4]),
               demo_001=np.zeros((5, 2)), candidates_001=np.array([0, 4]))
    _, cands = load_demos(p)
    assert [c.tolist() for c in cands] == [[2, 4], []]


def test_demo_files_never_unpickle(tmp_path):
    p = tmp_path / "obj.npz"
    np.savez(p, demo_000=np.array([{"evil": 1}, None], dtype=object))
    with pytest.raises(FileFormatError, match="pickle"):
        load_demos(p)
    q = tmp_path / "pickled.npz"
    q.write_bytes(pickle.dumps({"demo_000": [[1.0, 2.0]]}))
    with pytest.raises(FileFormatError):
        load_demos(q)
    r = tmp_path / "garbage.npz"
    r.write_bytes(b"not a zip file at all")
    with pytest.raises(FileFormatError, match="garbage.npz"):
        load_demos(r)
    with pytest.raises(FileFormatError, match="not found"):
        load_demos(tmp_path / "missing.npz")


def test_save_demos_validates_and_is_atomic(tmp_path):
    p = tmp_path / "d.npz"
    save_demos(p, _demos())
    before = p.read_bytes()
    bad = _demos()
    bad[1][0, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        save_demos(p, bad)
    with pytest.raises(DataError, match="strictly increasing"):
        save_demos(p, _demos(), [[3, 2], [], []])
    assert p.read_bytes() == before  # a failed save leaves the old file intact
    assert [f for f in os.listdir(tmp_path) if f.endswith(".tmp")] == []


# ---------------------------------------------------------------------------------- sequences

def test_sequences_round_trip_and_comments(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("# header\npick place  # trailing\n\n  a b c\n# only comment\nx\n")
    assert load_sequences(p) == [("pick", "place"), ("a", "b", "c"), ("x",)]
    seqs = [("a", "b"), ("c",), ("pick_near", "to", "place")]
    save_sequences(p, seqs, header="demo sequences")
    assert load_sequences(p) == seqs
    assert p.read_text().startswith("# demo sequences\n")


def test_sequences_errors(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("# nothing here\n\n")
    with pytest.raises(FileFormatError, match="no sequences"):
        load_sequences(p)
    p.write_bytes(b"a b \xff\xfe\n")
    with pytest.raises(FileFormatError, match="UTF-8"):
        load_sequences(p)
    with pytest.raises(DataError, match="white space"):
        save_sequences(tmp_path / "t.txt", [("a b", "c")])
    with pytest.raises(DataError, match="empty"):
        save_sequences(tmp_path / "t.txt", [("a",), ()])


# ---------------------------------------------------------------------------------- libraries

def _library():
    demos = _demos()
    a = ProMP.fit(demos, n_basis=4)
    b = ProMP.fit([d.flip(0) for d in demos], basis=VonMisesBasis(5, kappa=2.5), obs_noise=0.01)
    c = ProMP.fit(demos[:2], basis=RBFBasis(3, width=0.2))
    return Library((a, b, c), torch.tensor([0.2, 0.5, 0.3], dtype=F64), names=("reach", "wipe", "lift"))


def test_library_round_trip_is_exact(tmp_path):
    lib = _library()
    p = tmp_path / "lib.json"
    save_library(p, lib)
    assert [f.name for f in tmp_path.glob("*.npz")] == [json.loads(p.read_text())["arrays"]]
    back = load_library(p)
    assert back.names == lib.names and torch.equal(back.weights, lib.weights)
    for a, b in zip(lib, back):
        assert a.basis == b.basis
        assert torch.equal(a.mean_w, b.mean_w) and torch.equal(a.cov_w, b.cov_w) and torch.equal(a.obs_cov, b.obs_cov)
    x = _demos()[0]
    assert torch.equal(lib[1].log_prob(x), back[1].log_prob(x))
    meta = json.loads(p.read_text())
    assert meta["format"] == "pgm-library" and meta["arrays"] == f"lib.{meta['arrays_sha256'][:12]}.npz"


def test_malformed_library_files(tmp_path):
    lib = _library()
    p = tmp_path / "lib.json"
    save_library(p, lib)
    good = p.read_text()
    p.write_text("{not json")
    with pytest.raises(FileFormatError, match="bad JSON"):
        load_library(p)
    p.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(FileFormatError, match="not a pgm library"):
        load_library(p)
    meta = json.loads(good)
    meta["promps"][0]["basis"] = {"type": "fourier", "n_basis": 3}
    p.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match="bad basis"):
        load_library(p)
    # arrays file replaced by one that does not match
    p.write_text(good)
    npz = tmp_path / json.loads(good)["arrays"]
    arrays = dict(np.load(npz))
    del arrays["cov_w_001"]
    with open(npz, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(FileFormatError, match="SHA-256"):
        load_library(p)
    meta = json.loads(good)
    meta["arrays_sha256"] = None
    p.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match="cov_w_001"):
        load_library(p)
    os.remove(npz)
    with pytest.raises(FileFormatError, match="missing"):
        load_library(p)


# ---------------------------------------------------------------------------------- grammars

def test_grammar_round_trip_and_errors(tmp_path):
    g = Grammar.from_text("START -> MOVE [1.0]\nMOVE -> pick_near TO [0.4] | pick_far TO [0.6]\nTO -> place [1.0]\n")
    p = tmp_path / "g.txt"
    save_grammar(p, g)
    assert load_grammar(p) == g
    p.write_text("START -> A [0.5] | B [0.2]\n")
    with pytest.raises(GrammarError, match="g.txt"):
        load_grammar(p)
    with pytest.raises(FileFormatError, match="not found"):
        load_grammar(tmp_path / "none.txt")
