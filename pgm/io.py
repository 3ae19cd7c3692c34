"""Reading and writing pgm's data files -- never with pickle, always atomically.

Formats:

* **Demonstrations** ``.npz``: arrays ``demo_000``, ``demo_001``, ... (T_i x D floats, same D)
  and optionally ``candidates_000``, ... (one per demonstration: strictly increasing interior
  time indices ``0 < c < T_i - 1`` of candidate transition points).  Other arrays may be
  stored alongside (``save_demos(..., **extra_arrays)``) and are ignored by :func:`load_demos`.
* **Sequences** text: one demonstration per line, terminals separated by white space,
  ``#`` starts a comment, blank lines are skipped.
* **Libraries**: a JSON file (bases, names, format version) plus a sibling ``.npz`` with the
  arrays (``weights``, ``mean_w_000``, ``cov_w_000``, ``obs_cov_000``, ...); the JSON records
  the sibling's file name and SHA-256, so a mismatched pair is detected.
* **Grammars**: the text format of :meth:`pgm.grammar.Grammar.to_text`.

Every malformed file raises :class:`pgm.errors.FileFormatError` naming the file and the
problem.  Writes go to a temporary file in the same folder followed by ``os.replace``, so an
interrupted write never leaves a half-written file behind.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from .errors import DataError, FileFormatError, GrammarError

__all__ = ["load_demos", "save_demos", "load_sequences", "save_sequences", "load_library", "save_library",
           "load_grammar", "save_grammar", "atomic_write_bytes", "atomic_write_text"]

_DEMO = re.compile(r"^demo_(\d+)$")
_CAND = re.compile(r"^candidates_(\d+)$")
LIBRARY_FORMAT = "pgm-library"
LIBRARY_VERSION = 1


# --------------------------------------------------------------------------------------------
# atomic writes
# --------------------------------------------------------------------------------------------

def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_text(path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_npz(path) -> dict:
    """All arrays of an .npz file (no pickle), or FileFormatError."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "file not found")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise FileFormatError(path, "not an .npz archive (a single .npy array?)")
        with data:
            return {k: data[k] for k in data.files}
    except FileFormatError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc):
            raise FileFormatError(path, "holds pickled or object data, which would need pickle (refused)") from None
        raise FileFormatError(path, f"not a readable .npz archive ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise FileFormatError(path, f"not a readable .npz archive ({exc})") from None


# --------------------------------------------------------------------------------------------
# demonstrations
# --------------------------------------------------------------------------------------------

def _check_numbering(path, indices: dict, kind: str) -> list:
    ordered = sorted(indices)
    expected = list(range(len(ordered)))
    if ordered != expected:
        missing = sorted(set(expected) - set(ordered))
        which = f"{kind}_{missing[0]:03d}" if missing else f"{kind}_{ordered[-1]:03d}"
        raise FileFormatError(path, f"{kind} arrays must be numbered 000, 001, ... without gaps ({which} missing)")
    return [indices[i] for i in ordered]


def load_demos(path):
    """Read demonstrations: ``(demos, candidates)``.

    ``demos`` a list of (T_i, D) float64 tensors; ``candidates`` a list of long tensors (sorted
    interior indices, one per demonstration) or None when the file has none.  Candidate arrays
    may be in any order, repeat indices and include the ends ``0`` and ``T - 1`` (which are
    always boundaries and are dropped); indices outside ``0..T-1`` are an error.
    """
    arrays = _load_npz(path)
    demo_keys, cand_keys = {}, {}
    for k in arrays:
        m, c = _DEMO.match(k), _CAND.match(k)
        if m:
            demo_keys[int(m.group(1))] = k
        elif c:
            cand_keys[int(c.group(1))] = k
    if not demo_keys:
        raise FileFormatError(path, "no demo_000, demo_001, ... arrays")
    names = _check_numbering(path, demo_keys, "demo")
    demos = []
    for name in names:
        a = arrays[name]
        if a.ndim != 2:
            raise FileFormatError(path, f"{name} must be a T x D array, got {a.ndim} dimension(s) {a.shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise FileFormatError(path, f"{name} has non-numeric dtype {a.dtype}")
        if a.shape[0] < 2 or a.shape[1] < 1:
            raise FileFormatError(path, f"{name} has shape {a.shape}; need at least 2 samples and 1 DoF")
        if not np.isfinite(a).all():
            bad = "NaN" if np.isnan(a).any() else "infinite"
            raise FileFormatError(path, f"{name} contains {bad} values")
        if demos and a.shape[1] != demos[0].shape[1]:
            raise FileFormatError(path, f"{name} has D={a.shape[1]} but demo_000 has D={demos[0].shape[1]}")
        demos.append(torch.as_tensor(np.array(a, dtype=np.float64)))
    if not cand_keys:
        return demos, None
    extra = sorted(set(cand_keys) - set(range(len(demos))))
    if extra:
        raise FileFormatError(path, f"candidates_{extra[0]:03d} has no matching demo_{extra[0]:03d}")
    missing = sorted(set(range(len(demos))) - set(cand_keys))
    if missing:
        raise FileFormatError(path, f"candidates_{missing[0]:03d} missing (candidates must be given for every demo)")
    candidates = []
    for i in range(len(demos)):
        name = cand_keys[i]
        c = arrays[name]
        if c.ndim != 1:
            raise FileFormatError(path, f"{name} must be a 1-D array of time indices, got shape {c.shape}")
        if np.issubdtype(c.dtype, np.floating):
            if not np.isfinite(c).all() or not (c == np.round(c)).all():
                raise FileFormatError(path, f"{name} must contain integer time indices")
        elif not np.issubdtype(c.dtype, np.integer):
            raise FileFormatError(path, f"{name} has non-integer dtype {c.dtype}")
        c = c.astype(np.int64)
        T = demos[i].shape[0]
        if c.size and (c.min() < 0 or c.max() > T - 1):
            raise FileFormatError(path, f"{name} has indices outside 0..{T - 1} of demo_{i:03d} (T={T})")
        # the two ends are always boundaries: candidates there (a common convention) are dropped;
        # order and repeats carry no information, so the set is sorted
        c = np.unique(c)
        c = c[(c > 0) & (c < T - 1)]
        candidates.append(torch.as_tensor(c, dtype=torch.long))
    return demos, candidates


def save_demos(path, demos: Sequence, candidates: Sequence | None = None, **extra_arrays) -> None:
    """Write demonstrations (and optional candidates, extra arrays) to an .npz file atomically.

    ``demos`` list of (T_i, D) arrays/tensors; ``candidates`` None or one sorted interior index
    array per demonstration.  Invalid input raises :class:`pgm.errors.DataError`.
    """
    demos = list(demos)
    if not demos:
        raise DataError("save_demos: no demonstrations")
    arrays = {}
    for i, d in enumerate(demos):
        a = torch.as_tensor(d).detach().cpu().numpy() if isinstance(d, torch.Tensor) else np.asarray(d)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[0] < 2:
            raise DataError(f"save_demos: demo {i} must be T x D with T >= 2, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise DataError(f"save_demos: demo {i} contains NaN or infinite values")
        if arrays and a.shape[1] != arrays["demo_000"].shape[1]:
            raise DataError(f"save_demos: demo {i} has D={a.shape[1]}, demo 0 has D={arrays['demo_000'].shape[1]}")
        arrays[f"demo_{i:03d}"] = a.astype(np.float64)
    if candidates is not None:
        candidates = list(candidates)
        if len(candidates) != len(demos):
            raise DataError(f"save_demos: {len(candidates)} candidate arrays for {len(demos)} demos")
        for i, c in enumerate(candidates):
            c = np.asarray(torch.as_tensor(c).cpu().numpy() if isinstance(c, torch.Tensor) else c).reshape(-1)
            if c.size and np.issubdtype(c.dtype, np.floating) and not (c == np.round(c)).all():
                raise DataError(f"save_demos: candidates {i} must be integer indices")
            c = c.astype(np.int64)
            T = arrays[f"demo_{i:03d}"].shape[0]
            if c.size and (c.min() <= 0 or c.max() >= T - 1 or not (np.diff(c) > 0).all()):
                raise DataError(f"save_demos: candidates {i} must be strictly increasing interior indices in 1..{T - 2}")
            arrays[f"candidates_{i:03d}"] = c
    for k, v in extra_arrays.items():
        if _DEMO.match(k) or _CAND.match(k):
            raise DataError(f"save_demos: extra array name {k!r} clashes with the demo/candidate arrays")
        v = torch.as_tensor(v).cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
        if v.dtype == object:
            raise DataError(f"save_demos: extra array {k!r} has dtype object (would need pickle)")
        arrays[k] = v
    atomic_write_bytes(path, _npz_bytes(arrays))


# --------------------------------------------------------------------------------------------
# sequences
# --------------------------------------------------------------------------------------------

def _read_text(path) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileFormatError(path, "file not found") from None
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except IsADirectoryError:
        raise FileFormatError(path, "is a directory, not a file") from None


def load_sequences(path) -> list[tuple[str, ...]]:
    """Read symbol sequences: one per line, terminals separated by white space, ``#`` comments."""
    text = _read_text(path)
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(tuple(line.split()))
    if not out:
        raise FileFormatError(path, "no sequences (only blank or comment lines)")
    return out


def save_sequences(path, sequences: Iterable[Sequence[str]], header: str | None = None) -> None:
    """Write symbol sequences, one per line (atomically).  ``header`` becomes ``#`` comment lines."""
    lines = []
    if header:
        lines += [f"# {h}".rstrip() for h in header.splitlines()]
    n = 0
    for i, seq in enumerate(sequences):
        if isinstance(seq, str):
            raise DataError(f"save_sequences: sequence {i} is a string; give a sequence of symbols")
        seq = [str(s) for s in seq]
        if not seq:
            raise DataError(f"save_sequences: sequence {i} is empty (cannot be written as a line)")
        for s in seq:
            if not s or any(ch.isspace() for ch in s) or "#" in s:
                raise DataError(f"save_sequences: symbol {s!r} of sequence {i} contains white space or '#'")
        lines.append(" ".join(seq))
        n += 1
    if n == 0:
        raise DataError("save_sequences: no sequences")
    atomic_write_text(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# libraries
# --------------------------------------------------------------------------------------------

def _sibling(path: Path) -> Path:
    if path.suffix == ".npz":
        raise DataError(f"{path}: a library is saved as JSON; choose a name ending in .json")
    return path.with_suffix(".npz") if path.suffix else path.with_name(path.name + ".npz")


def save_library(path, library) -> None:
    """Write a :class:`pgm.promp.Library` as JSON (``path``) plus a sibling ``.npz`` of arrays."""
    from .promp import Library

    if not isinstance(library, Library):
        raise DataError("save_library needs a pgm.promp.Library")
    path = Path(path)
    npz_path = _sibling(path)
    arrays = {"weights": library.weights.numpy()}
    entries = []
    for k, p in enumerate(library.promps):
        arrays[f"mean_w_{k:03d}"] = p.mean_w.numpy()
        arrays[f"cov_w_{k:03d}"] = p.cov_w.numpy()
        arrays[f"obs_cov_{k:03d}"] = p.obs_cov.numpy()
        entries.append({"basis": p.basis.to_dict(), "n_dof": p.n_dof})
    data = _npz_bytes(arrays)
    meta = {
        "format": LIBRARY_FORMAT,
        "version": LIBRARY_VERSION,
        "n_primitives": len(library),
        "n_dof": library.n_dof,
        "names": list(library.names) if library.names is not None else None,
        "arrays": npz_path.name,
        "arrays_sha256": hashlib.sha256(data).hexdigest(),
        "promps": entries,
    }
    atomic_write_bytes(npz_path, data)
    atomic_write_text(path, json.dumps(meta, indent=2) + "\n")


def load_library(path):
    """Read a library written by :func:`save_library`: a :class:`pgm.promp.Library`."""
    from .promp import Library, ProMP, basis_from_dict

    path = Path(path)
    text = _read_text(path)
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"bad JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    if not isinstance(meta, dict) or meta.get("format") != LIBRARY_FORMAT:
        raise FileFormatError(path, f"not a pgm library file (missing \"format\": \"{LIBRARY_FORMAT}\")")
    if meta.get("version") != LIBRARY_VERSION:
        raise FileFormatError(path, f"unsupported library version {meta.get('version')!r}")
    for key in ("promps", "arrays"):
        if key not in meta:
            raise FileFormatError(path, f"missing key {key!r}")
    entries = meta["promps"]
    if not isinstance(entries, list) or not entries:
        raise FileFormatError(path, "\"promps\" must be a non-empty list")
    npz_path = path.parent / str(meta["arrays"])
    if not npz_path.exists():
        raise FileFormatError(path, f"its arrays file {npz_path.name} is missing")
    digest = meta.get("arrays_sha256")
    if digest is not None and hashlib.sha256(npz_path.read_bytes()).hexdigest() != digest:
        raise FileFormatError(npz_path, f"does not match {path.name} (SHA-256 differs; written by another save?)")
    arrays = _load_npz(npz_path)

    def get(name):
        if name not in arrays:
            raise FileFormatError(npz_path, f"missing array {name!r}")
        a = arrays[name]
        if not np.issubdtype(a.dtype, np.floating):
            raise FileFormatError(npz_path, f"array {name!r} has non-float dtype {a.dtype}")
        if not np.isfinite(a).all():
            raise FileFormatError(npz_path, f"array {name!r} contains NaN or infinite values")
        return torch.as_tensor(np.array(a, dtype=np.float64))

    promps = []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("basis"), dict):
            raise FileFormatError(path, f"promps[{k}] needs a \"basis\" object")
        try:
            basis = basis_from_dict(entry["basis"])
        except (KeyError, TypeError, DataError) as exc:
            raise FileFormatError(path, f"promps[{k}]: bad basis ({exc})") from None
        mean_w, cov_w, obs_cov = get(f"mean_w_{k:03d}"), get(f"cov_w_{k:03d}"), get(f"obs_cov_{k:03d}")
        if mean_w.ndim != 1 or cov_w.ndim != 2 or obs_cov.ndim != 2:
            raise FileFormatError(npz_path, f"primitive {k}: mean_w must be 1-D, cov_w and obs_cov 2-D")
        try:
            promps.append(ProMP(basis, mean_w, cov_w, obs_cov))
        except DataError as exc:
            raise FileFormatError(npz_path, f"primitive {k}: {exc}") from None
    try:
        return Library(tuple(promps), get("weights"), meta.get("names"))
    except DataError as exc:
        raise FileFormatError(path, str(exc)) from None


# --------------------------------------------------------------------------------------------
# grammars
# --------------------------------------------------------------------------------------------

def save_grammar(path, grammar) -> None:
    """Write a :class:`pgm.grammar.Grammar` in its text format (atomically)."""
    atomic_write_text(path, grammar.to_text().rstrip("\n") + "\n")


def load_grammar(path):
    """Read a grammar text file (NLTK PCFG strings accepted); errors name the file and line."""
    from .grammar import Grammar

    text = _read_text(path)
    try:
        return Grammar.from_text(text, source=str(path))
    except GrammarError:
        raise
    except DataError as exc:  # pragma: no cover - defensive
        raise FileFormatError(path, str(exc)) from None
