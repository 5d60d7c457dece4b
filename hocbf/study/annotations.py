"""Check a TOML value against a dataclass field's type annotation (for the ``[train]`` table)."""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

_NO = object()


def coerce(value: Any, annotation: Any) -> Any:
    """``value`` converted to fit ``annotation`` (lists to tuples, ints to floats), or `_NO`."""
    if annotation is Any or annotation is object:
        return value
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Union or origin is types.UnionType:
        for arg in args:
            out = coerce(value, arg)
            if out is not _NO:
                return out
        return _NO
    if origin is typing.Literal:
        return value if any(value == a and type(value) is type(a) for a in args) else _NO
    if annotation is type(None):
        return _NO  # TOML has no null
    if annotation is bool:
        return value if isinstance(value, bool) else _NO
    if annotation is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _NO
    if annotation is float:
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else _NO
    if annotation is str:
        return value if isinstance(value, str) else _NO
    if origin in (tuple, list, typing.Sequence) or annotation in (tuple, list):
        if not isinstance(value, list):
            return _NO
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                return _NO
            items = [coerce(v, a) for v, a in zip(value, args)]
        else:
            item = args[0] if args else Any
            items = [coerce(v, item) for v in value]
        if any(i is _NO for i in items):
            return _NO
        return list(items) if origin is list or annotation is list else tuple(items)
    if origin is dict or annotation is dict:
        return dict(value) if isinstance(value, dict) else _NO
    if isinstance(annotation, type):
        return value if isinstance(value, annotation) else _NO
    return value  # an annotation this checker does not know: let the dataclass judge


def field_types(cls: type) -> dict[str, Any]:
    """The fields of dataclass ``cls`` with their resolved annotations."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: check names only
        hints = {}
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def annotation_name(annotation: Any) -> str:
    """A readable name of an annotation for error messages."""
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def fits(value: Any, annotation: Any) -> tuple[bool, Any]:
    """Whether ``value`` fits ``annotation``, and the converted value."""
    out = coerce(value, annotation)
    return out is not _NO, out
