"""Frozen dataclasses <-> flat ``.npz`` files: how every stage result is saved and loaded back.

A result is a tree of frozen dataclasses whose leaves are arrays, numbers, strings,
``None`` and tuples of them. ``flatten`` turns it into one ``{dotted.key: ndarray}``
dict; ``unflatten`` rebuilds it from the type hints of the dataclass, so a file needs
no pickling (``np.load(..., allow_pickle=False)`` reads every file this writes).

Layout of the keys, for a field ``f`` of a dataclass stored under prefix ``p``:

* array, number, string, ``None`` -> ``p.f`` (``None`` as the marker array ``NONE``).
* nested dataclass -> its own fields under ``p.f.``.
* tuple of dataclasses whose fields are all scalars (e.g. the LQG sweep rows) ->
  one column per field under ``p.f.<field>`` (like a table), plus ``p.f.__len__``
  (an optional column also gets ``p.f.<field>.__none__``, the mask of its ``None`` cells); any other tuple of dataclasses -> ``p.f.<i>.`` per element.
* tuple of scalars / strings -> one array ``p.f`` (and ``p.f.__len__`` for an empty one).

Every file also carries ``__type__`` (the dataclass's qualified name), checked on
load, so a file of one result cannot be read as another.

The JSON form of the same trees (manifest summaries) is ``harness.jsonable``.
"""

from __future__ import annotations

import dataclasses
import typing
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from harness.io.rundir import save_npz
from harness.jsonable import SCALARS, strip_optional, type_hints

#: Stored for a field whose value is ``None``.
NONE = np.array("__none__")
#: Key of the dataclass's qualified name.
TYPE_KEY = "__type__"
#: Suffix of the mask of ``None`` cells of an optional column.
NONE_MASK = "__none__"
#: Suffix of the element count of a stored tuple.
LEN_SUFFIX = "__len__"


class CodecError(ValueError):
    """A stored file does not hold the expected result type, or lacks a key."""


def qualified_name(cls: type) -> str:
    """The dotted name stored under ``TYPE_KEY`` and compared on load (``unflatten``).

    Parameters
    ----------
    cls : type
        The class to name, usually a result dataclass such as
        ``harness.stages.impulse.ImpulseResult``.

    Returns
    -------
    str
        ``f"{cls.__module__}.{cls.__qualname__}"``, e.g.
        ``"harness.stages.impulse.ImpulseResult"``; a nested class keeps its enclosing
        class in the name (``__qualname__``).
    """
    return f"{cls.__module__}.{cls.__qualname__}"


def _is_scalar_record(cls: type) -> bool:
    hints = type_hints(cls)
    return all(strip_optional(hints[f.name])[0] in SCALARS for f in dataclasses.fields(cls))


def flatten(obj: object, prefix: str = "") -> dict[str, np.ndarray]:
    """``{dotted key: array}`` of a frozen dataclass tree (see the module docstring).

    Parameters
    ----------
    obj : dataclass instance
        The result tree to flatten; its leaves are arrays, numbers, strings, ``None``
        and tuples of them (``TypeError`` for a class or a non-dataclass).
    prefix : str
        Key prefix including its trailing dot (``"p.f."``); ``""`` at the top, where
        the ``TYPE_KEY`` entry is added.

    Returns
    -------
    dict of str to numpy.ndarray
        ``{dotted key: array}`` with no object arrays, so ``np.savez`` stores it and
        ``np.load(..., allow_pickle=False)`` reads it back.
    """
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"flatten needs a dataclass instance, got {type(obj).__name__}")
    out: dict[str, np.ndarray] = {}
    if not prefix:
        out[TYPE_KEY] = np.array(qualified_name(type(obj)))
    hints = type_hints(type(obj))
    for f in dataclasses.fields(obj):
        _put(out, prefix + f.name, getattr(obj, f.name), hints[f.name])
    return out


def _put(out: dict[str, np.ndarray], key: str, value: object, tp: object) -> None:
    tp, _ = strip_optional(tp)
    if value is None:
        out[key] = NONE
    elif dataclasses.is_dataclass(value):
        out.update(flatten(value, key + "."))
    elif typing.get_origin(tp) is tuple:
        elem = typing.get_args(tp)[0]
        if isinstance(elem, type) and dataclasses.is_dataclass(elem):
            out[f"{key}.{LEN_SUFFIX}"] = np.array(len(value))
            if _is_scalar_record(elem):
                eh = type_hints(elem)
                for f in dataclasses.fields(elem):
                    col = [getattr(v, f.name) for v in value]
                    if strip_optional(eh[f.name])[1]:  # None cells: a mask beside a filled column
                        mask = np.array([c is None for c in col], dtype=bool)
                        fill = next((c for c in col if c is not None), 0)
                        col = [type(fill)(0) if c is None else c for c in col]
                        out[f"{key}.{f.name}.{NONE_MASK}"] = mask
                    out[f"{key}.{f.name}"] = np.array(col)
            else:
                for i, v in enumerate(value):
                    out.update(flatten(v, f"{key}.{i}."))
        else:
            out[key] = np.array(value)
            out[f"{key}.{LEN_SUFFIX}"] = np.array(len(value))
    else:
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"{key}: cannot store a value of type {type(value).__name__} without pickling")
        out[key] = arr


def unflatten(cls: type, data: Mapping[str, np.ndarray], prefix: str = "") -> object:
    """Rebuild a dataclass of type ``cls`` from ``flatten``'s dict (extra keys are ignored).

    Parameters
    ----------
    cls : type
        The dataclass to build; its type hints say how each field is decoded. At the
        top (``prefix == ""``) a stored ``TYPE_KEY`` must equal ``qualified_name(cls)``,
        else ``CodecError``.
    data : Mapping of str to numpy.ndarray
        ``{dotted key: array}`` as made by ``flatten``; an open ``numpy.lib.npyio.NpzFile``
        works. ``CodecError`` names a missing key.
    prefix : str
        Key prefix including its trailing dot; ``""`` at the top.

    Returns
    -------
    object
        An instance of ``cls`` (nested dataclasses and tuples rebuilt, arrays as
        ``numpy.ndarray``, ``None`` where the ``NONE`` marker was stored).
    """
    if not prefix and TYPE_KEY in data and str(data[TYPE_KEY]) != qualified_name(cls):
        raise CodecError(f"holds a {data[TYPE_KEY]}, not a {qualified_name(cls)}")
    hints = type_hints(cls)
    kwargs = {f.name: _get(data, prefix + f.name, hints[f.name]) for f in dataclasses.fields(cls)}
    return cls(**kwargs)


def _need(data: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    try:
        return data[key]
    except KeyError:
        raise CodecError(f"missing key {key!r}") from None


def _scalar(tp: object, a: np.ndarray) -> object:
    v = a.item() if isinstance(a, np.ndarray) else a
    return tp(v) if tp in SCALARS else v


def _get(data: Mapping[str, np.ndarray], key: str, tp: object) -> object:
    tp, optional = strip_optional(tp)
    if optional and key in data and _is_none(data[key]):
        return None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return unflatten(tp, data, key + ".")
    if typing.get_origin(tp) is tuple:
        elem = typing.get_args(tp)[0]
        if isinstance(elem, type) and dataclasses.is_dataclass(elem):
            n = int(_need(data, f"{key}.{LEN_SUFFIX}"))
            if _is_scalar_record(elem):
                eh = type_hints(elem)
                cols = {f.name: _need(data, f"{key}.{f.name}") for f in dataclasses.fields(elem)}
                masks = {k: data[f"{key}.{k}.{NONE_MASK}"] for k in cols if f"{key}.{k}.{NONE_MASK}" in data}
                return tuple(elem(**{k: None if k in masks and masks[k][i] else _scalar(strip_optional(eh[k])[0], c[i])
                                     for k, c in cols.items()}) for i in range(n))
            return tuple(unflatten(elem, data, f"{key}.{i}.") for i in range(n))
        arr = _need(data, key)
        return tuple(_scalar(elem, x) for x in arr.tolist()) if elem in SCALARS else tuple(arr.tolist())
    a = _need(data, key)
    if optional and _is_none(a):
        return None
    if tp in SCALARS:
        return _scalar(tp, a)
    return np.asarray(a)


def _is_none(a: np.ndarray) -> bool:
    return a.dtype.kind == "U" and a.shape == () and str(a) == str(NONE)


def equal(a: object, b: object) -> bool:
    """Whether two dataclass trees store exactly the same keys and values (NaN equals NaN).

    Parameters
    ----------
    a, b : dataclass instance
        The two result trees; both are compared through ``flatten``, so the stored
        type names (``TYPE_KEY``) must match as well.

    Returns
    -------
    bool
        True if both flatten to the same keys and, per key, arrays of the same shape,
        dtype and values (NaN equal to NaN in float and complex arrays).
    """
    fa, fb = flatten(a), flatten(b)
    return fa.keys() == fb.keys() and all(
        fa[k].shape == fb[k].shape and fa[k].dtype == fb[k].dtype
        and np.array_equal(fa[k], fb[k], equal_nan=fa[k].dtype.kind in "fc") for k in fa)


def save(path: Path, obj: object, *, extra: Mapping[str, np.ndarray] | None = None) -> None:
    """Write ``flatten(obj)`` (plus ``extra`` keys, e.g. convenience copies) atomically.

    Parameters
    ----------
    path : pathlib.Path
        The ``.npz`` file to write; it is written to a temporary name and renamed
        (``harness.io.rundir.save_npz``), so no half-written file appears under ``path``.
    obj : dataclass instance
        The result to store (see ``flatten``).
    extra : Mapping of str to array_like, optional
        Additional top-level arrays stored beside the fields, e.g. ``node_xy`` or
        ``sensor_names`` in ``truth.npz``; ignored by ``load``. A key that clashes with
        a stored field raises ``KeyError``. ``None`` adds nothing.
    """
    data = flatten(obj)
    if extra:
        clash = sorted(set(extra) & set(data))
        if clash:
            raise KeyError(f"extra keys {clash} clash with the stored fields")
        data.update(extra)
    save_npz(path, **data)


def load(path: Path, cls: type) -> object:
    """Read a file written by ``save`` as a ``cls``; ``CodecError`` names what is wrong.

    Parameters
    ----------
    path : pathlib.Path
        The ``.npz`` file, read with ``allow_pickle=False``.
    cls : type
        The dataclass the file must hold (its ``TYPE_KEY`` is checked); the error
        message is prefixed with ``path``.

    Returns
    -------
    object
        The rebuilt instance of ``cls`` (see ``unflatten``).
    """
    try:
        with np.load(path, allow_pickle=False) as f:
            return unflatten(cls, f)
    except CodecError as exc:
        raise CodecError(f"{path}: {exc}") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # missing, truncated, not an npz
        raise CodecError(f"{path}: cannot be read as a stored result ({type(exc).__name__}: {exc})") from None
