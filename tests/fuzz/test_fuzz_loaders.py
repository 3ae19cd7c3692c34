"""Property suite over every loader: grammar text, sequences, .npz demonstrations, library JSON
and the collision-map cache.  For any generated file a loader returns a valid object or raises
a pgm.errors.PgmError naming the file -- never another exception, never a silent change of the
data (round trips), never more memory than the budget (forged headers are refused unread)."""

from __future__ import annotations

import io
import json
import math
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st

from pgm.errors import FileFormatError, GrammarError, PgmError
from pgm.io import (load_demos, load_grammar, load_library, load_sequences, save_demos, save_grammar,
                    save_library, save_sequences)

from fuzzing import LOADER

TMP = Path(tempfile.mkdtemp(prefix="pgm-fuzz-"))


def _file(name: str, data: bytes) -> Path:
    p = TMP / name
    p.write_bytes(data)
    return p


# -------------------------------------------------------------------------------------- text
SYMBOL = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="#"), min_size=1, max_size=6)
TEXT_CHARS = st.sampled_from(list("ab ST->|[]()0.51\n\t#\v\f\r\x00\ufeff\u2028é'\"") + ["->", "0.5", " | ", "\n"])


@LOADER
@given(st.lists(TEXT_CHARS, max_size=40).map("".join) | st.binary(max_size=60))
def test_grammar_loader_returns_a_grammar_or_a_clean_error(content):
    data = content.encode("utf-8") if isinstance(content, str) else content
    p = _file("g.txt", data)
    try:
        g = load_grammar(p)
    except PgmError as exc:
        assert str(p) in str(exc) or isinstance(exc, GrammarError)
        return
    assert not any(s.startswith("\ufeff") for s in g.nonterminals)  # a BOM never joins a symbol
    save_grammar(TMP / "g2.txt", g)
    assert load_grammar(TMP / "g2.txt") == g


@LOADER
@given(st.lists(st.lists(SYMBOL, min_size=1, max_size=4), min_size=1, max_size=4), st.booleans())
def test_sequences_round_trip_or_refused_at_save(seqs, bom):
    p = TMP / "s.txt"
    try:
        save_sequences(p, seqs)
    except PgmError:
        assert any(any(ch.isspace() or ord(ch) < 32 or ch in "\x7f\ufeff" for ch in s) for q in seqs for s in q)
        return
    if bom:
        p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert load_sequences(p) == [tuple(q) for q in seqs]  # nothing split, joined, dropped or prefixed


@LOADER
@given(st.lists(TEXT_CHARS, max_size=40).map("".join) | st.binary(max_size=60))
def test_sequence_loader_never_splits_a_line_silently(content):
    data = content.encode("utf-8") if isinstance(content, str) else content
    p = _file("s.txt", data)
    try:
        seqs = load_sequences(p)
    except FileFormatError as exc:
        assert exc.path == str(p)
        return
    text = data.decode("utf-8").lstrip("\ufeff")
    lines = [ln.split("#", 1)[0].split() for ln in text.replace("\r\n", "\n").replace("\r", "\n").split("\n")]
    assert seqs == [tuple(ln) for ln in lines if ln]  # one sequence per newline-separated line
    assert all(s and not any(ord(ch) < 32 for ch in s) for q in seqs for s in q)


def test_vertical_tab_and_bom_cases():
    p = _file("vt.txt", "a b\vc d\n".encode())
    with pytest.raises(FileFormatError, match="line 1: control character"):
        load_sequences(p)
    p = _file("bom.txt", "\ufeffS -> a [1.0]\n".encode())
    assert load_grammar(p).start == "S"
    p = _file("bom.seq", "\ufeffa b\n".encode())
    assert load_sequences(p) == [("a", "b")]


# -------------------------------------------------------------------------------------- .npz
NAMES = st.sampled_from(["demo_000", "demo_001", "demo_0", "demo_1", "demo_002", "candidates_000",
                         "candidates_001", "candidates_0", "labels", "demo_x"])
DTYPES = st.sampled_from(["f8", "f4", "i8", "i2", "u1", "?", "c16", "U3", "S2"])


@st.composite
def arrays(draw):
    dtype = np.dtype(draw(DTYPES))
    shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=3)))
    values = draw(st.lists(st.sampled_from([0, 1, 2, -1, 7, 0.5, math.nan, math.inf, 1e300]),
                           min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    with np.errstate(all="ignore"):
        try:
            return np.array(values, dtype=np.float64).astype(dtype).reshape(shape)
        except (ValueError, OverflowError):
            return np.zeros(shape, dtype=dtype)


def _npz(arrs: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrs)
    return buf.getvalue()


@LOADER
@given(st.dictionaries(NAMES, arrays(), max_size=4))
def test_demo_loader_returns_demos_or_a_clean_error(arrs):
    p = _file("d.npz", _npz(arrs))
    try:
        demos, cands = load_demos(p)
    except FileFormatError as exc:
        assert exc.path == str(p)
        return
    numbered = {int(k.split("_")[1]) for k in arrs if k.startswith("demo_") and k[5:].isdigit()}
    assert len(demos) == len(numbered)  # every demonstration is kept (demo_0 and demo_000 are refused)
    for x in demos:
        assert x.dtype == torch.float64 and x.ndim == 2 and bool(torch.isfinite(x).all())
    if cands is not None:
        assert all(((c > 0) & (c < x.shape[0] - 1)).all() for c, x in zip(cands, demos))


@LOADER
@given(st.binary(max_size=40), st.integers(0, 400), st.booleans())
def test_corrupted_npz_bytes_give_a_clean_error(noise, at, truncate):
    good = _npz({"demo_000": np.arange(12.0).reshape(6, 2), "candidates_000": np.array([2, 3])})
    at = min(at, len(good))
    data = good[:at] if truncate else good[:at] + noise + good[at + len(noise):]
    p = _file("c.npz", data)
    try:
        demos, _ = load_demos(p)
    except FileFormatError:
        return
    assert len(demos) == 1 and demos[0].shape == (6, 2)


def _forged_npz(shape, declared: int | None = None) -> bytes:
    """A tiny .npz whose one member's header claims ``shape`` (a 314-byte file can claim 149 GiB)."""
    header = {"descr": "<f8", "fortran_order": False, "shape": tuple(shape)}
    h = repr(header).encode("latin1")
    h += b" " * (63 - (len(h) + 10) % 64) + b"\n"
    member = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + b"\x00" * 16
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("demo_000.npy", member)
    return buf.getvalue()


@LOADER
@given(st.lists(st.integers(0, 10 ** 12), min_size=1, max_size=3))
def test_forged_npz_headers_are_refused_without_allocating(shape):
    p = _file("forged.npz", _forged_npz(shape))
    try:
        demos, _ = load_demos(p)
    except FileFormatError as exc:
        assert "header claims" in str(exc) or "must be" in str(exc) or "at least" in str(exc)
        return
    assert int(np.prod(shape)) * 8 == 16  # only a header that matches the stored bytes loads


def test_zip_bomb_is_refused_by_its_declared_size():
    from pgm.budget import budget_setting

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("demo_000.npy", "w", force_zip64=True) as f:
            header = {"descr": "<f8", "fortran_order": False, "shape": (1 << 20, 8)}
            h = repr(header).encode("latin1")
            h += b" " * (63 - (len(h) + 10) % 64) + b"\n"
            f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h)
            zeros = bytes(1 << 20)
            for _ in range(64):  # 64 MiB of zeros, about 64 kB compressed
                f.write(zeros)
    p = _file("bomb.npz", buf.getvalue())
    assert p.stat().st_size < 2 << 20
    with budget_setting("32M"), pytest.raises(PgmError, match="memory"):
        load_demos(p)
    with budget_setting("1G"):  # within the budget the same file loads (a valid array of zeros)
        demos, _ = load_demos(p)
    assert demos[0].shape == (1 << 20, 8) and float(demos[0].abs().max()) == 0.0


# -------------------------------------------------------------------------------------- library
def _library_pair():
    from pgm.promp import Library, ProMP

    g = torch.Generator().manual_seed(0)
    demos = [torch.randn(9, 2, dtype=torch.float64, generator=g).cumsum(0) for _ in range(3)]
    lib = Library((ProMP.fit(demos, 4), ProMP.fit([d.flip(0) for d in demos], 4)), names=("ab", "cd"))
    save_library(TMP / "lib.json", lib)
    return json.loads((TMP / "lib.json").read_text()), lib


META, LIB = _library_pair()
JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-3, 10 ** 12) | st.floats(allow_nan=False)
                           | st.text(max_size=5), lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
                           max_leaves=6)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


PATHS = [p for p in _paths(META) if p]


@LOADER
@given(st.sampled_from(PATHS), JSON_VALUES)
def test_library_loader_returns_a_library_or_a_clean_error(path, value):
    meta = json.loads(json.dumps(META))
    node = meta
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    p = TMP / "lib-mut.json"
    p.write_text(json.dumps(meta))
    try:
        lib = load_library(p)
    except FileFormatError:
        return
    assert len(lib) == len(LIB)
    assert lib.names is None or all(isinstance(n, str) for n in lib.names)
    if path == ("names",):
        assert value is None or (isinstance(value, list) and tuple(value) == lib.names)  # "ab" never becomes ('a', 'b')


def test_library_names_string_is_refused():
    meta = dict(META, names="ab")
    p = TMP / "lib-names.json"
    p.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match="names"):
        load_library(p)


# -------------------------------------------------------------------------------------- cache
@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    import os

    from pgm.sim import collision

    folder = tmp_path_factory.mktemp("cache")
    old = os.environ.get("PGM_CACHE_DIR")
    os.environ["PGM_CACHE_DIR"] = str(folder)
    fresh = collision.collision_data(method="capsules", n_steps=3, cache=True)
    entry = next(folder.glob("collision-*.json"))
    yield collision, entry, fresh, json.loads(entry.read_text())
    if old is None:
        os.environ.pop("PGM_CACHE_DIR", None)
    else:
        os.environ["PGM_CACHE_DIR"] = old


@LOADER
@given(data=st.data())
def test_cache_entries_are_used_only_when_valid(cache_env, data):
    collision, entry, fresh, stored = cache_env
    paths = [p for p in _paths(stored) if p]
    obj = json.loads(json.dumps(stored))
    kind = data.draw(st.sampled_from(["replace", "whole", "bytes"]))
    if kind == "whole":
        text = json.dumps(data.draw(JSON_VALUES))
    elif kind == "bytes":
        text = data.draw(st.binary(max_size=30)).decode("latin1")
    else:
        path = data.draw(st.sampled_from(paths))
        node = obj
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = data.draw(JSON_VALUES)
        text = json.dumps(obj)
    params = stored["params"]
    loaded = collision._load_cache(_write_text(entry.with_name("probe.json"), text), params)
    if loaded is not None:  # only an entry equal to the computed one can be served
        assert loaded == {k: v for k, v in stored.items() if k not in ("params", "sha256")}


def _write_text(p: Path, text: str) -> Path:
    p.write_text(text, encoding="latin1" if any(ord(c) > 127 for c in text) else "utf-8")
    return p


@pytest.mark.parametrize("content", ["[1,2,3]", "null", "{}", "wrong-map", "one-by-two"])
def test_bad_cache_files_are_recomputed(cache_env, content):
    collision, entry, fresh, stored = cache_env
    if content == "wrong-map":
        bad = dict(stored, collision_map=[[False] * 9 for _ in range(9)], n_collisions=0)
        text = json.dumps(bad)
    elif content == "one-by-two":
        text = json.dumps(dict(stored, collision_map=[[True, False]]))
    else:
        text = content
    entry.write_text(text)
    again = collision.collision_data(method="capsules", n_steps=3, cache=True)
    assert not again["cached"] and again["collision_map"] == fresh["collision_map"]
    assert collision.collision_data(method="capsules", n_steps=3, cache=True)["cached"]  # rewritten, valid
