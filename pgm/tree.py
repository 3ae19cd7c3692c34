"""Parse trees.

A :class:`Tree` is an immutable node: a nonterminal ``label`` and a tuple of ``children``, each
either another :class:`Tree` or a terminal (a plain ``str``).  The production used at a node is
``(label, tuple(child labels))``.  Trees print in bracket notation, ``(START (A a (A a b) b))``,
and convert to and from nested JSON lists ``["START", ["A", "a", "b"]]`` and ``nltk.Tree``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Iterator, Union

from .errors import DataError

Child = Union["Tree", str]

_PLAIN = re.compile(r"^[^\s()'\"]+$")


def _quote(symbol: str) -> str:
    return symbol if _PLAIN.match(symbol) else "'" + symbol.replace("'", "\\'") + "'"


@dataclass(frozen=True)
class Tree:
    label: str
    children: tuple[Child, ...]

    def __post_init__(self):
        if not isinstance(self.children, tuple):
            object.__setattr__(self, "children", tuple(self.children))
        if not self.children:
            raise DataError(f"tree node {self.label!r} has no children (epsilon productions are not supported)")

    # -- structure -------------------------------------------------------------------------
    @staticmethod
    def child_label(child: Child) -> str:
        return child.label if isinstance(child, Tree) else child

    @property
    def rhs(self) -> tuple[str, ...]:
        return tuple(self.child_label(c) for c in self.children)

    @property
    def production(self) -> tuple[str, tuple[str, ...]]:
        return self.label, self.rhs

    def productions(self) -> Iterator[tuple[str, tuple[str, ...]]]:
        """Productions in pre-order (the order a top-down derivation applies them)."""
        stack: list[Tree] = [self]
        while stack:
            node = stack.pop()
            yield node.production
            stack.extend(c for c in reversed(node.children) if isinstance(c, Tree))

    def subtrees(self) -> Iterator[tuple[tuple[int, ...], "Tree"]]:
        """``(path, node)`` pairs in pre-order; a path is the tuple of child indices from the root."""
        stack: list[tuple[tuple[int, ...], Tree]] = [((), self)]
        while stack:
            path, node = stack.pop()
            yield path, node
            for i in reversed(range(len(node.children))):
                c = node.children[i]
                if isinstance(c, Tree):
                    stack.append((path + (i,), c))

    def leaves(self) -> tuple[str, ...]:
        out: list[str] = []
        stack: list[Child] = [self]
        while stack:
            node = stack.pop()
            if isinstance(node, Tree):
                stack.extend(reversed(node.children))
            else:
                out.append(node)
        return tuple(out)

    @property
    def height(self) -> int:
        return 1 + max((c.height for c in self.children if isinstance(c, Tree)), default=0)

    def __len__(self) -> int:
        """Number of nonterminal nodes (= number of productions applied)."""
        return sum(1 for _ in self.productions())

    def log_prob(self, grammar) -> float:
        """log π(T): the sum of log production probabilities under ``grammar`` (-inf if absent)."""
        total = 0.0
        for lhs, rhs in self.productions():
            p = grammar.prob(lhs, rhs)
            if p <= 0.0:
                return -math.inf
            total += math.log(p)
        return total

    # -- text and JSON ---------------------------------------------------------------------
    def __str__(self) -> str:
        parts = [str(c) if isinstance(c, Tree) else _quote(c) for c in self.children]
        return "(" + _quote(self.label) + " " + " ".join(parts) + ")"

    def to_json(self) -> list:
        return [self.label] + [c.to_json() if isinstance(c, Tree) else c for c in self.children]

    @classmethod
    def from_json(cls, obj) -> "Tree":
        if not isinstance(obj, list) or len(obj) < 2 or not isinstance(obj[0], str):
            raise DataError(f"not a JSON tree: {obj!r}")
        kids = tuple(cls.from_json(c) if isinstance(c, list) else c for c in obj[1:])
        for k in kids:
            if not isinstance(k, (Tree, str)):
                raise DataError(f"not a JSON tree leaf: {k!r}")
        return cls(obj[0], kids)

    @classmethod
    def from_string(cls, text: str) -> "Tree":
        """Read bracket notation, e.g. ``(START (A a b))``; terminals may be quoted."""
        tokens = re.findall(r"\(|\)|'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"|[^\s()]+", text)
        pos = 0

        def atom(tok: str) -> str:
            if tok[0] in "'\"":
                return tok[1:-1].replace("\\" + tok[0], tok[0])
            return tok

        def node() -> Tree:
            nonlocal pos
            if pos >= len(tokens) or tokens[pos] != "(":
                raise DataError(f"malformed tree {text!r}: expected '(' at token {pos}")
            pos += 1
            if pos >= len(tokens) or tokens[pos] in "()":
                raise DataError(f"malformed tree {text!r}: missing label")
            label = atom(tokens[pos])
            pos += 1
            kids: list[Child] = []
            while pos < len(tokens) and tokens[pos] != ")":
                kids.append(node() if tokens[pos] == "(" else atom(tokens[pos]))
                if not isinstance(kids[-1], Tree):
                    pos += 1
            if pos >= len(tokens):
                raise DataError(f"malformed tree {text!r}: unbalanced parentheses")
            pos += 1
            return cls(label, tuple(kids))

        tree = node()
        if pos != len(tokens):
            raise DataError(f"malformed tree {text!r}: trailing tokens")
        return tree

    def to_nltk(self):
        import nltk

        return nltk.Tree(self.label, [c.to_nltk() if isinstance(c, Tree) else c for c in self.children])

    @classmethod
    def from_nltk(cls, t) -> "Tree":
        return cls(str(t.label()), tuple(cls.from_nltk(c) if hasattr(c, "label") else str(c) for c in t))
