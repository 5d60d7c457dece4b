"""Study-file errors from the schema's: the key path the user wrote, its line in the file, "did you mean"."""
from __future__ import annotations

import difflib
import re
import typing
from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ValidationError

from ..errors import ConfigError
from .schema import StudyFile, keys, type_name

Loc = tuple[str | int, ...]


def describe(value: Any) -> str:
    """``value`` as an error message shows it: its repr and its TOML type."""
    names = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}
    return f"{value!r} ({names.get(type(value), type(value).__name__)})"


def _models(annotation: Any) -> list[type[BaseModel]]:
    """The model types inside ``annotation`` (``Model | None``, ``tuple[Model, ...]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for a in typing.get_args(annotation) for m in _models(a)]


def _is_dict(annotation: Any) -> bool:
    if typing.get_origin(annotation) is dict:
        return True
    return any(_is_dict(a) for a in typing.get_args(annotation))


def resolve(loc: Loc, raw: Any) -> tuple[list[str | int], Any, type[BaseModel], Any, bool]:
    """Walk a pydantic error location: the key path the user wrote, the field's annotation (``None`` for an
    unknown key), the model holding it, the value there, and whether the path reached the field."""
    model: type[BaseModel] = StudyFile
    path: list[str | int] = []
    value: Any = raw
    annotation: Any = model
    parts = list(loc)
    while parts:
        part = parts.pop(0)
        fields = model.model_fields
        key = next((k for k, f in fields.items() if part in (k, f.alias)), None)
        if key is None:
            if isinstance(part, str) and (part in (value or {}) if isinstance(value, dict) else False):
                path.append(part)  # an unknown key, or an extra (a sweep cell's parameter)
                extra = typing.get_type_hints(model).get("__pydantic_extra__")
                return path, (typing.get_args(extra)[1] if extra else None), model, value.get(part), True
            continue  # a union member's tag: not a key
        path.append(part)
        annotation = fields[key].annotation
        value = value.get(part) if isinstance(value, dict) else None
        inner = _models(annotation)
        if _is_dict(annotation) and parts and isinstance(parts[0], str) and isinstance(value, dict) \
                and parts[0] in value:
            path.append(parts[0])  # a parameter of a params table
            args = [a for a in typing.get_args(annotation) if typing.get_origin(a) is dict] or [annotation]
            return path, typing.get_args(args[0])[1], model, value.get(parts[0]), True
        if not inner:
            return path, annotation, model, value, True
        while parts and not isinstance(parts[0], int) and parts[0] not in inner[0].model_fields \
                and not (isinstance(value, dict) and parts[0] in value):
            parts.pop(0)  # union tags before the table
        if parts and isinstance(parts[0], int) and isinstance(value, list):
            index = parts.pop(0)
            path.append(index)
            value = value[index] if index < len(value) else None
        model = inner[0]
    return path, annotation, model, value, False


def key_path(path: Sequence[str | int]) -> str:
    """``["barriers", 0, "K"]`` → ``barriers[0].K``."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def locate(text: str | None, path: Sequence[str | int]) -> int | None:
    """The 1-based line of key ``path`` in TOML ``text`` (its table's header if the key is not written)."""
    if not text:
        return None
    keys: list[tuple[str, int | None]] = []  # (name, index in its array of tables)
    for part in path:
        if isinstance(part, int) and keys:
            keys[-1] = (keys[-1][0], part)
        elif isinstance(part, str):
            keys.append((part, None))
    names = [k for k, _ in keys]
    header = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]")
    counts: dict[str, int] = {}
    best, depth, inside = None, 0, True
    for number, line in enumerate(text.splitlines(), 1):
        m = header.match(line)
        if m:
            name, array = m.group(2).replace(" ", ""), m.group(1) == "[["
            counts = {k: v for k, v in counts.items() if not k.startswith(name + ".")}
            counts[name] = counts.get(name, -1) + 1
            parts = name.split(".")
            match = names[:len(parts)] == parts and (not array or keys[len(parts) - 1][1] in (None, counts[name]))
            inside = match and len(parts) >= depth
            if inside:
                best, depth = number, len(parts)
            continue
        rest = names[depth:]
        if inside and rest and re.match(rf"^\s*{re.escape(rest[0])}\s*=", line):
            return number
    return best


def problem(error: dict[str, Any], raw: Any) -> tuple[list[str | int], str]:
    """The key path and the message of one pydantic error."""
    path, annotation, model, value, reached = resolve(error["loc"], raw)
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind == "value_error":
        message = str(ctx.get("error", error["msg"]))
        m = re.match(r"^@([\w.]+): (.*)$", message, re.S)
        if m:
            for part in m.group(1).split("."):
                path.append(part)
            message = m.group(2)
        return path, message
    if kind == "extra_forbidden":
        key = path[-1] if path else error["loc"][-1]
        known = list(keys(model))
        near = difflib.get_close_matches(str(key), known, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        where = f"[{key_path(path[:-1])}]" if path[:-1] else "the top level"
        return path, f"unknown key{hint}; {where} takes {', '.join(known)}"
    if kind == "missing":
        return path, f"missing; it must be {type_name(annotation)}"
    got = f", got {describe(value)}" if reached else ""
    if kind == "finite_number":
        return path, f"must be finite, got {error.get('input')!r}"
    bounds = {"greater_than": "> {gt}", "greater_than_equal": ">= {ge}", "less_than": "< {lt}",
              "less_than_equal": "<= {le}"}
    if kind in bounds:
        return path, f"must be {bounds[kind].format(**ctx)}{got}"
    if kind in ("too_short", "too_long") and isinstance(value, (list, dict)):
        return path, f"must have at least {ctx.get('min_length', 1)} entries{got}" if kind == "too_short" \
            else f"must have at most {ctx.get('max_length')} entries{got}"
    return path, f"must be {type_name(annotation)}{got}"


#: of several errors at one key (a union's members), the one that says most
SPECIFIC = {"finite_number": 0, "value_error": 1, "greater_than": 2, "greater_than_equal": 2, "literal_error": 3}


def config_error(exc: ValidationError, raw: Any, source: str, text: str | None, note: str = "") -> ConfigError:
    """The first problem of ``exc`` as a `ConfigError` naming ``source``, the line and the key path; unknown keys
    (the key the user wrote, misspelt) come first, so a misspelt required key is not reported as missing."""
    errors = sorted(exc.errors(include_url=False), key=lambda e: e["type"] != "extra_forbidden")
    first = resolve(errors[0]["loc"], raw)[0]
    same = [e for e in errors if resolve(e["loc"], raw)[0] == first]
    path, message = problem(min(same, key=lambda e: SPECIFIC.get(e["type"], 9)), raw)
    return located(source, text, path, message, note)


def located(source: str, text: str | None, path: Sequence[str | int], message: str, note: str = "") -> ConfigError:
    """A `ConfigError` ``FILE:LINE NOTE: key.path: message``."""
    return ConfigError(f"{at(source, text, path)}{note}: {key_path(path) or 'the top level'}: {message}")


def at(source: str, text: str | None, path: Sequence[str | int]) -> str:
    """``FILE:LINE`` of key ``path`` (``FILE`` where the line is not known)."""
    line = locate(text, path)
    return f"{source}:{line}" if line is not None else source
