"""Typed reading of one TOML table: every key checked, every error naming the key path and the file."""
from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping
from typing import Any

from ..errors import ConfigError

_REQUIRED = object()

#: what each kind of value is called in an error message
KINDS = {
    "number": "a number", "int": "an integer", "str": "a string", "bool": "true or false",
    "numbers": "a list of numbers", "ints": "a list of integers", "matrix": "a list of lists of numbers",
    "strs": "a list of strings", "table": "a table", "tables": "an array of tables",
}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def convert(value: Any, kind: str) -> Any:
    """``value`` as ``kind`` (numbers become floats, lists tuples), or ``None`` if it is not one."""
    if kind == "number":
        return float(value) if _is_number(value) else None
    if kind == "int":
        return int(value) if _is_int(value) else None
    if kind == "str":
        return value if isinstance(value, str) else None
    if kind == "bool":
        return value if isinstance(value, bool) else None
    if kind in ("numbers", "ints", "strs"):
        test = {"numbers": _is_number, "ints": _is_int, "strs": lambda v: isinstance(v, str)}[kind]
        if not isinstance(value, list) or not all(test(v) for v in value):
            return None
        return tuple(float(v) if kind == "numbers" else v for v in value)
    if kind == "matrix":
        if not isinstance(value, list) or not all(isinstance(row, list) and all(_is_number(v) for v in row)
                                                  for row in value):
            return None
        return tuple(tuple(float(v) for v in row) for row in value)
    if kind == "table":
        return dict(value) if isinstance(value, dict) else None
    if kind == "tables":
        return list(value) if isinstance(value, list) and all(isinstance(v, dict) for v in value) else None
    raise ValueError(f"unknown kind {kind!r}")


def describe(value: Any) -> str:
    """``value`` as an error message shows it: its repr and its TOML type."""
    names = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}
    return f"{value!r} ({names.get(type(value), type(value).__name__)})"


class Table:
    """One TOML table at key path ``where`` of file ``source``; `take` each key, then `finish`.

    A key's kind is one of `KINDS` or a tuple of them (the first that fits wins).
    """

    def __init__(self, data: Mapping[str, Any], where: str, source: str) -> None:
        self.data, self.where, self.source = dict(data), where, source
        self.known: list[str] = []

    def path(self, key: str) -> str:
        """The dotted key path of ``key`` in this table."""
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str | None, problem: str) -> ConfigError:
        """A `ConfigError` naming the file and the key path."""
        where = self.path(key) if key is not None else (self.where or "the top level")
        return ConfigError(f"{self.source}: {where}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.data

    def take(self, key: str, kind: str | tuple[str, ...], default: Any = _REQUIRED,
             check: Callable[[Any], str | None] | None = None) -> Any:
        """The value of ``key`` as ``kind``; ``check(value)`` returns a problem or ``None``."""
        self.known.append(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self.error(key, f"missing; it must be {_kind_names(kind)}")
            return default
        raw = self.data[key]
        kinds = (kind,) if isinstance(kind, str) else kind
        for k in kinds:
            value = convert(raw, k)
            if value is not None:
                break
        else:
            raise self.error(key, f"must be {_kind_names(kind)}, got {describe(raw)}")
        if check is not None:
            problem = check(value)
            if problem:
                raise self.error(key, f"{problem}, got {raw!r}")
        return value

    def table(self, key: str, required: bool = False) -> Table | None:
        """The sub-table ``key`` (``None`` if absent and not required)."""
        value = self.take(key, "table", _REQUIRED if required else None)
        return None if value is None else Table(value, self.path(key), self.source)

    def tables(self, key: str, required: bool = False) -> list[Table]:
        """The array of tables ``key`` (``[[key]]``)."""
        values = self.take(key, "tables", _REQUIRED if required else [])
        return [Table(v, f"{self.path(key)}[{i}]", self.source) for i, v in enumerate(values)]

    def finish(self) -> None:
        """Refuse any key that no `take` asked for, suggesting the near names."""
        for key in self.data:
            if key not in self.known:
                near = difflib.get_close_matches(key, self.known, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                where = f"[{self.where}]" if self.where else "the top level"
                raise self.error(key, f"unknown key{hint}; {where} takes {', '.join(sorted(set(self.known)))}")


def _kind_names(kind: str | tuple[str, ...]) -> str:
    kinds = (kind,) if isinstance(kind, str) else kind
    return " or ".join(KINDS[k] for k in kinds)


def positive(value: Any) -> str | None:
    """A `Table.take` check: ``value > 0``."""
    return None if value > 0 else "must be > 0"


def non_negative(value: Any) -> str | None:
    """A `Table.take` check: ``value >= 0``."""
    return None if value >= 0 else "must be >= 0"


def length(n: int) -> Callable[[Any], str | None]:
    """A `Table.take` check: a list of ``n`` entries."""
    return lambda value: None if len(value) == n else f"must have {n} entries"
