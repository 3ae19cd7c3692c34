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


_CLOSE = object()


def _short(obj, limit: int = 80) -> str:
    """``repr(obj)`` cut to ``limit`` characters (error messages for huge inputs stay one line)."""
    r = repr(obj)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _quote(symbol: str) -> str:
    return symbol if _PLAIN.match(symbol) else "'" + symbol.replace("'", "\\'") + "'"


def _fold(root: "Tree", leaf, node):
    """Evaluate ``root`` bottom-up without recursion: ``leaf(str)`` for a terminal and
    ``node(tree, [values of its children])`` for a nonterminal node (post-order)."""
    stack: list = [(root, [])]
    while True:
        t, vals = stack[-1]
        i = len(vals)
        if i < len(t.children):
            c = t.children[i]
            if isinstance(c, Tree):
                stack.append((c, []))
            else:
                vals.append(leaf(c))
            continue
        stack.pop()
        v = node(t, vals)
        if not stack:
            return v
        stack[-1][1].append(v)


@dataclass(frozen=True, eq=False, repr=False)
class Tree:
    """A parse-tree node.  Every method is iterative (no recursion), so trees of any depth
    print, compare, hash and convert (a 2,000-word right-recursive parse is 2,000 levels)."""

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
        """Number of nonterminal levels (a node whose children are all terminals has height 1)."""
        return _fold(self, lambda s: 0, lambda t, hs: 1 + max(hs))

    # -- identity (iterative; the dataclass versions would recurse) -----------------------
    def __eq__(self, other) -> bool:
        if not isinstance(other, Tree):
            return NotImplemented
        stack = [(self, other)]
        while stack:
            a, b = stack.pop()
            if a is b:
                continue
            if a.label != b.label or len(a.children) != len(b.children):
                return False
            for x, y in zip(a.children, b.children):
                if isinstance(x, Tree):
                    if not isinstance(y, Tree):
                        return False
                    stack.append((x, y))
                elif isinstance(y, Tree) or x != y:
                    return False
        return True

    def __hash__(self) -> int:
        h = self.__dict__.get("_hash")
        if h is None:
            def node(t, hs):
                v = t.__dict__.get("_hash")
                if v is None:
                    v = hash((t.label, tuple(hs)))
                    object.__setattr__(t, "_hash", v)
                return v
            h = _fold(self, lambda s: hash(("", s)), node)
        return h

    def __repr__(self) -> str:
        return "Tree.from_string(" + repr(str(self)) + ")"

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
        # Pieces in order, joined once: linear in the output length at any depth.
        out: list[str] = []
        stack: list = [self]
        while stack:
            x = stack.pop()
            if x is _CLOSE:
                out.append(")")
            elif isinstance(x, Tree):
                out.append(("(" if x is self else " (") + _quote(x.label))
                stack.append(_CLOSE)
                stack.extend(reversed(x.children))
            else:
                out.append(" " + _quote(x))
        return "".join(out)

    def to_json(self) -> list:
        return _fold(self, lambda s: s, lambda t, vals: [t.label] + vals)

    @classmethod
    def from_json(cls, obj) -> "Tree":
        def check(o):
            if not isinstance(o, list) or len(o) < 2 or not isinstance(o[0], str):
                raise DataError(f"not a JSON tree: {_short(o)}")
            return o

        root = check(obj)
        stack: list = [(root, [])]
        while True:
            o, kids = stack[-1]
            i = len(kids) + 1
            if i < len(o):
                c = o[i]
                if isinstance(c, list):
                    stack.append((check(c), []))
                elif isinstance(c, str):
                    kids.append(c)
                else:
                    raise DataError(f"not a JSON tree leaf: {_short(c)}")
                continue
            stack.pop()
            t = cls(o[0], tuple(kids))
            if not stack:
                return t
            stack[-1][1].append(t)

    @classmethod
    def from_string(cls, text: str) -> "Tree":
        """Read bracket notation, e.g. ``(START (A a b))``; terminals may be quoted."""
        tokens = re.findall(r"\(|\)|'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"|[^\s()]+", text)
        pos = 0

        def atom(tok: str) -> str:
            if tok[0] in "'\"":
                return tok[1:-1].replace("\\" + tok[0], tok[0])
            return tok

        if not tokens or tokens[0] != "(":
            raise DataError(f"malformed tree {_short(text)}: expected '(' at token 0")
        stack: list[tuple[str, list]] = []
        pos = 0
        tree = None
        while pos < len(tokens):
            tok = tokens[pos]
            if tok == "(":
                if tree is not None:
                    raise DataError(f"malformed tree {_short(text)}: trailing tokens")
                pos += 1
                if pos >= len(tokens) or tokens[pos] in "()":
                    raise DataError(f"malformed tree {_short(text)}: missing label")
                stack.append((atom(tokens[pos]), []))
            elif tok == ")":
                if not stack:
                    raise DataError(f"malformed tree {_short(text)}: trailing tokens")
                label, kids = stack.pop()
                t = cls(label, tuple(kids))
                if stack:
                    stack[-1][1].append(t)
                else:
                    tree = t
            else:
                if not stack:
                    raise DataError(f"malformed tree {_short(text)}: trailing tokens")
                stack[-1][1].append(atom(tok))
            pos += 1
        if stack or tree is None:
            raise DataError(f"malformed tree {_short(text)}: unbalanced parentheses")
        return tree

    def to_nltk(self):
        import nltk

        return _fold(self, lambda s: s, lambda t, vals: nltk.Tree(t.label, vals))

    @classmethod
    def from_nltk(cls, t) -> "Tree":
        stack: list = [(t, [])]
        while True:
            o, kids = stack[-1]
            if len(kids) < len(o):
                c = o[len(kids)]
                if hasattr(c, "label"):
                    stack.append((c, []))
                else:
                    kids.append(str(c))
                continue
            stack.pop()
            out = cls(str(o.label()), tuple(kids))
            if not stack:
                return out
            stack[-1][1].append(out)
