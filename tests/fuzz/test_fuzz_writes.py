"""The atomic writer's rules (pgm.io, docs/reliability.md) as properties, and interrupted /
killed writes on every output path: the existing file is either the old one or the new one,
never truncated, and no temporary file stays behind."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgm.errors import OutputPathError, PgmError
from pgm.io import atomic_write_bytes, check_figure_path, check_output_path

from fuzzing import LOADER, snapshot

KINDS = ("missing", "file", "symlink", "dangling", "dir", "fifo", "file-in-path")


def _make(folder: Path, kind: str) -> Path:
    target = folder / "t.out"
    if kind == "file":
        target.write_bytes(b"old contents")
        os.chmod(target, 0o640)
    elif kind == "symlink":
        (folder / "real.out").write_bytes(b"old contents")
        target.symlink_to("real.out")
    elif kind == "dangling":
        target.symlink_to("sub/new.out")
        (folder / "sub").mkdir()
    elif kind == "dir":
        target.mkdir()
    elif kind == "fifo":
        os.mkfifo(target)
    elif kind == "file-in-path":
        target.write_bytes(b"old contents")
        return target / "x.out"
    return target


@LOADER
@given(st.sampled_from(KINDS), st.binary(max_size=2000), st.sampled_from([0o022, 0o002, 0o077, 0o027]))
def test_writer_rules(kind, data, umask):
    folder = Path(tempfile.mkdtemp(prefix="pgm-w-"))
    target = _make(folder, kind)
    before = snapshot(folder)
    old_umask = os.umask(umask)
    try:
        atomic_write_bytes(target, data)
    except OutputPathError as exc:
        assert kind in ("dir", "fifo", "file-in-path") and str(target) in str(exc)
        assert snapshot(folder) == before  # nothing written, nothing left
        if kind == "fifo":
            assert stat.S_ISFIFO(os.lstat(target).st_mode)
        return
    finally:
        os.umask(old_umask)
    assert kind not in ("dir", "fifo", "file-in-path")
    real = Path(os.path.realpath(target))
    assert real.read_bytes() == data
    if kind in ("symlink", "dangling"):
        assert target.is_symlink()  # written through, never replaced
    mode = stat.S_IMODE(os.stat(real).st_mode)
    if kind in ("missing", "dangling"):
        assert mode == 0o666 & ~umask  # the umask, not 0600
    if kind == "file":
        assert mode == 0o640  # a replaced file keeps its mode
    assert not [p for p in folder.rglob(".*.tmp")]  # no temporary file left


@pytest.mark.parametrize("path", ["/dev/null", "/dev/full", "/dev/zero"])
def test_device_nodes_are_refused_unwritten(path):
    st_before = os.stat(path)
    with pytest.raises(OutputPathError, match="device"):
        check_output_path(path)
    with pytest.raises(OutputPathError, match="device"):
        atomic_write_bytes(path, b"x")
    assert os.stat(path).st_ino == st_before.st_ino and stat.S_ISCHR(os.stat(path).st_mode)


@given(st.text(alphabet="abc.xyzpngsvPDF", min_size=1, max_size=10))
@LOADER
def test_figure_names_need_a_known_extension(name):
    folder = Path(tempfile.mkdtemp(prefix="pgm-f-"))
    ext = Path(name).suffix.lstrip(".").lower()
    try:
        check_figure_path(folder / name)
    except OutputPathError:
        assert ext not in ("png", "pdf", "svg") or name.startswith(".") and name.count(".") == 1
        return
    assert ext in ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff")


# ------------------------------------------------------------------------ every output path
def _demos():
    return [torch.arange(10.0, dtype=torch.float64).reshape(5, 2) + k for k in range(2)]


def _library():
    from pgm.promp import Library, ProMP

    g = torch.Generator().manual_seed(0)
    return Library((ProMP.fit([torch.randn(8, 2, dtype=torch.float64, generator=g).cumsum(0) for _ in range(3)], 4),),
                   names=("a",))


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.subplots().plot([0, 1], [1, 0])
    return fig


def _writers():
    from pgm import io as pio
    from pgm.plots import save_figure
    from pgm.report import replace_section
    from pgm.sim import collision
    from pgm.sim.render import save_png

    from pgm.grammar import Grammar

    return {
        "save_demos": lambda p: pio.save_demos(p, _demos()),
        "save_sequences": lambda p: pio.save_sequences(p, [("a", "b")]),
        "save_grammar": lambda p: pio.save_grammar(p, Grammar.from_text("S -> a [1.0]")),
        "save_library": lambda p: pio.save_library(p, _library()),
        "save_json": lambda p: pio.save_json(p, {"a": 1}),
        "plots.save_figure": lambda p: save_figure(_figure(), p),
        "atomic_write_figure": lambda p: pio.atomic_write_figure(_figure(), p),
        "render.save_png": lambda p: save_png(np.zeros((16, 16, 3), dtype=np.uint8), p),
        "report.replace_section": lambda p: replace_section(p, "demo", "new body"),
        "collision cache": lambda p: collision._save_cache(p, {"x": 1}, {"y": 2}),
    }


WRITERS = sorted(_writers())


class Crash(BaseException):
    """Stands for a kill or power loss at the moment the data reach the disk."""


@pytest.mark.parametrize("name", WRITERS)
def test_interrupted_write_keeps_the_old_file(name, tmp_path, monkeypatch):
    writer = _writers()[name]
    target = tmp_path / ("out.json" if name in ("save_library", "save_json", "collision cache") else
                         "out.png" if "fig" in name or "png" in name else "out.md" if "report" in name else "out.npz"
                         if name == "save_demos" else "out.txt")
    if name == "report.replace_section":
        target.write_text("# page\n\n<!-- demo:begin -->\nold\n<!-- demo:end -->\n")
    else:
        writer(target)  # a first, complete write
    before = snapshot(tmp_path)

    def crash(fd):
        raise Crash()

    monkeypatch.setattr(os, "fsync", crash)
    try:
        writer(target)
    except Crash:
        pass
    else:  # a writer that swallows errors (the cache) must still leave the old file
        assert name == "collision cache"
    monkeypatch.undo()
    assert snapshot(tmp_path) == before  # old file byte for byte, no temp file, no partial sibling


_CHILD = r"""
import os, sys, time
from pgm import io as pio
real = os.fsync
def slow(fd):
    print("writing", flush=True)
    time.sleep(60)
os.fsync = slow
kind, target = sys.argv[1], sys.argv[2]
if kind == "bytes":
    pio.atomic_write_bytes(target, b"new" * 1_000_000)
else:
    import torch
    from pgm.promp import Library, ProMP
    g = torch.Generator().manual_seed(1)
    lib = Library((ProMP.fit([torch.randn(8, 2, dtype=torch.float64, generator=g).cumsum(0) for _ in range(3)], 4),), names=("b",))
    pio.save_library(target, lib)
"""


def _kill_during(kind: str, target: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    child = subprocess.Popen([sys.executable, "-c", _CHILD, kind, str(target)], stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, env=env)
    try:
        line = child.stdout.readline()
        assert line.strip() == b"writing"
        time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(timeout=60)
        child.stdout.close()


@pytest.mark.slow
def test_sigkill_during_writes_keeps_old_files(tmp_path):
    from pgm.io import load_library, save_library

    target = tmp_path / "data.bin"
    target.write_bytes(b"old")
    lib_path = tmp_path / "lib.json"
    save_library(lib_path, _library())
    old_lib = load_library(lib_path)
    _kill_during("bytes", target)
    assert target.read_bytes() == b"old"
    # the arrays of the killed library save are under a new name: the old pair still loads
    _kill_during("library", lib_path)
    back = load_library(lib_path)
    assert back.names == old_lib.names and torch.equal(back.weights, old_lib.weights)
    # a killed writer's hidden temp file is removed by the next write to the same path
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert not list(tmp_path.glob(".data.bin.*.tmp"))
