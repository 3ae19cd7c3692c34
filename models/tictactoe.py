"""The tic-tac-toe grammar of §5.2.2 and its learning task.

One nonterminal per board where x moves (named by its board string, the empty board is the
start symbol); terminals ``'0'..'8'`` for the nine fields and ``m`` (transposition) / ``r``
(90° rotation).  A canonical board (the smallest of its 8 symmetric images) has one production
per empty field; any other board has the single production ``word C [1.0]`` — the shortest
transformation word taking it to its canonical board C, then C.  A move is one tree; the field
terminal is chosen in C's frame and maps back through the inverse transformations
(:func:`sim.tictactoe.decode`).  Only canonical boards carry free parameters (338 of 2423).

A path τ is one game against the opponent of :mod:`sim.tictactoe`; its trees are the x moves and
its return (6 − |τ|)·w (§5.2.2).  :class:`TicTacToeTask` plays K × n games at once from lookup
tables (board ids, transitions, the opponent's distributions), so sampling costs a few tensor ops
per move.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch

from pgm.grammar import Grammar, Production

DTYPE = torch.float64
FIELDS = tuple(str(i) for i in range(9))


@lru_cache(maxsize=1)
def tictactoe_grammar() -> Grammar:
    """The §5.2.2 grammar with uniform probabilities over the empty fields of canonical boards."""
    from pgm.sim.tictactoe import canonical, empty_fields, x_states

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
    from pgm.sim.tictactoe import canonical, opponent, place, winner, x_states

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
        """board → 9 field probabilities under ``probs (P,)`` (for :mod:`sim.tictactoe`'s exact
        evaluation)."""
        t = tables()
        fp = field_probs(probs.to(DTYPE)).tolist()
        sid = {b: i for i, b in enumerate(t.boards)}
        return lambda board: fp[sid[board]]
