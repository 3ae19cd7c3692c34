"""Bimanual cleaning of a tic-tac-toe board (thesis §5.2.3): boards, steps, collisions, the
minimum number of steps.

Boards are 9-character strings ('x', 'o', '.', row-major, field 3·row + col).  The left arm
removes o-markers, the right arm x-markers.  A *step* is a pair ``(l, r)`` executed
simultaneously: ``l`` an o-field or ``None`` (the left arm idles), ``r`` an x-field or ``None``;
not both idle.  A step with both arms active collides when ``collision_map[l, r]`` is True
(the map of :func:`sim.collision.collision_map`: rows the left arm's field, columns the right
arm's — Figure 5.8's outer and inner grid).

The minimum number of collision-free steps for a board with o-fields O and x-fields X is
|O| + |X| − ν, where ν is the size of a maximum matching between O and X in the bipartite
graph of collision-free pairs (each paired step removes two markers, every other step one);
:func:`min_steps` computes ν with :func:`scipy.optimize.linear_sum_assignment`.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import torch

from pgm.errors import DataError
from .tictactoe import EMPTY, check_board, empty_fields, place, winner

Step = tuple  # (int | None, int | None)


def check_collision_map(cmap) -> torch.Tensor:
    """``cmap`` as a (9, 9) bool tensor, or DataError."""
    t = torch.as_tensor(cmap)
    if t.shape != (9, 9):
        raise DataError(f"a collision map is 9 x 9 (left field x right field), got shape {tuple(t.shape)}")
    return t.to(torch.bool)


def o_fields(board: str) -> list[int]:
    return [i for i, s in enumerate(board) if s == "o"]


def x_fields(board: str) -> list[int]:
    return [i for i, s in enumerate(board) if s == "x"]


def legal_steps(board: str) -> list[Step]:
    """Every step possible on ``board``: (o-field | None, x-field | None), not both None."""
    check_board(board)
    lefts = [None] + o_fields(board)
    rights = [None] + x_fields(board)
    return [(l, r) for l in lefts for r in rights if not (l is None and r is None)]


def apply_step(board: str, step: Step) -> str:
    """The board after ``step`` (DataError if an arm picks a field without its marker)."""
    l, r = step
    b = list(board)
    if l is not None:
        if b[l] != "o":
            raise DataError(f"left arm step on field {l} of {board!r}: no o there")
        b[l] = "."
    if r is not None:
        if b[r] != "x":
            raise DataError(f"right arm step on field {r} of {board!r}: no x there")
        b[r] = "."
    if l is None and r is None:
        raise DataError("a step with both arms idle")
    return "".join(b)


def collides(step: Step, cmap) -> bool:
    l, r = step
    return l is not None and r is not None and bool(check_collision_map(cmap)[l, r])


def check_plan(board: str, steps: Sequence[Step], cmap) -> tuple[int, int]:
    """Execute ``steps`` on ``board``; return (number of steps, number of colliding steps).
    Raises DataError if a step is illegal or the board is not empty at the end."""
    b = check_board(board)
    n_coll = 0
    for st in steps:
        n_coll += collides(tuple(st), cmap)
        b = apply_step(b, tuple(st))
    if b != EMPTY:
        raise DataError(f"plan leaves markers on the board: {b!r}")
    return len(steps), n_coll


def max_matching(board: str, cmap) -> int:
    """Size of a maximum matching of o-fields to x-fields over collision-free pairs."""
    from scipy.optimize import linear_sum_assignment

    cm = check_collision_map(cmap)
    O, X = o_fields(board), x_fields(board)
    if not O or not X:
        return 0
    ok = (~cm[O][:, X]).to(torch.float64).numpy()
    rows, cols = linear_sum_assignment(-ok)
    return int(ok[rows, cols].sum())


def min_steps(board: str, cmap) -> int:
    """The minimum number of collision-free steps that clear ``board`` (|O| + |X| − ν)."""
    check_board(board)
    return board.count("o") + board.count("x") - max_matching(board, cmap)


@lru_cache(maxsize=1)
def legal_boards() -> tuple[str, ...]:
    """Every board reachable in legal play (x first, alternating, no move after a win), the
    empty board first, then breadth-first."""
    out, seen, frontier = [], {EMPTY}, [EMPTY]
    while frontier:
        nxt = []
        for b in frontier:
            out.append(b)
            if winner(b) or "." not in b:
                continue
            p = "x" if b.count("x") == b.count("o") else "o"
            for f in empty_fields(b):
                b1 = place(b, f, p)
                if b1 not in seen:
                    seen.add(b1)
                    nxt.append(b1)
        frontier = nxt
    return tuple(out)


@lru_cache(maxsize=1)
def cleaning_boards() -> tuple[str, ...]:
    """Every non-empty board met while cleaning a legal board: the legal boards closed under
    removing markers, ordered by number of markers (then lexicographically)."""
    clo = set(legal_boards())
    stack = list(clo)
    while stack:
        b = stack.pop()
        for i, c in enumerate(b):
            if c != ".":
                b1 = b[:i] + "." + b[i + 1:]
                if b1 not in clo:
                    clo.add(b1)
                    stack.append(b1)
    clo.discard(EMPTY)
    return tuple(sorted(clo, key=lambda b: (9 - b.count("."), b)))
