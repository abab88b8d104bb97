"""The JSON form of a frozen-dataclass tree, and back: what the manifest shows of a run's summaries.

``to_json`` turns a tree (e.g. ``harness.stages.identify.IdentifySummary``) into dicts, lists
and scalars; ``from_json`` rebuilds it from the type hints (the README's extract of the default
run is read back so). A field becomes the key of its name, a tuple a list, a ``None`` field
is left out. A field's ``JSON_FORM`` metadata (``dataclasses.field(metadata={JSON_FORM: ...})``)
changes its form: ``INLINE`` merges a nested dataclass's keys into its parent's, ``KEYED``
shows a tuple of records as ``{first field: the other fields}`` (the other field's value
alone if there is only one). Saving the same trees to ``.npz`` is ``harness.io.codec``'s,
which shares the type-hint helpers here.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import types
import typing
from collections.abc import Mapping

import numpy as np

#: Leaf types stored (``harness.io.codec``) and read back (``from_json``) as one value.
SCALARS = (bool, int, float, complex, str)
#: ``dataclasses.field`` metadata key of how ``to_json`` shows a field (``INLINE`` or ``KEYED``).
JSON_FORM = "json_form"
#: ``JSON_FORM``: a nested dataclass's keys join its parent's.
INLINE = "inline"
#: ``JSON_FORM``: a tuple of records shown as ``{first field: the other fields}``.
KEYED = "keyed"


class JsonFormError(ValueError):
    """A JSON object does not hold the fields of the dataclass it is read as."""


@functools.cache
def type_hints(cls: type) -> dict[str, object]:
    """The resolved type hints of dataclass ``cls`` (cached; string annotations evaluated in its module).

    Parameters
    ----------
    cls : type
        A dataclass.

    Returns
    -------
    dict of str to object
        ``{field name: type}``.
    """
    return typing.get_type_hints(cls, vars(importlib.import_module(cls.__module__)))


def strip_optional(tp: object) -> tuple[object, bool]:
    """A type without its ``None`` option, and whether it had one.

    Parameters
    ----------
    tp : object
        A type hint, e.g. ``float | None``.

    Returns
    -------
    (object, bool)
        ``(float, True)`` for ``float | None``; ``(tp, False)`` for any hint that is not
        a union of one type with ``None``.
    """
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) != len(typing.get_args(tp))
    return tp, False


def to_json(obj: object) -> object:
    """The JSON-able form of a dataclass tree (see the module docstring), e.g. a manifest summary.

    Parameters
    ----------
    obj : dataclass instance, tuple or scalar
        What to show: a dataclass becomes a dict in field order (``None`` fields left
        out, ``JSON_FORM`` metadata applied), a tuple a list, a numpy scalar a Python one.

    Returns
    -------
    object
        Dicts, lists, numbers, strings and bools that ``json.dumps`` writes as they are.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, object] = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            form = f.metadata.get(JSON_FORM)
            if value is None:
                continue
            if form == INLINE:
                out.update(to_json(value))
            elif form == KEYED:
                out[f.name] = {getattr(e, dataclasses.fields(e)[0].name): _keyed_value(e) for e in value}
            else:
                out[f.name] = to_json(value)
        return out
    if isinstance(obj, tuple):
        return [to_json(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _keyed_value(record: object) -> object:
    """A ``KEYED`` record's value: its fields after the first (the field's value alone if only one)."""
    rest = {f.name: to_json(getattr(record, f.name)) for f in dataclasses.fields(record)[1:]}
    return next(iter(rest.values())) if len(rest) == 1 else rest


def from_json(cls: type, data: Mapping[str, object]) -> object:
    """Rebuild a ``cls`` from ``to_json``'s form by the type hints (``JsonFormError`` names a missing key).

    Parameters
    ----------
    cls : type
        The dataclass to build (e.g. ``harness.stages.identify.IdentifySummary``).
    data : Mapping of str to object
        ``to_json(obj)`` of an instance of ``cls``, e.g. read back with ``json.loads``;
        a key left out reads as ``None`` where the field may be ``None``.

    Returns
    -------
    object
        An instance of ``cls``; numbers cast to their field's type, lists to tuples.
    """
    if not isinstance(data, Mapping):
        raise JsonFormError(f"{cls.__qualname__}: needs a JSON object, got {type(data).__name__}")
    hints = type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        tp, optional = strip_optional(hints[f.name])
        form = f.metadata.get(JSON_FORM)
        if form == INLINE:
            first = dataclasses.fields(tp)[0].name
            kwargs[f.name] = None if optional and first not in data else from_json(tp, data)
        elif f.name not in data:
            if not optional:
                raise JsonFormError(f"{cls.__qualname__}: missing key {f.name!r}")
            kwargs[f.name] = None
        elif form == KEYED:
            elem = typing.get_args(tp)[0]
            names = [g.name for g in dataclasses.fields(elem)]
            kwargs[f.name] = tuple(from_json(elem, {names[0]: k, **(v if len(names) > 2 else {names[1]: v})})
                                   for k, v in data[f.name].items())
        else:
            kwargs[f.name] = _from_json_value(tp, data[f.name])
    return cls(**kwargs)


def _from_json_value(tp: object, value: object) -> object:
    tp, _ = strip_optional(tp)
    if value is None:
        return None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_json(tp, value)
    if typing.get_origin(tp) is tuple:
        return tuple(_from_json_value(typing.get_args(tp)[0], v) for v in value)
    return tp(value) if tp in SCALARS else value
