"""Tic-tac-toe for the grammar-learning task of §5.2.2: rules, symmetries, the opponent, and
exact evaluation (expectimax and the expected return of a given policy).

Boards are 9-character strings, row-major, ``'x'``, ``'o'``, ``'.'``; field index 3·row + col.
Player x (the learner) moves first.  The opponent o wins if it can, else blocks a winning
field of x, else plays uniformly at random over the empty fields (ties among winning or
blocking fields are broken uniformly).  The return of a game is (6 − |τ|)·w with |τ| the number
of x moves and w = +1 win, −1 loss, 0 draw.

Symmetries: a transformation moves the stone on field i to field ``perm[i]``.  The two
generators are the transposition ``m`` along the main diagonal, (r, c) → (c, r), and the
90° clockwise rotation ``r``, (r, c) → (c, 2 − r); together they generate the 8-element
dihedral group.  The canonical form of a board is the lexicographically smallest of its 8
images.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Mapping, Sequence

from pgm.errors import DataError

EMPTY = "." * 9
LINES = ((0, 1, 2), (3, 4, 5), (6, 7, 8), (0, 3, 6), (1, 4, 7), (2, 5, 8), (0, 4, 8), (2, 4, 6))
GENERATORS = {
    "m": tuple(3 * (i % 3) + i // 3 for i in range(9)),            # transposition
    "r": tuple(3 * (i % 3) + (2 - i // 3) for i in range(9)),      # 90° clockwise rotation
}


def check_board(board: str) -> str:
    """Return ``board`` if it is a 9-character string over 'x', 'o', '.', else raise DataError."""
    if not isinstance(board, str) or len(board) != 9 or set(board) - set("xo."):
        raise DataError(f"a board is 9 characters of 'x', 'o', '.', got {board!r}")
    return board


def winner(board: str) -> str | None:
    """'x' or 'o' if that player has three in a row, else None."""
    for a, b, c in LINES:
        if board[a] != "." and board[a] == board[b] == board[c]:
            return board[a]
    return None


def empty_fields(board: str) -> list[int]:
    return [i for i, s in enumerate(board) if s == "."]


def place(board: str, field: int, player: str) -> str:
    """The board after ``player`` marks ``field`` (DataError if it is not empty)."""
    if board[field] != ".":
        raise DataError(f"field {field} of {board!r} is not empty")
    return board[:field] + player + board[field + 1:]


def is_x_to_move(board: str) -> bool:
    """True for a non-finished board where x moves (equal numbers of x and o, nobody won)."""
    return board.count("x") == board.count("o") and winner(board) is None and "." in board


def transform(board: str, perm: Sequence[int]) -> str:
    """The image of ``board`` under the field permutation ``perm`` (stone i → field perm[i])."""
    out = ["."] * 9
    for i, s in enumerate(board):
        out[perm[i]] = s
    return "".join(out)


def _compose(outer: Sequence[int], inner: Sequence[int]) -> tuple[int, ...]:
    return tuple(outer[inner[i]] for i in range(9))


@lru_cache(maxsize=1)
def symmetries() -> tuple[tuple[tuple[str, ...], tuple[int, ...]], ...]:
    """The 8 symmetries as (shortest generator word, permutation), in breadth-first order.

    A word (t1, ..., tk) applies t1 first; its permutation is tk ∘ … ∘ t1."""
    ident = tuple(range(9))
    seen = {ident: ()}
    frontier = [ident]
    while frontier:
        nxt = []
        for g in frontier:
            for name in ("m", "r"):
                h = _compose(GENERATORS[name], g)
                if h not in seen:
                    seen[h] = seen[g] + (name,)
                    nxt.append(h)
        frontier = nxt
    return tuple((w, g) for g, w in sorted(seen.items(), key=lambda kv: (len(kv[1]), kv[1])))


def canonical(board: str) -> tuple[str, tuple[str, ...], tuple[int, ...]]:
    """(canonical board, shortest word reaching it, its permutation) for ``board``."""
    best = None
    for word, perm in symmetries():
        img = transform(board, perm)
        if best is None or img < best[0]:
            best = (img, word, perm)
    return best


def apply_word(board: str, word: Sequence[str]) -> str:
    for t in word:
        board = transform(board, GENERATORS[t])
    return board


def decode(board: str, sentence: Sequence[str]) -> int:
    """The field x marks on ``board`` when the grammar produces ``sentence`` = transformation
    terminals ('m', 'r') then a field terminal ('0'..'8') chosen in the transformed frame:
    the field maps back through the inverse transformations."""
    *word, f = sentence
    perm = tuple(range(9))
    for t in word:
        if t not in GENERATORS:
            raise DataError(f"unknown transformation terminal {t!r}")
        perm = _compose(GENERATORS[t], perm)
    inv = [0] * 9
    for i, j in enumerate(perm):
        inv[j] = i
    return inv[int(f)]


@lru_cache(maxsize=None)
def x_states() -> tuple[str, ...]:
    """Every board where x is to move in legal play, in breadth-first order from the empty board."""
    out, seen, frontier = [], {EMPTY}, [EMPTY]
    while frontier:
        nxt = []
        for b in frontier:
            out.append(b)
            for f in empty_fields(b):
                b1 = place(b, f, "x")
                if winner(b1) or "." not in b1:
                    continue
                for g in empty_fields(b1):
                    b2 = place(b1, g, "o")
                    if winner(b2) is None and b2 not in seen:
                        seen.add(b2)
                        nxt.append(b2)
        frontier = nxt
    return tuple(out)


@lru_cache(maxsize=None)
def opponent(board: str) -> tuple[tuple[int, float], ...]:
    """The opponent's move distribution on ``board`` (o to move): ((field, probability), ...).

    Wins if it can, else blocks x's winning fields, else uniform over the empty fields."""
    free = empty_fields(board)
    if not free:
        raise DataError(f"no empty field on {board!r}")
    wins = [f for f in free if winner(place(board, f, "o")) == "o"]
    blocks = [f for f in free if winner(place(board, f, "x")) == "x"]
    choice = wins or blocks or free
    return tuple((f, 1.0 / len(choice)) for f in choice)


@dataclass(frozen=True)
class Evaluation:
    """Exact expected return and outcome probabilities of a policy (or of expectimax)."""

    expected_return: float
    win: float
    draw: float
    loss: float


PolicyFn = Callable[[str], Sequence[float]]


def _evaluate(policy: PolicyFn | None) -> Evaluation:
    """Exact recursion over the game tree (memoised by board): expectation over the opponent,
    over the policy's fields (or the max over fields when ``policy`` is None — expectimax)."""
    memo: dict[str, tuple[float, float, float, float]] = {}

    def q(board: str, f: int) -> tuple[float, float, float, float]:
        b1 = place(board, f, "x")
        nx = b1.count("x")
        if winner(b1) == "x":
            return (6.0 - nx, 1.0, 0.0, 0.0)
        if "." not in b1:
            return (0.0, 0.0, 1.0, 0.0)
        acc = [0.0, 0.0, 0.0, 0.0]
        for g, pg in opponent(b1):
            b2 = place(b1, g, "o")
            if winner(b2) == "o":
                v = (-(6.0 - nx), 0.0, 0.0, 1.0)
            elif "." not in b2:
                v = (0.0, 0.0, 1.0, 0.0)
            else:
                v = value(b2)
            for i in range(4):
                acc[i] += pg * v[i]
        return tuple(acc)

    def value(board: str) -> tuple[float, float, float, float]:
        if board in memo:
            return memo[board]
        free = empty_fields(board)
        if policy is None:
            best = max((q(board, f) for f in free), key=lambda t: t[0])
            out = best
        else:
            p = policy(board)
            acc = [0.0, 0.0, 0.0, 0.0]
            for f in free:
                if p[f] > 0:
                    v = q(board, f)
                    for i in range(4):
                        acc[i] += p[f] * v[i]
            out = tuple(acc)
        memo[board] = out
        return out

    v = value(EMPTY)
    return Evaluation(*v)


def expectimax() -> Evaluation:
    """The optimal expected return against the opponent (max over x's fields, expectation over
    the opponent) and the outcome probabilities of that optimal policy."""
    return _expectimax_cached()


@lru_cache(maxsize=1)
def _expectimax_cached() -> Evaluation:
    return _evaluate(None)


def evaluate_policy(policy: PolicyFn | Mapping[str, Sequence[float]]) -> Evaluation:
    """Exact expected return and win/draw/loss probabilities of ``policy`` (board → 9 field
    probabilities; a mapping is accepted) against the opponent, by enumeration of both players'
    randomness.  Raises DataError if the policy puts mass on an occupied field."""
    fn = policy.__getitem__ if isinstance(policy, Mapping) else policy

    def checked(board: str):
        p = fn(board)
        for i, s in enumerate(board):
            if s != "." and p[i] > 0:
                raise DataError(f"policy plays occupied field {i} on {board!r}")
        return p

    return _evaluate(checked)


def reachable_states(policy: PolicyFn) -> list[str]:
    """Every x-to-move board reached with positive probability under ``policy`` and the opponent."""
    out, seen, stack = [], {EMPTY}, [EMPTY]
    while stack:
        b = stack.pop()
        out.append(b)
        p = policy(b)
        for f in empty_fields(b):
            if p[f] <= 0:
                continue
            b1 = place(b, f, "x")
            if winner(b1) or "." not in b1:
                continue
            for g, _ in opponent(b1):
                b2 = place(b1, g, "o")
                if winner(b2) is None and "." in b2 and b2 not in seen:
                    seen.add(b2)
                    stack.append(b2)
    return out
