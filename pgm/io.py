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
import secrets
import stat
import zipfile
import zlib
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from .errors import DataError, FileFormatError, GrammarError, OutputPathError, PgmError

__all__ = ["load_demos", "save_demos", "load_sequences", "save_sequences", "load_library", "save_library",
           "load_grammar", "save_grammar", "atomic_write_bytes", "atomic_write_text", "atomic_write_figure",
           "check_output_path", "check_figure_path", "FIGURE_FORMATS",
           "load_library_categories", "save_json", "load_json", "save_policy", "load_policy"]

_DEMO = re.compile(r"^demo_(\d+)$")
_CAND = re.compile(r"^candidates_(\d+)$")
LIBRARY_FORMAT = "pgm-library"
LIBRARY_VERSION = 1


# --------------------------------------------------------------------------------------------
# atomic writes
# --------------------------------------------------------------------------------------------
# The rules (docs/reliability.md): a write goes to the file the path names after following
# symlinks; it may create a new regular file or replace an existing regular file, nothing else
# (a directory, FIFO, device node or socket is refused with OutputPathError before anything is
# written); the data go to an unnamed or hidden temporary file in the target's folder, are
# flushed to disk, and replace the target in one rename, so a reader or a crash sees the old
# file or the new one, never a truncated one; the temporary file is removed on every error; a
# new file gets the mode 0666 minus the umask, a replaced file keeps its mode.

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))

FIGURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff")
"""File extensions a figure may be written as (``--plot`` validates against them)."""


def check_output_path(path) -> Path:
    """The regular file an atomic write to ``path`` would replace or create (symlinks followed).

    Raises :class:`pgm.errors.OutputPathError` when the path (or what a symlink points to) is a
    directory, FIFO, device node or socket, or when a folder on the way is a file."""
    path = Path(path)
    if str(path) == "" or path.name in ("", ".", ".."):
        raise OutputPathError(path, "is not a file name")
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise OutputPathError(path, "a folder on the way is a file, not a folder") from None
    if st is not None:
        for test, kind in _KINDS:
            if test(st.st_mode):
                raise OutputPathError(path, f"is {kind}; pgm writes only regular files (give a file name)")
    parent = real.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(path, f"{parent} is a file, not a folder")
    return real


def check_figure_path(path) -> Path:
    """:func:`check_output_path` plus a figure format: the extension must be one of
    :data:`FIGURE_FORMATS` (a name without one is refused rather than silently given ``.png``)."""
    ext = Path(path).suffix.lstrip(".").lower()
    if not ext:
        raise OutputPathError(path, f"has no file extension; name the format ({', '.join('.' + f for f in FIGURE_FORMATS[:3])}, ...)")
    if ext not in FIGURE_FORMATS:
        raise OutputPathError(path, f"unknown figure format .{ext} (known: {', '.join('.' + f for f in FIGURE_FORMATS)})")
    return check_output_path(path)


_TMPFILE = [hasattr(os, "O_TMPFILE")]  # switched off after the first failure to link one


def _open_temp(folder: Path, name: str):
    """(fd, temp path or None): an unnamed O_TMPFILE inode where the file system has them (a
    kill leaves nothing behind), else a hidden exclusive-created file.  Mode 0666 minus umask."""
    if _TMPFILE[0]:
        try:
            return os.open(folder, os.O_TMPFILE | os.O_WRONLY | os.O_CLOEXEC, 0o666), None
        except OSError:
            pass
    _remove_stale_temps(folder, name)
    for _ in range(100):
        tmp = folder / f".{name}.{os.getpid()}-{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), tmp
        except FileExistsError:
            continue
    raise OutputPathError(folder / name, "cannot create a temporary file next to it")  # pragma: no cover


def _remove_stale_temps(folder: Path, name: str) -> None:
    """Remove the hidden temporary files of earlier writes to ``name`` whose process is gone
    (a write killed with SIGKILL cannot clean up after itself; the next write does)."""
    pattern = re.compile(r"^\." + re.escape(name) + r"\.(\d+)-[0-9a-f]{12}\.tmp$")
    try:
        entries = [e for e in os.listdir(folder) if e.startswith("." + name + ".") and e.endswith(".tmp")]
    except OSError:
        return
    for entry in entries:
        m = pattern.match(entry)
        if not m:
            continue
        pid = int(m.group(1))
        try:
            os.kill(pid, 0)
            continue  # still running (or not ours to judge): leave it
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError):
            continue
        try:
            os.unlink(folder / entry)
        except OSError:
            pass


def _link_temp(fd: int, folder: Path, name: str):
    """Give an O_TMPFILE inode a hidden name in ``folder`` (through /proc/self/fd); None if
    this system cannot (then named temporary files are used from now on)."""
    for _ in range(100):
        tmp = folder / f".{name}.{os.getpid()}-{secrets.token_hex(6)}.tmp"
        try:
            os.link(f"/proc/self/fd/{fd}", tmp, follow_symlinks=True)
            return tmp
        except FileExistsError:
            continue
        except OSError:
            _TMPFILE[0] = False
            return None
    raise OutputPathError(folder / name, "cannot name a temporary file next to it")  # pragma: no cover


def _write_via_temp(target: Path, data: bytes, old_mode) -> bool:
    """One attempt; False when an O_TMPFILE could not be linked (the caller retries)."""
    fd, tmp = _open_temp(target.parent, target.name)
    try:
        with os.fdopen(fd, "wb", closefd=False) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if old_mode is not None:
            os.fchmod(fd, old_mode)
        if tmp is None:
            tmp = _link_temp(fd, target.parent, target.name)
            if tmp is None:
                return False
        check_output_path(target)  # the target may have changed kind while we wrote
        os.replace(tmp, target)
        tmp = None
        return True
    finally:
        os.close(fd)
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, following the rules above (symlinks followed;
    only regular files replaced or created; no temporary file left; umask honoured)."""
    target = check_output_path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise OutputPathError(path, "a folder on the way is a file, not a folder") from None
    try:
        old_mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        old_mode = None
    if not _write_via_temp(target, bytes(data), old_mode):
        _write_via_temp(target, bytes(data), old_mode)


def atomic_write_text(path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_figure(fig, path, **savefig_kwargs) -> None:
    """Render a matplotlib figure in memory (format from the extension, checked by
    :func:`check_figure_path`) and write it with :func:`atomic_write_bytes`."""
    check_figure_path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".").lower(), **savefig_kwargs)
    atomic_write_bytes(path, buf.getvalue())


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npz_members(path: Path) -> None:
    """Check an .npz archive before numpy reads it: a zip file whose members are ``.npy``
    arrays with readable headers, no object dtype (pickle), a declared uncompressed size that
    matches the header's shape, and a total within the memory budget (a zip bomb or a header
    claiming 10^10 rows is refused without allocating)."""
    from .budget import check

    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise FileFormatError(path, "not an .npz archive (not a zip file)") from None
    total = 0
    with zf:
        infos = zf.infolist()
        if len(infos) > 100_000:
            raise FileFormatError(path, f"has {len(infos)} members; an .npz of pgm data has far fewer")
        for info in infos:
            if not info.filename.endswith(".npy"):
                raise FileFormatError(path, f"member {info.filename!r} is not a .npy array")
            try:
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    reader = {(1, 0): np.lib.format.read_array_header_1_0,
                              (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if reader is None:
                        raise ValueError(f"unsupported .npy version {version}")
                    shape, _, dtype = reader(f)
                    header_len = f.tell()
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError) as exc:
                raise FileFormatError(path, f"member {info.filename!r} has no readable .npy header ({exc})") from None
            name = info.filename[:-4]
            if dtype.hasobject:
                raise FileFormatError(path, f"{name} holds pickled or object data, which would need pickle (refused)")
            nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if nbytes != info.file_size - header_len:
                raise FileFormatError(path, f"{name}: its header claims shape {shape} of {dtype} ({nbytes} bytes) but the "
                                            f"archive stores {max(info.file_size - header_len, 0)} bytes (truncated or forged)")
            total += info.file_size
    check(total, f"loading {path}", "the archive's arrays are that large when decompressed")


def _load_npz(path) -> dict:
    """All arrays of an .npz file (no pickle, sizes checked first), or FileFormatError."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "file not found")
    if not path.is_file():
        raise FileFormatError(path, "is not a regular file")
    _npz_members(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except ValueError as exc:
        if "pickle" in str(exc):
            raise FileFormatError(path, "holds pickled or object data, which would need pickle (refused)") from None
        raise FileFormatError(path, f"not a readable .npz archive ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError, RuntimeError) as exc:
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
    for k in sorted(arrays):
        m, c = _DEMO.match(k), _CAND.match(k)
        if m or c:
            keys = demo_keys if m else cand_keys
            i = int((m or c).group(1))
            if i in keys:  # demo_0 and demo_000 would both be demonstration 0: refuse, never drop one
                raise FileFormatError(path, f"{keys[i]} and {k} both name number {i}; keep one of them")
            keys[i] = k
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

def _read_limited(path: Path, what: str = "file") -> bytes:
    """The bytes of ``path``, refusing (FileFormatError) past the budget's read limit, so that
    ``/dev/zero`` or a huge file cannot exhaust memory."""
    from .budget import format_size, read_limit

    limit = read_limit()
    try:
        # O_NONBLOCK only for the open: a FIFO without a writer then reads as empty instead of
        # hanging; a pipe with a writer (``<(...)``) and regular files read normally
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise FileFormatError(path, "file not found") from None
    except IsADirectoryError:
        raise FileFormatError(path, "is a directory, not a file") from None
    except PermissionError:
        raise FileFormatError(path, "permission denied") from None
    if len(data) > limit:
        raise FileFormatError(path, f"{what} larger than the read limit of {format_size(limit)} "
                                    f"(the memory budget / 16; raise PGM_MEMORY_BUDGET to read it)")
    return data


def _read_text(path) -> str:
    """UTF-8 text of ``path`` (a leading byte-order mark dropped), size-limited."""
    path = Path(path)
    data = _read_limited(path, "text file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return text[1:] if text.startswith("\ufeff") else text


def _text_lines(path, text: str):
    """(line number, line) pairs split on newlines only (``\\n``, ``\\r\\n``, ``\\r``); a line with a
    control character other than tab -- a vertical tab, form feed, NUL, ... -- is an error
    rather than being split or kept silently."""
    for no, line in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"), 1):
        bad = next((ch for ch in line if (ord(ch) < 32 and ch != "\t") or ch in "\x7f\x85\u2028\u2029"), None)
        if bad is not None:
            raise FileFormatError(path, f"line {no}: control character {bad!r} (only spaces and tabs separate symbols)")
        yield no, line


def load_sequences(path) -> list[tuple[str, ...]]:
    """Read symbol sequences: one per line, terminals separated by white space, ``#``
    comments.  Lines end at newlines only; other control characters (a vertical tab, a form
    feed, NUL, ...) are an error, and a leading UTF-8 byte-order mark is dropped."""
    text = _read_text(path)
    out = []
    for _, line in _text_lines(path, text):
        line = line.split("#", 1)[0]
        symbols = tuple(line.split())
        if symbols:
            out.append(symbols)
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
            if not s or "#" in s or any(ch.isspace() or ord(ch) < 32 or ch in "\x7f\ufeff" for ch in s):
                raise DataError(f"save_sequences: symbol {s!r} of sequence {i} contains white space, a control character or '#'")
        lines.append(" ".join(seq))
        n += 1
    if n == 0:
        raise DataError("save_sequences: no sequences")
    atomic_write_text(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# libraries
# --------------------------------------------------------------------------------------------

def _sibling(path: Path, digest: str) -> Path:
    """The arrays file of library ``path``: ``STEM.<first 12 hex digits of its SHA-256>.npz``, so a
    new save never overwrites the arrays the old JSON names (a kill between the two writes
    leaves the old pair intact)."""
    if path.suffix == ".npz":
        raise DataError(f"{path}: a library is saved as JSON; choose a name ending in .json")
    stem = path.stem if path.suffix else path.name
    return path.with_name(f"{stem}.{digest[:12]}.npz")


def _previous_arrays(path: Path):
    """The arrays file named by the library JSON now at ``path`` (None if none or unreadable)."""
    try:
        name = json.loads(_read_limited(path)).get("arrays")
    except (PgmError, OSError, ValueError, AttributeError, UnicodeDecodeError):
        return None
    return path.with_name(name) if isinstance(name, str) and name and Path(name).name == name else None


def save_library(path, library, categories=None) -> None:
    """Write a :class:`pgm.promp.Library` as JSON (``path``) plus a sibling ``.npz`` of arrays.
    ``categories`` (optional ``{name: [DoF, ...]}``, the primitive categories' DoF sets of §4.3)
    is stored in the JSON and read by :func:`load_library_categories`."""
    from .promp import Library

    if not isinstance(library, Library):
        raise DataError("save_library needs a pgm.promp.Library")
    path = Path(path)
    _sibling(path, "")  # refuses an .npz name before any work
    arrays = {"weights": library.weights.numpy()}
    entries = []
    for k, p in enumerate(library.promps):
        arrays[f"mean_w_{k:03d}"] = p.mean_w.numpy()
        arrays[f"cov_w_{k:03d}"] = p.cov_w.numpy()
        arrays[f"obs_cov_{k:03d}"] = p.obs_cov.numpy()
        entries.append({"basis": p.basis.to_dict(), "n_dof": p.n_dof})
    data = _npz_bytes(arrays)
    digest = hashlib.sha256(data).hexdigest()
    npz_path = _sibling(path, digest)
    meta = {
        "format": LIBRARY_FORMAT,
        "version": LIBRARY_VERSION,
        "n_primitives": len(library),
        "n_dof": library.n_dof,
        "names": list(library.names) if library.names is not None else None,
        "arrays": npz_path.name,
        "arrays_sha256": digest,
        "promps": entries,
    }
    if categories is not None:
        meta["categories"] = _check_categories(path, categories, library.n_dof)
    old = _previous_arrays(path) if path.is_file() else None
    atomic_write_bytes(npz_path, data)  # first the arrays under a new name, then the JSON naming them
    atomic_write_text(path, json.dumps(meta, indent=2) + "\n")
    if old is not None and old != npz_path and re.fullmatch(re.escape(npz_path.name[:-17]) + r"\.[0-9a-f]{12}\.npz", old.name):
        try:
            old.unlink()  # the previous save's arrays, no longer named by any JSON of this library
        except OSError:
            pass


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
    name = meta["arrays"]
    if not isinstance(name, str) or name in ("", ".", "..") or Path(name).name != name:
        raise FileFormatError(path, "\"arrays\" must be the file name of the sibling .npz (no folders)")
    npz_path = path.parent / name
    if not npz_path.is_file():
        raise FileFormatError(path, f"its arrays file {npz_path.name} is missing")
    digest = meta.get("arrays_sha256")
    if digest is not None and hashlib.sha256(_read_limited(npz_path, ".npz file")).hexdigest() != digest:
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
    names = meta.get("names")
    if names is not None and (not isinstance(names, list) or not all(isinstance(n, str) for n in names)):
        raise FileFormatError(path, f"\"names\" must be a list of strings or null, got {json.dumps(names)[:60]}")
    try:
        return Library(tuple(promps), get("weights"), names)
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
    for _ in _text_lines(path, text):  # no vertical tabs, form feeds, NULs ... splitting lines
        pass
    try:
        return Grammar.from_text(text, source=str(path))
    except GrammarError:
        raise
    except DataError as exc:  # pragma: no cover - defensive
        raise FileFormatError(path, str(exc)) from None


# --------------------------------------------------------------------------------------------
# pipeline files: library categories, JSON documents (policies)
# --------------------------------------------------------------------------------------------

def _check_categories(path, categories, n_dof: int) -> dict:
    if not isinstance(categories, dict) or not categories:
        raise FileFormatError(path, "categories must be a non-empty object {name: [DoF, ...]}")
    out = {}
    for name, dofs in categories.items():
        if not isinstance(name, str) or not isinstance(dofs, (list, tuple)) or not dofs:
            raise FileFormatError(path, f"category {name!r} needs a non-empty list of DoF indices")
        for d in dofs:
            if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d < n_dof:
                raise FileFormatError(path, f"category {name!r}: DoF {d!r} is not an index below {n_dof}")
        out[name] = [int(d) for d in dofs]
    return out


def load_library_categories(path):
    """The ``categories`` stored with a library by :func:`save_library` (``{name: [DoF, ...]}``),
    or ``None`` when it was saved without them."""
    path = Path(path)
    meta = load_json(path, "library")
    if not isinstance(meta, dict) or meta.get("categories") is None:
        return None
    return _check_categories(path, meta["categories"], int(meta.get("n_dof") or 0))


def save_json(path, obj) -> None:
    """Write a JSON document atomically (strict JSON: NaN and infinity refused)."""
    try:
        text = json.dumps(obj, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DataError(f"cannot write {path} as JSON: {exc}") from None
    atomic_write_text(path, text + "\n")


def load_json(path, what: str = "JSON"):
    """Read a JSON document; a missing file or bad JSON is a FileFormatError naming it."""
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"bad {what} file: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None


POLICY_FORMAT = "pgm-policy"
POLICY_VERSION = 1
POLICY_TASKS = ("tictactoe", "cleaning")


def save_policy(path, result) -> None:
    """Write the policy of a ``pgm learn`` result (tic-tac-toe: ``policy`` board → 9 field
    probabilities and ``evaluation``; cleaning: ``plans``, ``collision_map``, ``evaluation``)."""
    task = result.get("task")
    if task not in POLICY_TASKS:
        raise DataError(f"a policy file is written for {' and '.join(POLICY_TASKS)}, not {task!r}")
    doc = {"format": POLICY_FORMAT, "version": POLICY_VERSION, "task": task, "method": result.get("method"),
           "seed": result.get("seed"), "evaluation": result.get("evaluation")}
    keys = ("policy",) if task == "tictactoe" else ("plans", "collision_map")
    doc.update({k: result[k] for k in keys})
    save_json(path, doc)


def _check_ttt_policy(path, pol) -> None:
    if not isinstance(pol, dict) or "." * 9 not in pol:
        raise FileFormatError(path, "the tic-tac-toe policy needs a row for the empty board")
    for board, row in pol.items():
        ok = isinstance(board, str) and len(board) == 9 and not set(board) - set("xo.")
        ok = ok and isinstance(row, list) and len(row) == 9
        ok = ok and all(isinstance(p, (int, float)) and not isinstance(p, bool) and p >= 0 for p in row)
        if not ok or abs(sum(row) - 1.0) > 1e-6:
            raise FileFormatError(path, f"row {board!r} is not 9 probabilities summing to 1 on a board")
        if any(p > 0 and s != "." for p, s in zip(row, board)):
            raise FileFormatError(path, f"row {board!r} plays an occupied field")


def load_policy(path, task: str) -> dict:
    """Read a policy file for ``task``; a policy of another task, or a malformed one, is a
    FileFormatError naming the problem."""
    doc = load_json(path, "policy")
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        raise FileFormatError(path, f"not a pgm policy file (missing \"format\": \"{POLICY_FORMAT}\")")
    if doc.get("task") != task:
        raise FileFormatError(path, f"a policy for task {doc.get('task')!r}, not for {task!r}")
    if task == "tictactoe":
        _check_ttt_policy(path, doc.get("policy"))
    else:
        plans = doc.get("plans")
        if not isinstance(plans, list) or not all(isinstance(p, dict) and isinstance(p.get("board"), str)
                                                  and isinstance(p.get("steps"), list) for p in plans):
            raise FileFormatError(path, "the cleaning policy needs a list of plans with board and steps")
    return doc
