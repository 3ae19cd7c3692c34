"""Bimanual cleaning of a tic-tac-toe board as a model (thesis §5.2.3): boards, steps,
collisions, the minimum number of steps, the cleaning grammar and its curriculum learning task.

**Rules.**  Boards are 9-character strings ('x', 'o', '.', row-major, field 3·row + col).  The
left arm removes o-markers, the right arm x-markers.  A *step* is a pair ``(l, r)`` executed
simultaneously: ``l`` an o-field or ``None`` (the left arm idles), ``r`` an x-field or ``None``;
not both idle.  A step with both arms active collides when ``collision_map[l, r]`` is True
(the map of :func:`pgm.sim.collision.collision_map`: rows the left arm's field, columns the
right arm's — Figure 5.8's outer and inner grid; the map is computed by the simulator and
enters here as data).

The minimum number of collision-free steps for a board with o-fields O and x-fields X is
|O| + |X| − ν, where ν is the size of a maximum matching between O and X in the bipartite
graph of collision-free pairs (each paired step removes two markers, every other step one);
:func:`min_steps` computes ν with augmenting paths (Kuhn's algorithm).

**Grammar.**  One nonterminal per board met while cleaning (named by its board string, see
:func:`cleaning_boards`); terminals ``l0..l8`` (the left arm removes the o on that field),
``r0..r8`` (the right arm removes the x) and ``idle``.  Every legal step (l, r) of a board B is
a production ``B -> l B' r`` (B' the board after the step) or ``B -> l r`` when the step clears
the board.  The sentence of a tree is executed from both ends at once: the left arm runs the
left half from the left, the right arm the right half from the right, so the k-th production
pairs the k-th simultaneous actions (THESIS-NOTES, chapter 5).

**Task.**  Reward of a plan: −(number of steps) − ``collision_penalty`` · (number of colliding
steps); with a penalty > 1 the optimum is a collision-free plan with the minimum number of steps
(:func:`min_steps`).  :class:`CleaningTask` (a :class:`pgm.models.task.Task`) learns by a
curriculum over the number of markers (2, 3, …, 9): each stage samples every board of that size
that holds both marker kinds (boards with one kind only are trivial), credits each choice with
the reward-to-go from its node and baselines it by the average reward-to-go of the same board.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache, wraps
from typing import Sequence

import torch

from pgm.errors import DataError
from pgm.grammar import Grammar, Production
from pgm.models.tictactoe import EMPTY, check_board, empty_fields, place, winner

# ---------------------------------------------------------------------------------------------
# rules: boards, steps, collisions, the minimum number of steps
# ---------------------------------------------------------------------------------------------
Step = tuple  # (int | None, int | None)


def check_collision_map(cmap) -> torch.Tensor:
    """``cmap`` as a (9, 9) bool tensor, or DataError."""
    t = torch.as_tensor(cmap)
    if t.shape != (9, 9):
        raise DataError(f"a collision map is 9 x 9 (left field x right field), got shape {tuple(t.shape)}")
    return t.to(torch.bool)


def o_fields(board: str) -> list[int]:
    """The fields holding an o (the left arm's work), ascending."""
    return [i for i, s in enumerate(board) if s == "o"]


def x_fields(board: str) -> list[int]:
    """The fields holding an x (the right arm's work), ascending."""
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
    """True when both arms act in ``step`` and ``cmap`` marks their pair of fields as colliding."""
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
    """Size of a maximum matching of o-fields to x-fields over collision-free pairs (Kuhn's
    augmenting paths on at most 5 x 5 fields, in plain Python: called once per board)."""
    cm = check_collision_map(cmap).tolist()
    O, X = o_fields(board), x_fields(board)
    owner: dict[int, int] = {}  # x-field -> the o-field matched to it

    def augment(o: int, seen: set) -> bool:
        for x in X:
            if not cm[o][x] and x not in seen:
                seen.add(x)
                if x not in owner or augment(owner[x], seen):
                    owner[x] = o
                    return True
        return False

    return sum(augment(o, set()) for o in O)


def min_steps(board: str, cmap) -> int:
    """The minimum number of collision-free steps that clear ``board`` (|O| + |X| − ν)."""
    check_board(board)
    return board.count("o") + board.count("x") - max_matching(board, cmap)


def _per_max_markers(fn):
    """Cache ``fn(max_markers)`` once per value however it is passed (``f()``, ``f(9)`` and
    ``f(max_markers=9)`` are one entry, where ``functools.lru_cache`` would build three)."""
    cache: dict = {}

    @wraps(fn)
    def cached(max_markers: int = 9):
        k = int(max_markers)
        if k not in cache:
            cache[k] = fn(k)
        return cache[k]

    cached.cache_clear = cache.clear
    return cached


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


@_per_max_markers
def cleaning_boards(max_markers: int = 9) -> tuple[str, ...]:
    """Every non-empty board met while cleaning a legal board: the legal boards closed under
    removing markers, ordered by number of markers (then lexicographically).  With
    ``max_markers`` < 9 only the boards with at most that many markers (a prefix of the full
    tuple: cleaning never adds a marker, so they are closed under cleaning too)."""
    if max_markers < 9:
        return tuple(b for b in cleaning_boards() if 9 - b.count(".") <= max_markers)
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


# ---------------------------------------------------------------------------------------------
# the cleaning grammar and the curriculum task
# ---------------------------------------------------------------------------------------------
DTYPE = torch.float64
IDLE = "idle"
LEFT = tuple(f"l{i}" for i in range(9))
RIGHT = tuple(f"r{i}" for i in range(9))


@_per_max_markers
def cleaning_grammar(max_markers: int = 9) -> Grammar:
    """The cleaning grammar with uniform probabilities (≈15 000 nonterminals, ≈198 000 productions).
    The start symbol is the first board; trees are rooted at the board to be cleaned.  With
    ``max_markers`` < 9: the sub-grammar of the boards with at most that many markers (its
    productions are the first ones of the full grammar, in the same order)."""
    prods = []
    for b in cleaning_boards(max_markers):
        steps = legal_steps(b)
        p = 1.0 / len(steps)
        for l, r in steps:
            ls = IDLE if l is None else LEFT[l]
            rs = IDLE if r is None else RIGHT[r]
            b1 = apply_step(b, (l, r))
            rhs = (ls, rs) if b1 == "." * 9 else (ls, b1, rs)
            prods.append(Production(b, rhs, p))
    return Grammar(prods)


@dataclass(frozen=True)
class _Tables:
    boards: tuple
    prods: torch.Tensor  # (N, M) production index, −1 pad
    left: torch.Tensor   # (N, M) o-field or −1 idle
    right: torch.Tensor  # (N, M) x-field or −1 idle
    nxt: torch.Tensor    # (N, M) next board id, −1 when cleared
    size: torch.Tensor   # (N,) number of markers
    both: torch.Tensor   # (N,) bool: holds x and o


@_per_max_markers
def tables(max_markers: int = 9) -> _Tables:
    """Lookup tables for vectorised cleaning (built once): per board its productions, the
    fields each step clears and the board it leads to (of ``cleaning_grammar(max_markers)``)."""
    g = cleaning_grammar(max_markers)
    boards = g.nonterminals
    bid = {b: i for i, b in enumerate(boards)}
    field_of = {IDLE: -1, **{s: i for i, s in enumerate(LEFT)}, **{s: i for i, s in enumerate(RIGHT)}}
    # Per production (flat, grammar order), then laid out per board by the grammar's own
    # (board, k) -> production table.
    flat = [(field_of[p.rhs[0]], field_of[p.rhs[-1]], bid[p.rhs[1]] if len(p.rhs) == 3 else -1)
            for p in g.productions]
    prods = g.index.prods
    missing = prods < 0
    left, right, nxt = (torch.tensor(col, dtype=torch.long)[prods.clamp(min=0)].masked_fill(missing, -1)
                        for col in zip(*flat))
    size = torch.tensor([9 - b.count(".") for b in boards])
    both = torch.tensor(["x" in b and "o" in b for b in boards])
    return _Tables(tuple(boards), prods, left, right, nxt, size, both)


@_per_max_markers
def _board_ids(max_markers: int = 9) -> dict:
    """``{board: row of tables()}``, built once (greedy_plan runs once per board)."""
    return {b: i for i, b in enumerate(tables(max_markers).boards)}


def greedy_plan(probs: torch.Tensor, board: str, collision_map=None,
                max_markers: int = 9) -> list[tuple[int | None, int | None]]:
    """The most probable plan from ``board`` under ``probs (P,)``: the argmax production at
    every node, as steps [(left field | None, right field | None), ...].

    With ``collision_map`` the argmax skips colliding steps (a safety layer at execution time:
    the robot knows its collision map; a non-colliding step always exists).  ``max_markers``:
    the grammar ``probs`` belongs to (:func:`cleaning_grammar`)."""
    t = tables(max_markers)
    if board == EMPTY:
        return []
    bid = _board_ids(max_markers)
    cm = None if collision_map is None else torch.as_tensor(collision_map, dtype=torch.bool)
    s = bid[board]
    steps = []
    while s >= 0:
        pr = t.prods[s]
        p = torch.where(pr >= 0, probs[pr.clamp(min=0)], torch.full(pr.shape, -1.0, dtype=DTYPE))
        if cm is not None:
            l, r = t.left[s], t.right[s]
            coll = (l >= 0) & (r >= 0) & cm[l.clamp(min=0), r.clamp(min=0)]
            p = torch.where(coll, torch.full_like(p, -1.0), p)
        j = int(p.argmax())
        l, r = int(t.left[s, j]), int(t.right[s, j])
        steps.append((None if l < 0 else l, None if r < 0 else r))
        s = int(t.nxt[s, j])
    return steps


def greedy_plans(probs: torch.Tensor, boards, collision_map=None,
                 max_markers: int = 9) -> list[list[tuple[int | None, int | None]]]:
    """:func:`greedy_plan` for many ``boards`` at once: the argmax step of every board of
    :func:`tables` is one batched argmax (the greedy choice depends on the board only, ties to the
    first production as there), then each plan follows the chosen boards' successors."""
    t = tables(max_markers)
    bid = _board_ids(max_markers)
    p = torch.where(t.prods >= 0, probs[t.prods.clamp(min=0)], torch.full(t.prods.shape, -1.0, dtype=DTYPE))
    if collision_map is not None:
        cm = torch.as_tensor(collision_map, dtype=torch.bool)
        coll = (t.left >= 0) & (t.right >= 0) & cm[t.left.clamp(min=0), t.right.clamp(min=0)]
        p = torch.where(coll, torch.full_like(p, -1.0), p)
    j = p.argmax(1, keepdim=True)
    left, right = t.left.gather(1, j)[:, 0].tolist(), t.right.gather(1, j)[:, 0].tolist()
    nxt = t.nxt.gather(1, j)[:, 0].tolist()
    out = []
    for board in boards:
        s = -1 if board == EMPTY else bid[board]
        steps = []
        while s >= 0:
            steps.append((None if left[s] < 0 else left[s], None if right[s] < 0 else right[s]))
            s = nxt[s]
        out.append(steps)
    return out


@dataclass(frozen=True)
class CleaningTask:
    """One curriculum stage: every board with ``markers`` markers of both kinds, sampled
    ``n`` times per board per iteration (the ``n`` of :meth:`rollout`)."""

    collision_map: torch.Tensor
    markers: int = 2
    collision_penalty: float = 5.0
    #: the grammar of the boards with at most this many markers (< 9: a smaller curriculum's
    #: sub-grammar, see :func:`cleaning_grammar`)
    max_markers: int = 9

    def __post_init__(self):
        if not 2 <= self.markers <= self.max_markers <= 9:
            raise DataError(f"a cleaning stage needs 2 <= markers <= max_markers <= 9, "
                            f"got markers={self.markers}, max_markers={self.max_markers}")

    @property
    def grammar(self) -> Grammar:
        return cleaning_grammar(self.max_markers)

    def start_boards(self) -> torch.Tensor:
        """The ids (in :func:`tables` order) of this stage's boards: ``markers`` markers, both kinds."""
        t = tables(self.max_markers)
        return ((t.size == self.markers) & t.both).nonzero()[:, 0]

    def rollout(self, probs: torch.Tensor, n: int, generator: torch.Generator):
        """Clean every stage board n times per trial → Rollout with derivations (K, S·n, 9),
        reward-to-go credit, per-board groups and stats ``steps``, ``collisions``."""
        from pgm.models.task import Rollout

        t = tables(self.max_markers)
        cmap = torch.as_tensor(self.collision_map, dtype=torch.bool)
        K = probs.shape[0]
        starts = self.start_boards().repeat(n)
        S = starts.numel()
        B = K * S
        trial = torch.arange(K).repeat_interleave(S)
        state = starts.repeat(K)
        L = 9
        der = torch.full((B, L), -1, dtype=torch.long)
        grp = torch.zeros((B, L), dtype=torch.long)
        cost = torch.zeros((B, L), dtype=DTYPE)
        active = torch.ones(B, dtype=torch.bool)
        for step in range(L):
            idx = active.nonzero()[:, 0]
            if idx.numel() == 0:
                break
            s = state[idx]
            pr = t.prods[s]
            p = probs[trial[idx, None], pr.clamp(min=0)]
            p = torch.where(pr >= 0, p, torch.zeros_like(p))
            j = torch.multinomial(p, 1, generator=generator)[:, 0]
            ar = torch.arange(idx.numel())
            der[idx, step] = pr[ar, j]
            grp[idx, step] = s
            l, r = t.left[s, j], t.right[s, j]
            coll = (l >= 0) & (r >= 0) & cmap[l.clamp(min=0), r.clamp(min=0)]
            cost[idx, step] = 1.0 + self.collision_penalty * coll.to(DTYPE)
            nx = t.nxt[s, j]
            state[idx] = nx
            active[idx[nx < 0]] = False
        to_go = -torch.flip(torch.cumsum(torch.flip(cost, [1]), 1), [1])  # reward-to-go per node
        ret = to_go[:, 0]
        steps = (der >= 0).sum(-1).to(DTYPE)
        colls = ((cost > 1.0).sum(-1)).to(DTYPE)
        shape = (K, S)
        stats = {"steps": steps.reshape(shape), "collisions": colls.reshape(shape)}
        return Rollout(der.reshape(K, S, L), ret.reshape(shape), stats,
                       groups=grp.reshape(K, S, L), credit=to_go.reshape(K, S, L))
