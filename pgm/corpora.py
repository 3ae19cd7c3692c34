"""Corpora with known compact grammars, for measuring grammar-induction search.

Each :class:`CorpusFamily` is a small corpus of terminal sequences (with repeated sequences, as
demonstrations repeat) generated from a compact reference grammar that shows one structure a
good search should find:

* ``repeat`` — a block repeated a varying number of times (recursion: ``R -> a b R | a b``);
* ``factor`` — three independent two-way choices (factorised nonterminals);
* ``optional`` — a sequence with two optional elements;
* ``nested`` — a repeated block that itself contains a choice (two levels of nesting);
* ``noise`` — the ``factor`` corpus plus two unrelated noise sequences.

``held_out`` are sequences the reference grammar produces but the corpus does not show (one
more repetition than any demonstration, an unseen combination of choices), to measure
generalisation.  The reference is a hypothesis to score, not necessarily the optimum of every
prior: the benchmark compares a search against the best of the reference and everything found.

::

    from pgm.corpora import induction_families
    fam = induction_families()["repeat"]
    fam.sequences[:2], fam.reference.to_text()
"""

from __future__ import annotations

from dataclasses import dataclass

from .grammar import Grammar

__all__ = ["CorpusFamily", "induction_families", "FAMILY_NAMES"]

FAMILY_NAMES = ("repeat", "factor", "optional", "nested", "noise")


@dataclass(frozen=True)
class CorpusFamily:
    """A corpus, the compact grammar it was made from, and held-out sequences of that grammar."""

    name: str
    description: str
    sequences: tuple[tuple[str, ...], ...]
    reference: Grammar
    held_out: tuple[tuple[str, ...], ...]


def _seqs(*lines_counts) -> tuple[tuple[str, ...], ...]:
    out = []
    for line, count in lines_counts:
        out.extend([tuple(line.split())] * count)
    return tuple(out)


def _repeat() -> CorpusFamily:
    seqs = _seqs(*((" ".join(["s"] + ["a", "b"] * k + ["e"]), c) for k, c in ((1, 2), (2, 3), (3, 2), (4, 1))))
    ref = Grammar.from_text("START -> s R e\nR -> a b R | a b")
    return CorpusFamily("repeat", "a block repeated 1-4 times (recursion)", seqs, ref,
                        (tuple(["s"] + ["a", "b"] * 5 + ["e"]),))


def _factor() -> CorpusFamily:
    combos = [(x, y, z) for x in ("x1", "x2") for y in ("y1", "y2") for z in ("z1", "z2")]
    shown = [c for c in combos if c != ("x2", "y2", "z2")]
    seqs = _seqs(*((f"go {x} m {y} n {z} stop", 1 + (i % 2)) for i, (x, y, z) in enumerate(shown)))
    ref = Grammar.from_text("START -> go X m Y n Z stop\nX -> x1 | x2\nY -> y1 | y2\nZ -> z1 | z2")
    return CorpusFamily("factor", "three independent two-way choices (factorised nonterminals)", seqs, ref,
                        (("go", "x2", "m", "y2", "n", "z2", "stop"),))


def _optional() -> CorpusFamily:
    shown = [("a b c d e", 2), ("a c d e", 2), ("a b c e", 1), ("a c e", 2), ("a b c d e f", 0)]
    seqs = _seqs(*((s, c) for s, c in shown if c))
    ref = Grammar.from_text("START -> a B\nB -> b C | C\nC -> c D\nD -> d e | e")
    return CorpusFamily("optional", "a sequence with two optional elements", seqs, ref, ())


def _nested() -> CorpusFamily:
    def line(blocks):
        return " ".join(["s"] + [t for b in blocks for t in ("u", b, "v")] + ["e"])

    shown = [(("p",), 1), (("q",), 1), (("p", "q"), 2), (("q", "p"), 1), (("q", "q"), 1), (("p", "p", "q"), 1),
             (("q", "p", "p"), 1)]
    seqs = _seqs(*((line(b), c) for b, c in shown))
    ref = Grammar.from_text("START -> s L e\nL -> I L | I\nI -> u P v\nP -> p | q")
    return CorpusFamily("nested", "a repeated block containing a choice (two levels)", seqs, ref,
                        (tuple(line(("p", "q", "q", "p")).split()),))


def _noise() -> CorpusFamily:
    f = _factor()
    seqs = f.sequences + _seqs(("m z1 go", 1), ("x2 stop y1 n", 1))
    ref = Grammar.from_text("START -> go X m Y n Z stop | m z1 go | x2 stop y1 n\n"
                            "X -> x1 | x2\nY -> y1 | y2\nZ -> z1 | z2")
    return CorpusFamily("noise", "the factor corpus plus two noise sequences", seqs, ref, f.held_out)


def induction_families() -> dict[str, CorpusFamily]:
    """Every family by name (:data:`FAMILY_NAMES` order); fresh objects each call."""
    return {f.name: f for f in (_repeat(), _factor(), _optional(), _nested(), _noise())}
