"""pgm.history: the one per-iteration history shape (records, columns, JSON form)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from pgm.grammar import Grammar
from pgm.history import History, Record


def test_record_is_an_immutable_mapping_with_attributes():
    r = Record({"step": 1, "op": "merge"}, accepted=True)
    assert r.step == r["step"] == 1 and r.accepted is True and dict(r) == {"step": 1, "op": "merge", "accepted": True}
    with pytest.raises(AttributeError):
        r.step = 2
    with pytest.raises(AttributeError, match="no figure 'missing'"):
        r.missing
    assert r.replace(step=2).step == 2 and r.step == 1


def test_history_records_columns_and_final():
    h = History([{"return": [1.0, 2.0], "params": [0.5]}, {"return": [3.0, 4.0], "params": [0.6]}],
                final={"params": [0.7]})
    assert len(h) == 2 and h[1]["return"] == [3.0, 4.0] and h[-1].params == [0.6]
    assert h["return"] == [[1.0, 2.0], [3.0, 4.0]]
    assert h["params"] == [[0.5], [0.6], [0.7]]  # the final state ends the column
    assert h.keys() == ["return", "params"] and "return" in h and "other" not in h
    assert dict(h) == h.as_columns() == {**h} == {"return": h["return"], "params": h["params"]}
    assert isinstance(h[:1], History) and len(h[:1]) == 1
    assert [r["return"][0] for r in h] == [1.0, 3.0]
    with pytest.raises(KeyError, match="no figure 'x'"):
        h["x"]
    with pytest.raises(AttributeError):
        h.records = ()
    assert History() == History() and len(History()) == 0 and History().as_columns() == {}


def test_to_dict_is_json_ready():
    g = Grammar.from_text("S -> a")
    h = History([Record(step=1, grammar=g, value=torch.tensor([1.5, 2.5]), lp=-math.inf)])
    d = h.to_dict()
    assert d == {"step": [1], "grammar": [g.to_text()], "value": [[1.5, 2.5]], "lp": [-math.inf]}
    json.dumps(d)
    from pgm.cli import dumps

    assert json.loads(dumps(h)) == json.loads(json.dumps(d, allow_nan=True).replace("-Infinity", "null"))
    assert h[0].to_dict()["grammar"] == g.to_text()
