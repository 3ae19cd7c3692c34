"""Tic-tac-toe as a model (thesis §5.2.2): the game's rules, its symmetries, the opponent, exact
evaluation, the grammar over x's moves and the learning task.

**Rules.**  Boards are 9-character strings, row-major, ``'x'``, ``'o'``, ``'.'``; field index
3·row + col.  Player x (the learner) moves first.  The opponent o wins if it can, else blocks a
winning field of x, else plays uniformly at random over the empty fields (ties among winning or
blocking fields are broken uniformly).  The return of a game is (6 − |τ|)·w with |τ| the number
of x moves and w = +1 win, −1 loss, 0 draw.  :func:`expectimax` and :func:`evaluate_policy`
compute expected returns exactly by enumerating the game tree.

**Symmetries.**  A transformation moves the stone on field i to field ``perm[i]``.  The two
generators are the transposition ``m`` along the main diagonal, (r, c) → (c, r), and the
90° clockwise rotation ``r``, (r, c) → (c, 2 − r); together they generate the 8-element
dihedral group.  The canonical form of a board is the lexicographically smallest of its 8
images.

**Grammar.**  One nonterminal per board where x moves (named by its board string, the empty
board is the start symbol); terminals ``'0'..'8'`` for the nine fields and ``m`` / ``r``.  A
canonical board has one production per empty field; any other board has the single production
``word C [1.0]`` — the shortest transformation word taking it to its canonical board C, then C.
A move is one tree; the field terminal is chosen in C's frame and maps back through the inverse
transformations (:func:`decode`).  Only canonical boards carry free parameters (338 of 2423).

**Task.**  A path τ is one game against the opponent; its trees are the x moves and its return
(6 − |τ|)·w.  :class:`TicTacToeTask` plays K × n games at once from lookup tables (board ids,
transitions, the opponent's distributions), so sampling costs a few tensor ops per move; it
follows the :class:`pgm.models.task.Task` protocol.  The pybullet table and the demonstrations
of playing stay in :mod:`pgm.sim.scenes` and :mod:`pgm.sim.demos`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import torch

from pgm.errors import DataError
from pgm.grammar import Grammar, Production

# ---------------------------------------------------------------------------------------------
# rules, symmetries, the opponent and exact evaluation
# ---------------------------------------------------------------------------------------------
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
    """The indices of the empty fields of ``board``, ascending."""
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
    """The image of ``board`` under the generator word ``word`` (its first letter applied first)."""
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


# ---------------------------------------------------------------------------------------------
# the grammar over x's moves and the learning task
# ---------------------------------------------------------------------------------------------
DTYPE = torch.float64
FIELDS = tuple(str(i) for i in range(9))


@lru_cache(maxsize=1)
def tictactoe_grammar() -> Grammar:
    """The §5.2.2 grammar with uniform probabilities over the empty fields of canonical boards."""
    prods = []
    for b in x_states():
        c, word, _ = canonical(b)
        if c == b:
            free = empty_fields(b)
            prods += [Production(b, (FIELDS[f],), 1.0 / len(free)) for f in free]
        else:
            prods.append(Production(b, tuple(word) + (c,), 1.0))
    return Grammar(prods, start="." * 9)


@dataclass(frozen=True)
class _Tables:
    boards: tuple
    prod_field: torch.Tensor   # (S, 9) production chosen when x marks actual field f (−1 occupied)
    trans_prod: torch.Tensor   # (S,) the transformation production (−1 for canonical boards)
    next_o: torch.Tensor       # (S, 9) o-state id after x marks f (−1: game over)
    x_result: torch.Tensor     # (S, 9) 1 x wins, 0 draw (board full), −2 game goes on, −3 illegal
    opp: torch.Tensor          # (U, 9) opponent probabilities
    next_x: torch.Tensor       # (U, 9) x-state id after o marks g (−1 game over)
    o_wins: torch.Tensor       # (U, 9) bool


@lru_cache(maxsize=1)
def tables() -> _Tables:
    """Lookup tables for vectorised play (built once)."""
    g = tictactoe_grammar()
    boards = x_states()
    sid = {b: i for i, b in enumerate(boards)}
    S = len(boards)
    prod_field = torch.full((S, 9), -1, dtype=torch.long)
    trans_prod = torch.full((S,), -1, dtype=torch.long)
    next_o = torch.full((S, 9), -1, dtype=torch.long)
    x_result = torch.full((S, 9), -3, dtype=torch.long)
    o_boards: dict[str, int] = {}
    for s, b in enumerate(boards):
        c, word, perm = canonical(b)
        if c != b:
            trans_prod[s] = g.production_index[(b, tuple(word) + (c,))]
        for f in range(9):
            if b[f] != ".":
                continue
            prod_field[s, f] = g.production_index[(c, (FIELDS[perm[f]],))]
            b1 = place(b, f, "x")
            if winner(b1) == "x":
                x_result[s, f] = 1
            elif "." not in b1:
                x_result[s, f] = 0
            else:
                x_result[s, f] = -2
                next_o[s, f] = o_boards.setdefault(b1, len(o_boards))
    U = len(o_boards)
    opp = torch.zeros(U, 9, dtype=DTYPE)
    next_x = torch.full((U, 9), -1, dtype=torch.long)
    o_wins = torch.zeros(U, 9, dtype=torch.bool)
    for b1, u in o_boards.items():
        for f, p in opponent(b1):
            opp[u, f] = p
            b2 = place(b1, f, "o")
            if winner(b2) == "o":
                o_wins[u, f] = True
            else:
                next_x[u, f] = sid[b2]
    return _Tables(boards, prod_field, trans_prod, next_o, x_result, opp, next_x, o_wins)


def field_probs(probs: torch.Tensor, boards=None) -> torch.Tensor:
    """The policy over actual fields: ``probs (..., P)`` → (..., S, 9) for every x-state
    (or the given board ids), zero on occupied fields."""
    t = tables()
    pf = t.prod_field if boards is None else t.prod_field[boards]
    out = probs[..., pf.clamp(min=0)]
    return torch.where(pf >= 0, out, torch.zeros_like(out))


@dataclass(frozen=True)
class TicTacToeTask:
    """Games against the win/block/random opponent; return (6 − |τ|)·w (§5.2.2).

    ``state_baseline``: baseline each move's credit by the average return of the games (of the
    same trial and batch) that passed through the same board — a state-dependent average-reward
    baseline, still unbiased; False gives the thesis' single average-return baseline."""

    state_baseline: bool = True

    @property
    def grammar(self) -> Grammar:
        return tictactoe_grammar()

    def rollout(self, probs: torch.Tensor, n: int, generator: torch.Generator):
        """Play n games per trial for ``probs (K, P)`` → Rollout with derivations (K, n, 10)
        (two productions per x move: transformation, field), returns (K, n) and stats
        ``win``, ``draw``, ``loss``, ``moves``."""
        from pgm.models.task import Rollout

        t = tables()
        K = probs.shape[0]
        B = K * n
        trial = torch.arange(K).repeat_interleave(n)
        state = torch.zeros(B, dtype=torch.long)  # the empty board is x-state 0
        active = torch.ones(B, dtype=torch.bool)
        result = torch.zeros(B, dtype=DTYPE)
        moves = torch.zeros(B, dtype=torch.long)
        der = torch.full((B, 10), -1, dtype=torch.long)
        grp = torch.zeros((B, 10), dtype=torch.long)
        win = torch.zeros(B, dtype=torch.bool)
        loss = torch.zeros(B, dtype=torch.bool)
        for step in range(5):
            idx = active.nonzero()[:, 0]
            if idx.numel() == 0:
                break
            s = state[idx]
            pf = t.prod_field[s]
            p = probs[trial[idx, None], pf.clamp(min=0)]
            p = torch.where(pf >= 0, p, torch.zeros_like(p))
            f = torch.multinomial(p, 1, generator=generator)[:, 0]
            der[idx, 2 * step] = t.trans_prod[s]
            der[idx, 2 * step + 1] = pf[torch.arange(idx.numel()), f]
            grp[idx, 2 * step] = s
            grp[idx, 2 * step + 1] = s
            moves[idx] += 1
            res = t.x_result[s, f]
            xw = res == 1
            dr = res == 0
            win[idx[xw]] = True
            result[idx[xw]] = 6.0 - moves[idx[xw]].to(DTYPE)
            go = res == -2
            active[idx[xw | dr]] = False
            i2 = idx[go]
            u = t.next_o[s[go], f[go]]
            g = torch.multinomial(t.opp[u], 1, generator=generator)[:, 0]
            ow = t.o_wins[u, g]
            loss[i2[ow]] = True
            result[i2[ow]] = -(6.0 - moves[i2[ow]].to(DTYPE))
            active[i2[ow]] = False
            state[i2[~ow]] = t.next_x[u[~ow], g[~ow]]
        f64 = lambda x: x.to(DTYPE).reshape(K, n)
        stats = {"win": f64(win), "loss": f64(loss), "draw": f64(~(win | loss)), "moves": f64(moves)}
        groups = grp.reshape(K, n, 10) if self.state_baseline else None
        return Rollout(der.reshape(K, n, 10), result.reshape(K, n), stats, groups=groups)

    def policy_fn(self, probs: torch.Tensor):
        """board → 9 field probabilities under ``probs (P,)`` (for the exact evaluation of
        :func:`evaluate_policy`)."""
        t = tables()
        fp = field_probs(probs.to(DTYPE)).tolist()
        sid = {b: i for i, b in enumerate(t.boards)}
        return lambda board: fp[sid[board]]
