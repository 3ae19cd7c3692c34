"""Grammars as Pyro programs (DESIGN.md, "Grammars are programs").

:func:`grammar_program` turns a :class:`~pgm.grammar.Grammar` into a Pyro model.  Each expansion
of a nonterminal ``A`` is one site::

    pyro.sample(address, dist.Categorical(probs[A]))

whose value ``k`` picks the ``k``-th production of ``A`` (in ``grammar.rules[A]`` order).  The
address is the node's place in the tree: ``"<label>@<path>"`` with ``path`` the dot-separated
child positions from the root (positions count terminals too, as :meth:`pgm.tree.Tree.subtrees`
does).  The root is ``"START@"``, its second child ``"A@1"``, that node's first child
``"A@1.0"``.  So a trace *is* a parse tree:

* ``poutine.trace(program).get_trace()`` samples one (:func:`trace_to_tree` reads it back);
* ``poutine.condition(program, tree_to_trace_data(tree, grammar))`` scores a given tree;
* ``trace.log_prob_sum()`` is log π(T) (eq. 5.2), and with ``probs`` a tensor that requires
  grad, autograd through it gives ∇ log π(T), the score function of eq. 5.9.

Expansion is depth-first, left to right (a leftmost derivation) with an explicit stack, so deep
trees do not hit Python's recursion limit.  The depth guard: a node deeper than ``max_depth``
levels (root = 1), or a sentence longer than ``max_length`` terminals, raises
:class:`~pgm.errors.RecursionLimitError`, or with ``on_limit="truncate"`` stops the program and
returns the partial tree (unexpanded nonterminals left as leaves) with the deterministic site
``"truncated"`` set.  :func:`pgm.compiled.sample` is the vectorised twin with the same rules.
"""

from __future__ import annotations

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine

from pgm.compiled import DEFAULT_MAX_DEPTH, DEFAULT_MAX_LENGTH
from pgm.errors import DataError, RecursionLimitError
from pgm.grammar import Grammar, derivation_from_tree, production_probs, tree_from_derivation
from pgm.tree import Tree

__all__ = ["GrammarProgram", "grammar_program", "address", "trace_to_tree", "tree_to_trace_data",
           "tree_log_prob", "trace_truncated"]


def address(label: str, path: tuple[int, ...]) -> str:
    """The site name of the node ``label`` at ``path`` (child positions from the root)."""
    return f"{label}@{'.'.join(str(i) for i in path)}"


def _parse_address(name: str) -> tuple[str, tuple[int, ...]] | None:
    label, sep, path = name.rpartition("@")
    if not sep or not label:
        return None
    if not path:
        return label, ()
    parts = path.split(".")
    if not all(p.isdigit() for p in parts):
        return None
    return label, tuple(int(p) for p in parts)


class GrammarProgram:
    """The Pyro program of a grammar; calling it samples (or, under a handler, replays) a tree.

    Use :func:`grammar_program` to build one.  Attributes: ``grammar``, ``probs`` (the
    production probabilities used, float64 tensor in ``grammar.productions`` order),
    ``max_depth``, ``max_length``, ``on_limit``.
    """

    def __init__(self, grammar: Grammar, probs=None, *, max_depth: int = DEFAULT_MAX_DEPTH,
                 max_length: int = DEFAULT_MAX_LENGTH, on_limit: str = "raise"):
        if on_limit not in ("raise", "truncate"):
            raise DataError(f"on_limit must be 'raise' or 'truncate', not {on_limit!r}")
        if max_depth < 1 or max_length < 1:
            raise DataError("max_depth and max_length must be at least 1")
        self.grammar = grammar
        self.probs = production_probs(grammar, probs, normalize=False)
        self.max_depth = int(max_depth)
        self.max_length = int(max_length)
        self.on_limit = on_limit
        ix = grammar.index
        rows = {a: ix.prods[i, : int(ix.count[i])] for i, a in enumerate(grammar.nonterminals)}
        self._rule_idx = rows
        self._first = dict(zip(grammar.nonterminals, ix.first.tolist()))
        # Rows are sliced once unless gradients must flow (then per call, so that each trace
        # has its own graph back to ``probs``).
        self._rows = None if self.probs.requires_grad else {a: self.probs[idx] for a, idx in rows.items()}
        self._n_terms = ix.n_rhs_terminals.tolist()

    def _limit(self, what: str) -> None:
        if self.on_limit == "raise":
            raise RecursionLimitError(
                f"sampling exceeded {what} (the grammar may recurse forever or its trees are very "
                f"large); raise the limit or pass on_limit='truncate' to flag such samples instead")

    def __call__(self) -> Tree:
        g = self.grammar
        derivation: list[int] = []
        stack: list[tuple[str, tuple[int, ...]]] = [(g.start, ())]
        n_terms = 0
        truncated = False
        while stack:
            label, path = stack.pop()
            if len(path) + 1 > self.max_depth:
                self._limit(f"max_depth={self.max_depth}")
                truncated = True
                break
            row = self._rows[label] if self._rows is not None else self.probs[self._rule_idx[label]]
            k = pyro.sample(address(label, path), dist.Categorical(probs=row, validate_args=False),
                            infer={"pgm_grammar": g})
            i = self._first[label] + int(k)
            derivation.append(i)
            rhs = g.productions[i].rhs
            n_terms += self._n_terms[i]
            stack.extend((rhs[j], path + (j,)) for j in reversed(range(len(rhs))) if g.is_nonterminal(rhs[j]))
            if n_terms > self.max_length:
                self._limit(f"max_length={self.max_length}")
                truncated = True
                break
        if self.on_limit == "truncate":
            pyro.deterministic("truncated", torch.tensor(truncated))
        return tree_from_derivation(g, derivation, partial=truncated)

    def __repr__(self) -> str:
        return f"grammar_program({self.grammar!r}, max_depth={self.max_depth})"


def grammar_program(grammar: Grammar, max_depth: int = DEFAULT_MAX_DEPTH, *, probs=None,
                    max_length: int = DEFAULT_MAX_LENGTH, on_limit: str = "raise") -> GrammarProgram:
    """The Pyro model of ``grammar``: a callable that returns a :class:`~pgm.tree.Tree`.

    ``probs`` replaces the grammar's production probabilities (shape ``(P,)`` in
    ``grammar.productions`` order; a tensor that requires grad makes ``log_prob_sum``
    differentiable, eq. 5.9; otherwise it is read once, here); it is checked by
    :func:`pgm.grammar.production_probs` and each nonterminal's entries are normalised by
    ``Categorical``.
    See the module docstring for the site addresses and the depth guard.

    Example::

        program = grammar_program(g)
        trace = poutine.trace(program).get_trace()
        tree = trace_to_tree(trace)            # == trace.nodes["_RETURN"]["value"]
        log_pi = trace.log_prob_sum()          # log π(T), eq. 5.2
    """
    return GrammarProgram(grammar, probs, max_depth=max_depth, max_length=max_length, on_limit=on_limit)


def trace_to_tree(trace, grammar: Grammar | None = None) -> Tree:
    """Rebuild the parse tree from a trace of a grammar program (from its sample sites alone).

    ``grammar`` defaults to the one of the program that produced the trace.  A truncated
    trace gives the partial tree (unexpanded nonterminals as leaves).
    """
    nodes: dict[tuple[int, ...], tuple[str, int]] = {}
    for name, site in trace.nodes.items():
        if site.get("type") != "sample" or name == "truncated":
            continue
        parsed = _parse_address(name)
        if parsed is None:
            continue
        label, path = parsed
        nodes[path] = (label, int(site["value"]))
        if grammar is None:
            grammar = site.get("infer", {}).get("pgm_grammar")
    if grammar is None:
        raise DataError("trace_to_tree needs the grammar: pass trace_to_tree(trace, grammar)")
    if () not in nodes:
        raise DataError("the trace has no root site: it does not come from a grammar program")
    used = 0

    def build(path: tuple[int, ...]) -> Tree:
        nonlocal used
        root_label, k = nodes[path]
        rules = grammar.rules.get(root_label)
        if rules is None or not (0 <= k < len(rules)):
            raise DataError(f"site {address(root_label, path)!r} has no production {k}")
        # Iterative construction (trees can be deep).
        work: list[tuple[tuple[int, ...], bool]] = [(path, False)]
        built: dict[tuple[int, ...], Tree] = {}
        while work:
            pth, done = work.pop()
            label, kk = nodes[pth]
            rhs = grammar.rules[label][kk].rhs
            kids_paths = [pth + (j,) for j, s in enumerate(rhs) if grammar.is_nonterminal(s) and pth + (j,) in nodes]
            if not done:
                work.append((pth, True))
                work.extend((kp, False) for kp in kids_paths)
                continue
            used += 1
            children = []
            for j, s in enumerate(rhs):
                child = pth + (j,)
                if grammar.is_nonterminal(s) and child in nodes:
                    if nodes[child][0] != s:
                        raise DataError(f"site {address(nodes[child][0], child)!r} does not match {s!r}")
                    children.append(built.pop(child))
                else:
                    children.append(s)
            built[pth] = Tree(label, tuple(children))
        return built[path]

    tree = build(())
    if used != len(nodes):
        raise DataError("the trace has sites that are not part of one tree")
    return tree


def tree_to_trace_data(tree: Tree, grammar: Grammar) -> dict[str, torch.Tensor]:
    """``{address: tensor(k)}`` for every node of ``tree``, for ``poutine.condition``.

    ``k`` is the index of the node's production among ``grammar.rules[label]``.  Raises
    :class:`~pgm.errors.DataError` if the tree is not a parse tree of the grammar.
    """
    derivation_from_tree(grammar, tree)  # validates, with messages naming the problem
    data: dict[str, torch.Tensor] = {}
    for path, node in tree.subtrees():
        rules = grammar.rules[node.label]
        k = next(j for j, p in enumerate(rules) if p.rhs == node.rhs)
        data[address(node.label, path)] = torch.tensor(k)
    return data


def tree_log_prob(grammar: Grammar, tree: Tree, *, probs=None) -> torch.Tensor:
    """log π(T) of ``tree`` by conditioning the grammar program on it (eq. 5.2).

    A 0-d float64 tensor; differentiable with respect to ``probs`` when it is a tensor that
    requires grad.  ``-inf`` if the tree uses a production of probability zero.
    """
    data = tree_to_trace_data(tree, grammar)
    program = grammar_program(grammar, max_depth=max(tree.height, 1), probs=probs,
                              max_length=max(len(tree.leaves()), 1))
    trace = poutine.trace(poutine.condition(program, data=data)).get_trace()
    if trace.nodes["_RETURN"]["value"] != tree:  # pragma: no cover - guarded by the validation above
        raise DataError("the tree does not follow the grammar program")
    return trace.log_prob_sum()


def trace_truncated(trace) -> bool:
    """Whether a trace of a program built with ``on_limit="truncate"`` hit the depth guard."""
    site = trace.nodes.get("truncated")
    return bool(site["value"]) if site is not None else False

