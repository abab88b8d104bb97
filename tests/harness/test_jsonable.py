"""``harness.jsonable``: the JSON form of dataclass trees (the manifest's summaries) and its way back.

Oracles: hand-written JSON of small trees (field order, ``None`` left out, ``INLINE`` merged into
the parent, ``KEYED`` as an object), and ``from_json(to_json(x))`` equal to ``x`` field by field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from harness.jsonable import INLINE, JSON_FORM, KEYED, JsonFormError, from_json, to_json


@dataclass(frozen=True)
class _Pair:
    name: str
    rows: tuple[int, ...]


@dataclass(frozen=True)
class _Check:
    quantity: str
    plain: float
    paired: float


@dataclass(frozen=True)
class _Extra:
    start: str
    ci: tuple[float, ...]


@dataclass(frozen=True)
class _Node:
    n: int
    x: float
    pairs: tuple[_Pair, ...] = field(metadata={JSON_FORM: KEYED})
    checks: tuple[_Check, ...] = field(metadata={JSON_FORM: KEYED})
    note: str | None = None
    extra: _Extra | None = field(default=None, metadata={JSON_FORM: INLINE})


def test_json_form_of_a_tree():
    node = _Node(n=2, x=0.5, pairs=(_Pair("a", (1, 2)), _Pair("b", ())),
                 checks=(_Check("sigma_y", 0.1, np.float64(0.2)),), extra=_Extra("rest", (1.0, np.nan)))
    j = to_json(node)
    assert json.dumps(j) == ('{"n": 2, "x": 0.5, "pairs": {"a": [1, 2], "b": []}, '
                             '"checks": {"sigma_y": {"plain": 0.1, "paired": 0.2}}, "start": "rest", "ci": [1.0, NaN]}')
    back = from_json(_Node, json.loads(json.dumps(j)))
    assert back.pairs == node.pairs and back.checks == node.checks and back.note is None
    assert back.extra.start == "rest" and back.extra.ci[0] == 1.0 and np.isnan(back.extra.ci[1])
    assert isinstance(back.pairs[0].rows, tuple)


def test_none_fields_are_left_out_and_read_back_as_none():
    node = _Node(n=1, x=2.0, pairs=(), checks=(), note=None, extra=None)
    assert to_json(node) == {"n": 1, "x": 2.0, "pairs": {}, "checks": {}}
    back = from_json(_Node, {"n": 1, "x": 2, "pairs": {}, "checks": {}, "note": "hi"})
    assert back.extra is None and back.note == "hi"
    assert isinstance(back.x, float)  # an integral JSON number read as the field's type


def test_a_missing_key_is_named():
    with pytest.raises(JsonFormError, match="missing key 'x'"):
        from_json(_Node, {"n": 1, "pairs": {}, "checks": {}})
    with pytest.raises(JsonFormError, match="needs a JSON object"):
        from_json(_Node, [1, 2])
