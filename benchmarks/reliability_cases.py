"""Re-run the hostile inputs of the reliability fuzz (issue 16) and write their results to
docs/reliability-cases.md.

    .venv/bin/python benchmarks/reliability_cases.py [--out docs/reliability-cases.md] [--skip-slow]

Each case runs ``pgm`` in this process (``pgm.cli.main``) or, where a hang or stdout pollution
is the question, in a subprocess; the table lists the case, what it gave before (from the
issue), the exit code and first line now, and the wall time.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import stat
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PGM = [sys.executable, "-m", "pgm"]


def run_cli(argv):
    from pgm.cli import main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except BaseException as exc:  # a traceback is a finding: record it
            rc = f"{type(exc).__name__}"
            err.write(f"TRACEBACK {type(exc).__name__}: {exc}\n")
    return rc, out.getvalue(), err.getvalue(), time.perf_counter() - t0


def summary(rc, out, err) -> str:
    if rc == 0:
        try:
            obj = json.loads(out.strip().splitlines()[-1])
            keys = ", ".join(list(obj)[:4])
            return f"exit 0, JSON {{{keys}, ...}}"
        except (ValueError, IndexError):
            return f"exit 0: {out.strip()[:100]}"
    line = next((ln for ln in err.splitlines() if ln.strip()), "")
    return f"exit {rc}: {line[:160]}"


def forged_npz(shape) -> bytes:
    header = repr({"descr": "<f8", "fortran_order": False, "shape": tuple(shape)}).encode("latin1")
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("demo_000.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + bytes(16))
    return buf.getvalue()


def zip_bomb(path: Path, gib: int = 4) -> None:
    header = repr({"descr": "<f8", "fortran_order": False, "shape": (gib << 27, 1)}).encode("latin1")
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        with zf.open("demo_000.npy", "w", force_zip64=True) as f:
            f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header)
            zeros = bytes(1 << 24)
            for _ in range(gib << 6):
                f.write(zeros)


def main_cases(w: Path, skip_slow: bool):
    """(item, case, before, thunk) rows; a thunk returns a result string."""
    from pgm.io import save_demos, save_library, save_sequences
    from pgm.promp import Library, ProMP

    g = w / "g.txt"
    g.write_text("S -> a S [0.4] | b [0.6]\n")
    seqs = w / "seqs.txt"
    save_sequences(seqs, [("a", "b"), ("a", "a", "b")])
    rng = np.random.default_rng(0)
    x = [np.cumsum(rng.normal(size=(30, 2)), 0) for _ in range(2)]
    lib = Library((ProMP.fit([x[0]], 4), ProMP.fit([x[1]], 4)), names=("a", "b"))
    save_library(w / "lib.json", lib)
    long_seq = w / "long.txt"
    long_seq.write_text(" ".join(rng.choice(list("abc"), 2000)) + "\n")
    save_demos(w / "cands5000.npz", [np.cumsum(rng.normal(size=(20010, 2)), 0)], [np.arange(4, 20004, 4)])
    (w / "forged.npz").write_bytes(forged_npz((10 ** 10, 2)))

    def cli(*argv):
        return lambda: summary(*run_cli(argv)[:3])

    def fifo_render():
        f = w / "f.png"
        os.mkfifo(f)
        res = summary(*run_cli(["sim", "render", "--task", "tictactoe", "--out", f, "--json"])[:3])
        return res + ("; still a FIFO" if stat.S_ISFIFO(os.lstat(f).st_mode) else "; FIFO REPLACED")

    def symlink_render():
        (w / "real.png").write_bytes(b"old")
        (w / "link.png").symlink_to("real.png")
        res = summary(*run_cli(["sim", "render", "--task", "tictactoe", "--width", "32", "--height", "32",
                                "--out", w / "link.png", "--json"])[:3])
        ok = (w / "link.png").is_symlink() and (w / "real.png").read_bytes()[:4] == b"\x89PNG"
        return res + ("; link kept, PNG written through it" if ok else "; LINK REPLACED")

    def dev_full():
        ino = os.stat("/dev/full").st_ino
        res = summary(*run_cli(["sim", "render", "--task", "tictactoe", "--out", "/dev/full", "--json"])[:3])
        return res + ("; device untouched" if os.stat("/dev/full").st_ino == ino else "; DEVICE REPLACED")

    def render_leftovers():
        d = w / "r"
        d.mkdir()
        res = summary(*run_cli(["sim", "render", "--task", "tictactoe", "--width", "32", "--height", "32",
                                "--out", d / "x.png", "--json"])[:3])
        mode = oct(stat.S_IMODE(os.stat(d / "x.png").st_mode))
        return f"{res}; files: {sorted(p.name for p in d.iterdir())}; mode {mode} (umask {oct(os.umask(0o022))})"

    def out_dir():
        (w / "adir.png").mkdir()
        res = summary(*run_cli(["sim", "render", "--task", "tictactoe", "--out", w / "adir.png", "--json"])[:3])
        return res + f"; left: {sorted(p.name for p in w.glob('adir.png*'))}"

    def width_stdout():
        p = subprocess.run(PGM + ["sim", "render", "--task", "tictactoe", "--width", "100000", "--out", str(w / "wide.png"),
                                  "--json"], capture_output=True, text=True, timeout=300, cwd=w)
        return f"exit {p.returncode}: {p.stderr.strip().splitlines()[-1][:120]}; stdout {len(p.stdout)} bytes"

    def render_stdout():
        p = subprocess.run(PGM + ["sim", "render", "--task", "tictactoe", "--width", "32", "--height", "32",
                                  "--out", str(w / "s.png"), "--json"], capture_output=True, text=True, timeout=300, cwd=w)
        lines = p.stdout.strip().splitlines()
        return f"exit {p.returncode}; stdout {len(lines)} line(s), JSON: {bool(lines) and lines[0].startswith('{')}"

    def bomb():
        zip_bomb(w / "bomb.npz")
        return f"{(w / 'bomb.npz').stat().st_size / 1e6:.1f} MB file: " + summary(
            *run_cli(["segment", "--data", w / "bomb.npz", "--json"])[:3])

    def demo_collision():
        np.savez(w / "dup.npz", demo_000=x[0], demo_0=x[1])
        return summary(*run_cli(["segment", "--data", w / "dup.npz", "--json"])[:3])

    def names_ab():
        meta = json.loads((w / "lib.json").read_text())
        meta["names"] = "ab"
        (w / "libab.json").write_text(json.dumps(meta))
        from pgm.io import load_library

        try:
            return f"loaded, names {load_library(w / 'libab.json').names}"
        except Exception as exc:
            return f"{type(exc).__name__}: {exc}"

    def vtab():
        (w / "vt.txt").write_text("a b\vc d\n")
        return summary(*run_cli(["induce", "--data", w / "vt.txt", "--steps", "1", "--json"])[:3])

    def bom():
        (w / "bom.txt").write_bytes("\ufeffS -> a [1.0]\n".encode())
        rc, out, err, _ = run_cli(["parse", w / "bom.txt", "a", "--json"])
        return summary(rc, out, err) + (f"; tree {json.loads(out)['viterbi']['tree']}" if rc == 0 else "")

    def cache(content):
        def thunk():
            from pgm.sim import collision

            os.environ["PGM_CACHE_DIR"] = str(w / "cache")
            fresh = collision.collision_data(method="capsules", n_steps=4)
            entry = next((w / "cache").glob("collision-*.json"))
            data = json.loads(entry.read_text())
            text = {"[1,2,3]": "[1,2,3]", "null": "null",
                    "zero map": json.dumps(dict(data, collision_map=[[False] * 9] * 9, n_collisions=0)),
                    "1x2 map": json.dumps(dict(data, collision_map=[[True, False]]))}[content]
            entry.write_text(text)
            again = collision.collision_data(method="capsules", n_steps=4)
            same = again["collision_map"] == fresh["collision_map"]
            return f"cached={again['cached']}, map {'equals' if same else 'DIFFERS FROM'} the computed one ({again['n_collisions']} collisions)"
        return thunk

    def validation(expr):
        def thunk():
            import torch  # noqa: F401

            from pgm.grammar import Grammar  # noqa: F401
            from pgm.inference.probs import ProbS  # noqa: F401
            from pgm.models.segmentation import SegmentedTrajectory, sample_segmentations  # noqa: F401
            from pgm.segments import SegmentGraph  # noqa: F401

            demo = [torch.tensor(xx, dtype=torch.float64) for xx in x]
            p = ProMP.fit(demo, 4)  # noqa: F841
            G = SegmentGraph(10, [3, 6])  # noqa: F841
            try:
                r = eval(expr)
                return f"returns {r!r}"[:120]
            except Exception as exc:
                return f"{type(exc).__name__}: {exc}"[:160]
        return thunk

    def deep_parse():
        (w / "left.txt").write_text("S -> S a [0.5] | a [0.5]\n")
        rc, out, err, _ = run_cli(["parse", w / "left.txt"] + ["a"] * 450 + ["--json"])
        return summary(rc, out, err)

    def unit_chain():
        n = 10000
        rules = "\n".join(f"N{i} -> N{i + 1} [1.0]" for i in range(n)) + f"\nN{n} -> a [1.0]\n"
        (w / "chain.txt").write_text(rules)
        return summary(*run_cli(["parse", w / "chain.txt", "a", "--json"])[:3])

    def noisy_demos():
        rng2 = np.random.default_rng(1)
        save_demos(w / "noisy.npz", [np.cumsum(rng2.normal(size=(200, 2)), 0) + rng2.normal(size=(200, 2)) for _ in range(3)])
        t0 = time.perf_counter()
        p = subprocess.Popen(PGM + ["segment", "--data", str(w / "noisy.npz"), "--json"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=w, env=dict(os.environ, PGM_PROGRESS_INTERVAL="10"))
        try:
            out, err = p.communicate(timeout=150)
            how = f"finished in {time.perf_counter() - t0:.0f} s, exit {p.returncode}"
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
            how = "still running after 150 s (killed)"
        lines = [ln for ln in err.splitlines() if ln.strip()]
        return f"{how}; {len(lines)} progress line(s) on stderr" + (f", last: {lines[-1][:80]}" if lines else "")

    rows = [
        (1, "`mkfifo f.png; pgm sim render --out f.png`", "FIFO replaced by a regular file", fifo_render),
        (1, "`--out link.png` (a symlink)", "symlink replaced", symlink_render),
        (1, "`pgm sim render --out /dev/full`", "device node replaced", dev_full),
        (2, "`pgm sim render --out r/x.png`: leftovers and mode", "`X.tmp.png` left, mode 0600", render_leftovers),
        (2, "`--out adir.png` (a directory)", "`adir.png.tmp.png` left", out_dir),
        (3, "`pgm sample G -n 1000000000`", "36 GB request", cli("sample", g, "-n", "1000000000", "--json")),
        (3, "`pgm learn --task anbn --samples 1000000000`", "40 GB", cli("learn", "--task", "anbn", "--samples", "1000000000", "--json")),
        (3, "`pgm sim collision-map --steps 1000000`", "OOM-killed at 23.7 GB",
         cli("sim", "collision-map", "--steps", "1000000", "--no-cache", "--json")),
        (3, "`pgm induce` on one 2,000-symbol sequence", "17.7 GB", cli("induce", "--data", long_seq, "--json")),
        (3, "`pgm segment` with 5,000 candidates in one demo", "32 GB", cli("segment", "--data", w / "cands5000.npz", "--json")),
        (3, "`--categories arm=0-1000000000`", "memory exhausted",
         cli("induce", "--data", seqs, "--library", w / "lib.json", "--categories", "arm=0-1000000000", "--json")),
        (3, "`pgm parse /dev/zero a`", "unbounded read", cli("parse", "/dev/zero", "a", "--json")),
        (3, "314-byte `.npz` claiming shape (1e10, 2)", "149 GiB", cli("segment", "--data", w / "forged.npz", "--json")),
        (3, "zip bomb (4 GiB of zeros)", "4 GB", bomb),
        (4, "`pgm parse` 450-word left-recursive sentence", "RecursionError", deep_parse),
        (4, "10,000-rule unit chain", "RecursionError", unit_chain),
        (5, "`demo_000` and `demo_0` in one `.npz`", "one demonstration silently dropped", demo_collision),
        (5, "`\"names\": \"ab\"` in a library file", "became ('a', 'b')", names_ab),
        (5, "vertical tab inside a sequence line", "line split in two", vtab),
        (5, "UTF-8 BOM before a grammar", "BOM joined the start symbol", bom),
    ]
    rows += [(6, f"collision cache holds {c}", b, cache(c)) for c, b in
             (("[1,2,3]", "AttributeError on every run"), ("null", "AttributeError on every run"),
              ("zero map", "served: n_collisions 0"), ("1x2 map", "IndexError in learn --task cleaning"))]
    for cmd in (["induce", "--data", seqs, "--steps", "1"], ["sample", g, "--method", "pyro"],
                ["segment", "--data", w / "cands5000.npz"], ["learn", "--task", "anbn"],
                ["sim", "demos", "--task", "tictactoe", "--out", w / "d.npz"]):
        for seed in ("-1", str(2 ** 32)):
            rows.append((7, f"`pgm {cmd[0]}{' ' + cmd[1] if cmd[0] == 'sim' else ''} --seed {seed}`",
                         "traceback (learn/segment accepted -1)", cli(*cmd, "--seed", seed, "--json")))
    rows += [
        (8, "`pgm induce --t0 nan`", "accepted", cli("induce", "--data", seqs, "--t0", "nan", "--json")),
        (8, "`ProMP.step_log_prob(x, z=1.5)`", "accepted", validation("p.step_log_prob(torch.zeros(1, 2, dtype=torch.float64), torch.tensor([1.5]))")),
        (8, "`ProMP.log_prob` of a trajectory at 1e160", "NaN", validation("p.log_prob(torch.full((30, 2), 1e160, dtype=torch.float64))")),
        (8, "`ProMP.fit(obs_noise=<not PD>)`", "accepted", validation("ProMP.fit(demo, 4, obs_noise=torch.tensor([[1.0, 2.0], [2.0, 1.0]]))")),
        (8, "complex trajectory", "cast to real", validation("p.log_prob(demo[0].to(torch.complex128))")),
        (8, "`ProbS(max_iter=0)`", "NaN, empty segmentations", validation("ProbS(max_iter=0)")),
        (8, "`ProMP.sample(n=-1)`", "raw RuntimeError", validation("p.sample(-1, 10)")),
        (8, "`sample_segmentations(n=-1)`", "raw RuntimeError", validation("sample_segmentations(G, torch.zeros(G.n_segments, dtype=torch.float64), -1)")),
        (8, "`SegmentedTrajectory(G, [1, 2])`", "AttributeError", validation("SegmentedTrajectory(G, [1, 2])")),
        (8, "`Grammar([(\"S\", \"a\", \"0.5x\")])`", "raw ValueError", validation("Grammar([('S', 'a', '0.5x')])")),
        (8, "`SegmentGraph(2.5)`", "became 2", validation("SegmentGraph(2.5)")),
        (8, "`kbest(-1)`", "returned []", cli("parse", g, "a", "b", "--kbest", "-1", "--json")),
        (8, "`--plot p.xyz`", "matplotlib traceback", cli("parse", g, "b", "--plot", w / "p.xyz", "--json")),
        (8, "`--plot noext`", "silently wrote noext.png", cli("parse", g, "b", "--plot", w / "noext", "--json")),
        (8, "`pgm sim render --width 100000`", "segfault, C++ error on stdout", width_stdout),
        (8, "`pgm sim render` stdout", "C++ messages on stdout", render_stdout),
        (8, "`pgm demo --only nosuchstage`", "exit 0, nothing done", cli("demo", "--only", "nosuchstage", "--out", w / "rep", "--json")),
        (8, "`pgm sample --help --json`", "help text on stdout", cli("sample", "--help", "--json")),
        (8, "`S -> a [0.5] | X [0.5]`, `X -> X b [1.0]`: `pgm parse G a`", "refused",
         lambda: (w / "np.txt").write_text("S -> a [0.5] | X [0.5]\nX -> X b [1.0]\n") and summary(
             *run_cli(["parse", w / "np.txt", "a", "--json"])[:3])),
    ]
    if not skip_slow:
        rows.append((9, "default heuristic, three noisy 200-sample demos, `--json`", "> 2 min, nothing on stderr", noisy_demos))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "reliability-cases.md"))
    ap.add_argument("--skip-slow", action="store_true", help="skip the 150-second progress case (item 9)")
    args = ap.parse_args(argv)
    from pgm.io import atomic_write_text

    with tempfile.TemporaryDirectory(prefix="pgm-cases-") as tmp:
        w = Path(tmp)
        old_cwd = os.getcwd()
        os.chdir(w)
        try:
            results = []
            for item, case, before, thunk in main_cases(w, args.skip_slow):
                t0 = time.perf_counter()
                now = thunk()
                results.append((item, case, before, now, time.perf_counter() - t0))
                print(f"[{item}] {case}: {now}", file=sys.stderr)
        finally:
            os.chdir(old_cwd)
    load = os.getloadavg()[0]
    lines = ["# Reliability cases: the issue-16 fuzz findings, re-run", "",
             "Generated by `benchmarks/reliability_cases.py` (do not edit by hand); see "
             "[reliability.md](reliability.md).  Memory budget: the default "
             "(2 GiB); exit 2 is the CLI's one-line error.  "
             f"Machine load average while generating: {load:.1f} (times are wall seconds, only a rough guide).", "",
             "| item | case | before | now | s |", "|---|---|---|---|---|"]
    for item, case, before, now, secs in results:
        now = now.replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {item} | {case} | {before} | {now} | {secs:.1f} |")
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
