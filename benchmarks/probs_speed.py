"""Full ProbS on the letters task, before and after a change, measured in one run.

The baseline is the library as it was at a git revision (``--baseline REV``, default the commit
before the race of the starts; ``c13ed62~1`` is the one before the E-step / EM-GMM speed-ups): its files are extracted into a temporary folder laid out
as the installed package (``pgm``, ``pgm.models``, ``pgm.inference``, ``pgm.sim``) and run in a
child process with that folder first on the path; the current working tree runs in a second
child process.  Both children fit the same task with the same defaults (``init="auto"``: all
starts, merge moves), pinned to the same ``--threads`` torch threads, and report wall time, CPU
time, K, E-steps, boundary F1, ARI and the objective; ``same_segmentation`` says whether the two
returned the same segmentations, so a speed-up that changed the answer shows.

    python benchmarks/probs_speed.py --json [--quick] [--every N] [--baseline REV] [--current REV] [--threads 2]

(``--current REV``: time that revision instead of the working tree, e.g. where other
uncommitted changes in the tree would mix into the comparison.)

(``--quick``: every 3rd word, 9 words; ``--every N``: every N-th of the 27 words.)

Run it on a quiet machine: the wall times of the two children compare only when nothing else
competes for the cores (the CPU times are reported too, and ``uptime``'s load beside them).
"""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import ROOT, case, emit, parse_args

BASELINE = "b55d054"  # before the race of the starts (inference/probs_race.py) and the bmm scatter

CHILD = r"""
import json, sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
from pgm.inference.probs import ProbS
from pgm.metrics import ground_truth_scores
from pgm.segments import SegmentGraph
from pgm.sim.letters import WORDS
from pgm.sim.tasks import load_task
words = WORDS[::int(sys.argv[2])]
task = load_task("letters", seed=0, words=words)
graphs = [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(task.demos, task.candidates)]
t0, c0 = time.perf_counter(), time.process_time()
res = ProbS("probs", translation_invariant=True).fit(task.demos, graphs)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
sc = ground_truth_scores(res, task)
print(json.dumps({"wall": wall, "cpu": cpu, "n_primitives": res.n_primitives,
                  "iterations": sum(a["n_iter"] for a in res.alternatives) or res.n_iter,
                  "boundary_f1": sc["boundary_f1"], "ari": sc["ari"], "objective": res.objective,
                  "segmentations": res.segmentations, "import": __import__("pgm").__file__}))
"""


def _extract(rev: str, dest: Path) -> None:
    """The package at ``rev`` laid out as installed: dest/pgm/{..., models, inference, sim}."""
    layout = {"pgm": "pgm", "models": "pgm/models", "inference": "pgm/inference", "sim": "pgm/sim"}
    for src, dst in layout.items():
        target = dest / dst
        target.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, src], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(target), "--strip-components=1"], input=archive, check=True)


def _run(path_first: str | None, threads: int, size: str) -> dict:
    env = dict(os.environ)
    if path_first:
        env["PYTHONPATH"] = path_first + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", CHILD, str(threads), size], env=env, check=True,
                         capture_output=True, text=True, cwd=tempfile.gettempdir()).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    argv = sys.argv[1:]
    opts = {"--baseline": BASELINE, "--threads": "2", "--every": None, "--current": None}
    for flag in opts:
        if flag in argv:
            i = argv.index(flag)
            opts[flag] = argv[i + 1]
            del argv[i:i + 2]
    rev, threads = opts["--baseline"], int(opts["--threads"])
    sys.argv[1:] = argv
    args = parse_args(__doc__.splitlines()[0])
    every = int(opts["--every"] or (3 if args.quick else 1))  # every n-th of the 27 words
    with tempfile.TemporaryDirectory() as tmp:
        _extract(rev, Path(tmp))
        before = _run(tmp, threads, str(every))
    assert before["import"].startswith(tmp), before["import"]  # the baseline really ran the old code
    current = opts["--current"]
    with tempfile.TemporaryDirectory() as tmp:
        if current:
            _extract(current, Path(tmp))
        after = _run(tmp if current else None, threads, str(every))
        assert not current or after["import"].startswith(tmp), after["import"]
    load = os.getloadavg()[0]
    same = before.pop("segmentations") == after.pop("segmentations")
    words = len(range(0, 27, every))
    cases = [case(f"letters ({words} words), full ProbS (init=auto), wall s", f"baseline {rev}", before["wall"],
                  current or "current", after["wall"], threads=threads, load_1min=round(load, 2), same_segmentation=same,
                  before={k: v for k, v in before.items() if k != "import"},
                  after={k: v for k, v in after.items() if k != "import"}),
             case(f"letters ({words} words), full ProbS (init=auto), CPU s", f"baseline {rev}", before["cpu"],
                  current or "current", after["cpu"], threads=threads)]
    emit("probs_speed", "seconds", cases, args)


if __name__ == "__main__":
    main()
