"""Viterbi parsing: pgm's Earley forest against NLTK's ``ViterbiParser`` (same grammar, same
sentences, same process), plus the inside-outside timings the grammar-induction loop relies on.

    python benchmarks/viterbi.py --json

Cases: GR 5.1 (sampled sentences), GR 4.7 (tic-tac-toe turns) and GR 4.8 (toolbox assembly,
40-terminal sentences).  Every Viterbi probability is checked against NLTK's before timing.
The ``inside_outside`` field reports full fits to convergence (milliseconds, median).
"""

from __future__ import annotations

import math
import statistics
import time

from _common import case, emit, median_time, parse_args

GR51 = """
START -> A (1.00)
A -> a A b (0.25) | c A b (0.25) | a A c (0.25) | a b (0.25)
"""
GR46 = """
START -> DEMO1 (0.33) | DEMO2 (0.20) | DEMO3 (0.27) | DEMO4 (0.20)
DEMO1 -> pick_far close place_right open home (1.00)
DEMO2 -> pick_near close place_right open home (1.00)
DEMO3 -> pick_far close place_left open home (1.00)
DEMO4 -> pick_near close place_left open home (1.00)
"""
GR47 = """
START -> MOVE (1.00)
MOVE -> pick_near TO (0.40) | pick_far TO (0.60)
TO -> LEFT home (0.47) | RIGHT home (0.53)
LEFT -> close place_left open (1.00)
RIGHT -> close place_right open (1.00)
"""
GR48 = """
START -> ASSEMBLE_SB (0.5) | ASSEMBLE_BB (0.5)
BOARD -> take_board GIVE_B home (1.0)
SCREW -> take_screw GIVE_S home (1.0)
BSB -> BOARD SCREW BOARD (1.0)
SBS -> SCREW BOARD SCREW (1.0)
GIVE_S -> close_screw give_screw open_screw (1.0)
ASSEMBLE_BB -> BOARD BOARD SBS BOARD SCREW SCREW (1.0)
GIVE_B -> close_board give_board open_board (1.0)
ASSEMBLE_SB -> SBS BOARD SCREW BSB (0.5) | BOARD SBS BOARD SBS (0.5)
"""
BOARD = "take_board close_board give_board open_board home".split()
SCREW = "take_screw close_screw give_screw open_screw home".split()
TOOLBOX = [sum(([BOARD, SCREW][c == "S"] for c in order), []) for order in ("SBSBSBSB", "BBSBSBSS", "BSBSBSBS")]
TICTACTOE = ([("pick_far close place_right open home".split())] * 5 + [("pick_near close place_right open home".split())] * 3
             + [("pick_far close place_left open home".split())] * 4 + [("pick_near close place_left open home".split())] * 3)


def interleaved(a, b, repeats):
    """Median times of ``a`` and ``b`` measured alternately (so that a change in machine load
    during the run affects both sides alike)."""
    a(), b()
    ta, tb = [], []
    for _ in range(repeats):
        for fn, out in ((a, ta), (b, tb)):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return statistics.median(ta), statistics.median(tb)


def main():
    args = parse_args(__doc__)
    import nltk
    import torch

    from pgm.inference.inside_outside import InsideOutside
    from pgm.compiled import sample
    from pgm.grammar import Grammar
    from pgm.parse import earley

    g51, g46, g47, g48 = (Grammar.from_text(t) for t in (GR51, GR46, GR47, GR48))
    n = 10 if args.quick else 60
    batch = sample(g51, n, generator=torch.Generator().manual_seed(0), max_length=30, on_limit="truncate")
    s51 = [list(batch.sentence(i)) for i in range(n) if not bool(batch.truncated[i])]
    suites = [("GR 5.1, %d sampled sentences (mean length %.1f)" % (len(s51), sum(map(len, s51)) / len(s51)), g51, s51),
              ("GR 4.7, 4 tic-tac-toe turns", g47, [list(s) for s in dict.fromkeys(map(tuple, TICTACTOE))]),
              ("GR 4.8, 3 toolbox sequences of 40 terminals", g48, TOOLBOX)]
    repeats = 1 if args.quick else 15
    cases = []
    for name, g, sents in suites:
        parser = nltk.ViterbiParser(g.to_nltk())

        def theirs():
            return [next(iter(parser.parse(s)), None) for s in sents]

        def ours():
            return [earley(g, s).viterbi() for s in sents]

        for a, b in zip(theirs(), ours()):  # same answers before timing
            assert (a is None) == (b is None)
            if a is not None:
                assert math.isclose(a.prob(), math.exp(b[1]), rel_tol=1e-9), (a.prob(), b[1])
        t_nltk, t_ours = interleaved(theirs, ours, repeats)
        cases.append(case(name, "nltk.ViterbiParser", t_nltk, "pgm.parse.earley().viterbi()", t_ours,
                          n_sentences=len(sents)))
    io = {}
    for name, g, corpus in (("tictactoe GR 4.6, 15 sentences", g46, TICTACTOE),
                            ("tictactoe GR 4.7, 15 sentences", g47, TICTACTOE),
                            ("toolbox GR 4.8, 3 sentences x 40", g48, TOOLBOX)):
        start = g.with_probs([1.0] * len(g.productions), normalize=True)
        fit = InsideOutside()
        res = fit.fit(start, corpus)
        t = median_time(lambda: fit.fit(start, corpus), repeats=5 if args.quick else 20)
        io[name] = {"ms": round(1000 * t, 3), "iterations": res.iterations, "log_likelihood": res.log_likelihood}
    emit("viterbi", "seconds", cases, args, inside_outside_full_fit=io,
         reasoning=("short sentences are bounded by building the Earley chart in Python (a few dict operations "
                    "per item, tens of items per word), not by the MAX pass; NLTK's ViterbiParser fills a CKY-like "
                    "table for every span, so the gap grows with sentence length"))


if __name__ == "__main__":
    main()
