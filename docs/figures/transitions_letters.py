"""Sequencing by a transition table (thesis §3.5, Fig. 3.6): the letters library writes a word
that was never demonstrated.  Writes ``docs/img/transitions-letters.png`` and the generated
``letters`` section of ``docs/transitions.md``.

1. Five words over {a, u, y} that contain every pair of letters (``aau uuy yya ayu uaa``), each
   written twice (:func:`pgm.sim.letters.make_task`), segmented by ProbS
   (:func:`pgm.inference.pipeline.learn_library`, primitives named by a majority vote of the
   true letters).
2. A first-order :class:`pgm.models.transitions.TransitionTable` over the ProbS sequences; a
   three-letter word none of the demonstrations wrote is drawn from it.
3. The word as one pen movement (:func:`pgm.models.transitions.continuous_trajectory`): every
   letter's ProMP conditioned to start where the previous letter ended, with the letters' mean
   demonstrated durations.  The page lists the largest step between samples at a letter junction
   against the jump between the unconditioned means there.

Usage::

    python docs/figures/transitions_letters.py [--seed S] [--out-md PATH] [--out-png PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pgm.inference.pipeline import learn_library
from pgm.models.transitions import TransitionTable, continuous_trajectory, mean_durations
from pgm.plots import plot_transition_sequence
from pgm.report import replace_section
from pgm.sim.letters import make_task

ROOT = Path(__file__).resolve().parents[2]
WORDS = ("aau", "uuy", "yya", "ayu", "uaa")


def run(seed: int = 0) -> dict:
    t0 = time.perf_counter()
    task = make_task(seed, words=WORDS, n_repeats=2)
    res = learn_library(task, seed=seed)
    table = TransitionTable.fit(res.sequences, names=res.library.names)
    word = table.sample_unseen(res.sequences, torch.Generator().manual_seed(seed), length=3)
    n = mean_durations(res.segmentation.segmentations, res.library.names)
    x, b = continuous_trajectory(res.library, word, n)
    means = [res.library[a].mean(n[a]) for a in word]
    steps = (x[1:] - x[:-1]).norm(dim=-1)
    junction = max(float(steps[int(i) - 1: int(i) + 1].max()) for i in b)
    jumps = [float((means[k][-1] - means[k + 1][0]).norm()) for k in range(len(word) - 1)]
    return {"task": task, "result": res, "table": table, "word": word, "x": x, "b": b, "means": means,
            "junction_step": junction, "median_step": float(steps.median()), "mean_jumps": jumps,
            "seconds": time.perf_counter() - t0}


def markdown(r: dict) -> str:
    f, t = r["result"].figures, r["table"]
    rows = [("demonstrated words (each written twice)", " ".join(WORDS)),
            ("learned primitives K (true 3)", f["n_primitives"]),
            ("boundary F1 against the true letter junctions", round(f["boundary_f1"], 3)),
            ("ProbS sequences equal the true words up to names", f["sequences_equal_truth"]),
            ("word drawn from the table (never demonstrated)", " ".join(r["word"])),
            ("its probability under the table", f"{2.718281828 ** t.log_prob(r['word']):.4f}"),
            ("largest step between samples at a letter junction (cm)", round(r["junction_step"], 4)),
            ("median step between samples (cm)", round(r["median_step"], 4)),
            ("jumps between the unconditioned means at the junctions (cm)", " / ".join(f"{j:.3f}" for j in r["mean_jumps"])),
            ("run time (s)", round(r["seconds"], 1))]
    return "\n".join(["| figure | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
                     + ["", "![a word never demonstrated](img/transitions-letters.png)"])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-md", default=str(ROOT / "docs" / "transitions.md"))
    ap.add_argument("--out-png", default=str(ROOT / "docs" / "img" / "transitions-letters.png"))
    a = ap.parse_args(argv)
    r = run(a.seed)
    plot_transition_sequence(r["task"].demos, r["x"], r["b"], r["word"], a.out_png, unconditioned=r["means"],
                             title=f"new word '{''.join(r['word'])}': letters conditioned on the previous end")
    replace_section(a.out_md, "letters", markdown(r), title="Sequencing by a transition table")
    print(markdown(r))


if __name__ == "__main__":
    main()
