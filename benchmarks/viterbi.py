"""Viterbi parsing: pgm's Earley forest against NLTK's ``ViterbiParser`` (same grammar, same
sentences, same process), plus the inside-outside timings the grammar-induction loop relies on.

    python benchmarks/viterbi.py --json

Cases: GR 5.1 (sampled sentences, 60 and 600), GR 4.7 (tic-tac-toe turns: the 4 distinct ones and
the 15 of the corpus) and GR 4.8 (toolbox assembly, 40-terminal sentences), pgm's corpus API
(``viterbi_corpus``) against NLTK, with Earley one sentence at a time and the packed-forest
corpus path (``viterbi_corpus(..., dense=False)``) in the same run.  Both sides build their
parser once outside the timing (NLTK's ``ViterbiParser``; pgm's tables, cached on the immutable
``Grammar``), and both return a tree object and its probability for every sentence.  Every
Viterbi probability is checked against NLTK's before timing.  Besides the wall-clock medians
each case reports ``ratio_cpu``: the same ratio from the medians of the thread's CPU time
(``time.thread_time``), steadier on a loaded machine, and ``ratio_cpu_min`` from their minima
(one thread: ``torch.set_num_threads(1)``).  ``long_inputs``: 2,000-word left-
and right-recursive sentences (no baseline: NLTK's tables are cubic in the length).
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


def interleaved(a, b, repeats, cpu=None):
    """Median times of ``a`` and ``b`` measured alternately (so that a change in machine load
    during the run affects both sides alike).  ``cpu``: a list that receives the two medians of
    the thread's CPU time as well, then the two minima."""
    a(), b()
    ta, tb, ca, cb = [], [], [], []
    for _ in range(repeats):
        for fn, out, cout in ((a, ta, ca), (b, tb, cb)):
            c0, t0 = time.thread_time(), time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
            cout.append(time.thread_time() - c0)
    if cpu is not None:
        cpu[:] = [statistics.median(ca), statistics.median(cb), min(ca), min(cb)]
    return statistics.median(ta), statistics.median(tb)


def long_inputs(n=2000):
    """Seconds for a ``n``-word sentence of a right- and a left-recursive grammar: Earley chart
    and forest, Viterbi tree printed, prefix probability; and the chart's entries per word."""
    from pgm.grammar import Grammar
    from pgm.parse import _Chart, _compiled, earley, prefix_log_probability

    out = {}
    for name, text in (("right-recursive S -> a S | a", "S -> a S [0.5] | a [0.5]"),
                       ("left-recursive S -> S a | a", "S -> S a [0.5] | a [0.5]")):
        g = Grammar.from_text(text)
        words = ["a"] * n
        prefix_log_probability(g, words[:3])  # imports (scipy) outside the timing
        t0 = time.perf_counter()
        tree, lp = earley(g, words).viterbi()
        text_tree = str(tree)
        t1 = time.perf_counter()
        prefix_log_probability(g, words)
        t2 = time.perf_counter()
        cg = _compiled(g)
        chart = _Chart(cg, cg.codes(words))
        entries = sum(len(x) for x in chart.items) + sum(len(x) for x in chart.done)
        out[name] = {"words": n, "parse_viterbi_print_s": round(t1 - t0, 3), "prefix_probability_s": round(t2 - t1, 3),
                     "chart_entries_per_word": round(entries / n, 2), "tree_chars": len(text_tree)}
    return out


def main():
    args = parse_args(__doc__)
    import nltk
    import torch

    torch.set_num_threads(1)  # both sides are single-threaded Python; no stray pool threads

    from pgm.inference.inside_outside import InsideOutside
    from pgm.compiled import sample
    from pgm.grammar import Grammar
    from pgm.parse import earley, viterbi_corpus

    g51, g46, g47, g48 = (Grammar.from_text(t) for t in (GR51, GR46, GR47, GR48))
    n = 10 if args.quick else 60
    big = 40 if args.quick else 600

    def sentences51(count, seed):
        batch = sample(g51, count, generator=torch.Generator().manual_seed(seed), max_length=30, on_limit="truncate")
        return [list(batch.sentence(i)) for i in range(count) if not bool(batch.truncated[i])]

    s51, s51_big = sentences51(n, 0), sentences51(big, 1)
    suites = [("GR 5.1, %d sampled sentences (mean length %.1f)" % (len(s51), sum(map(len, s51)) / len(s51)), g51, s51, 15),
              ("GR 4.7, 4 tic-tac-toe turns", g47, [list(s) for s in dict.fromkeys(map(tuple, TICTACTOE))], 15),
              ("GR 4.7, the 15 tic-tac-toe turns (4 distinct)", g47, [list(s) for s in TICTACTOE], 15),
              ("GR 4.8, 3 toolbox sequences of 40 terminals", g48, TOOLBOX, 15),
              ("GR 5.1, %d sampled sentences (%d distinct)" % (len(s51_big), len(set(map(tuple, s51_big)))), g51, s51_big, 3)]
    cases = []
    for name, g, sents, repeats in suites:
        repeats = 1 if args.quick else repeats
        parser = nltk.ViterbiParser(g.to_nltk())

        def theirs():
            return [next(iter(parser.parse(s)), None) for s in sents]

        def ours():
            return viterbi_corpus(g, sents)

        def one_by_one():
            return [earley(g, s).viterbi() for s in sents]

        def forests():
            return viterbi_corpus(g, sents, dense=False)

        for a, b, c in zip(theirs(), ours(), forests()):  # same answers before timing
            assert (a is None) == (b is None) == (c is None)
            if a is not None:
                assert math.isclose(a.prob(), math.exp(b[1]), rel_tol=1e-9), (a.prob(), b[1])
                assert math.isclose(b[0].log_prob(g), b[1], rel_tol=1e-9, abs_tol=1e-12)
                assert math.isclose(c[1], b[1], rel_tol=1e-9, abs_tol=1e-12)
        cpu = []
        t_nltk, t_ours = interleaved(theirs, ours, repeats, cpu)
        _, t_one = interleaved(theirs, one_by_one, repeats)
        _, t_forest = interleaved(theirs, forests, repeats)
        cases.append(case(name, "nltk.ViterbiParser", t_nltk, "pgm.parse.viterbi_corpus()", t_ours,
                          n_sentences=len(sents), ratio_cpu=cpu[0] / cpu[1], ratio_cpu_min=cpu[2] / cpu[3],
                          earley_one_sentence_at_a_time_s=t_one, ratio_one_sentence_at_a_time=t_nltk / t_one,
                          forest_corpus_s=t_forest, ratio_forest_corpus=t_nltk / t_forest))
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
         long_inputs=long_inputs(300 if args.quick else 2000),
         reasoning=("viterbi_corpus parses each distinct sentence once (the 15 tic-tac-toe turns are 4 sentences) "
                    "and builds no forest for sentences of up to 40 words: a max-plus chart keeps the best entry "
                    "per (span, symbol), unit chains folded into the other steps.  Sparse charts are plain Python "
                    "with only the non-empty cells (a few dictionary operations per cell), rows shared by "
                    "sentences with a common suffix and cells by equal substrings; charts that fill up (ambiguous "
                    "grammars) go to padded NumPy batches (about ten calls per span length).  For a few short "
                    "sentences the bound is that Python work per cell plus one Tree object per node; NLTK's "
                    "ViterbiParser fills every span x nonterminal in Python and builds a tree per constituent, "
                    "so its cost grows with the cube of the length (40-word toolbox sequences).  Long inputs: "
                    "with Leo's right-recursion chains the Earley chart holds a few entries per word for left "
                    "and right recursion alike, so a 2,000-word sentence costs about as much per word as a short "
                    "one; the prefix probability adds one small linear solve per position"))


if __name__ == "__main__":
    main()
