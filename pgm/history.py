"""One shape for the per-iteration history of an iterative method.

Every fitting loop in pgm (the grammar-induction chain, the policy-gradient learners,
inside-outside, ProbS) records what happened at each iteration.  They all return a
:class:`History`: an immutable list of :class:`Record` objects, one per iteration, each an
immutable mapping from a figure's name to its value that also reads as attributes::

    h = result.history
    len(h)                       # iterations
    h[0].log_posterior           # == h[0]["log_posterior"], the first iteration's figure
    h["log_posterior"]           # the column: that figure at every iteration (a list)
    h.as_columns()               # {name: [value per iteration]}, for plots
    h.to_dict()                  # the same with JSON-ready values (grammars as text, tensors as lists)

``final`` optionally holds the state after the last iteration (e.g. the learned parameters, which
no iteration's record has yet): a column of a key that ``final`` carries ends with its value, so
that column has one entry more than there are iterations.

An integer or slice index gives records (a slice a History); a string gives a column.  A History
also offers ``keys()`` / ``items()`` over its columns, so ``dict(h)`` and ``{**h}`` give the
columns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Iterable, Iterator

__all__ = ["Record", "History"]


class Record(Mapping):
    """One iteration's figures: an immutable mapping with attribute access (``r.x == r["x"]``)."""

    __slots__ = ("_data",)

    def __init__(self, data: Mapping | Iterable = (), **figures: Any):
        d = dict(data)
        d.update(figures)
        object.__setattr__(self, "_data", d)

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "_data":
            raise AttributeError(name)
        try:
            return self._data[name]
        except KeyError:
            raise AttributeError(f"this record has no figure {name!r} (it has {', '.join(self._data)})") from None

    def __setattr__(self, name, value):
        raise AttributeError("a Record is immutable")

    __hash__ = None  # values may be lists

    def replace(self, **figures: Any) -> "Record":
        """A copy with some figures changed or added."""
        return Record(self._data, **figures)

    def to_dict(self) -> dict:
        """The figures with JSON-ready values (see :func:`jsonable`)."""
        return {k: jsonable(v) for k, v in self._data.items()}

    def __repr__(self) -> str:
        return "Record(" + ", ".join(f"{k}={v!r}" for k, v in self._data.items()) + ")"


class History(Sequence):
    """An immutable list of per-iteration :class:`Record` objects (see the module docstring).

    ``records``: mappings (turned into records), one per iteration; ``final``: an optional
    mapping of the state after the last iteration."""

    __slots__ = ("_records", "_final")

    def __init__(self, records: Iterable[Mapping] = (), final: Mapping | None = None):
        recs = tuple(r if isinstance(r, Record) else Record(r) for r in records)
        object.__setattr__(self, "_records", recs)
        object.__setattr__(self, "_final", None if final is None else
                           (final if isinstance(final, Record) else Record(final)))

    def __setattr__(self, name, value):
        raise AttributeError("a History is immutable")

    @property
    def records(self) -> tuple[Record, ...]:
        """The per-iteration records."""
        return self._records

    @property
    def final(self) -> Record | None:
        """The state after the last iteration, if the method records one."""
        return self._final

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, index):
        if isinstance(index, str):
            return self.column(index)
        if isinstance(index, slice):
            return History(self._records[index])
        return self._records[index]

    def __contains__(self, item) -> bool:
        if isinstance(item, str):
            return item in self.keys()
        return item in self._records

    def __eq__(self, other) -> bool:
        return isinstance(other, History) and self._records == other._records and self._final == other._final

    __hash__ = None

    def keys(self) -> list[str]:
        """The names of the figures, in order of first appearance (``final``'s last)."""
        out: dict[str, None] = {}
        for r in self._records:
            out.update(dict.fromkeys(r))
        if self._final is not None:
            out.update(dict.fromkeys(self._final))
        return list(out)

    def column(self, key: str) -> list:
        """The figure ``key`` at every iteration that recorded it (then ``final``'s, if any)."""
        col = [r[key] for r in self._records if key in r]
        if self._final is not None and key in self._final:
            col.append(self._final[key])
        if not col and key not in self.keys():
            raise KeyError(f"no figure {key!r} in this history (it has {', '.join(self.keys()) or 'none'})")
        return col

    def items(self):
        """``(name, column)`` pairs."""
        return [(k, self.column(k)) for k in self.keys()]

    def values(self):
        return [self.column(k) for k in self.keys()]

    def as_columns(self) -> dict[str, list]:
        """``{name: column}`` with the values as recorded (for plots)."""
        return dict(self.items())

    def to_dict(self) -> dict[str, list]:
        """The columns with JSON-ready values (grammars as text, tensors as lists)."""
        return {k: jsonable(v) for k, v in self.items()}

    def __repr__(self) -> str:
        return f"History({len(self._records)} records: {', '.join(self.keys())})"


def jsonable(value):
    """``value`` with tensors and arrays as lists, grammars as their text, records and histories
    as dicts, recursively (other values unchanged)."""
    if isinstance(value, (History, Record)):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "to_text") and callable(value.to_text):
        return value.to_text()
    if hasattr(value, "tolist") and callable(value.tolist):
        return value.tolist()
    return value
