"""The machinery of typed configuration: a field with its range (``_num``), the checks every
section gets (ranges, choices), and a dataclass built from a mapping with every key and type checked
(``_build``); errors name the key and never dump a file's contents."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import field
from typing import Literal


class ProfileError(ValueError):
    """A profile file is missing, is not valid YAML, or has a wrong key or value."""


#: Largest profile file read (bytes) and longest error message (characters).
MAX_PROFILE_BYTES = 1 << 20


MAX_MESSAGE_CHARS = 600


#: Deepest chain of ``base:`` profiles.
MAX_BASE_DEPTH = 8


def _num(default, low, high, *, above: bool = False, below: bool = False):
    """A numeric field with its valid range [low, high] (finite: every number has one); ``above`` /
    ``below``: the bound itself is excluded ((low, high] / [low, high)). The range is the field's
    only check: ``validate`` methods keep the rules between fields."""
    return field(default=default, metadata={"range": (low, high), "open": (above, below)})


def _short(value, limit: int = 32) -> str:
    """A value from a file as an error shows it: its repr() when short ('ten', 1e+20), else only
    its type and size. An error names keys; it never dumps a file's contents."""
    if isinstance(value, (str, bytes, list, dict)):
        if len(value) > limit:
            return (
                f"a {type(value).__name__} of {len(value)} items" if not isinstance(value, str) else f"a string of {len(value)} characters"
            )
    elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**limit:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else f"a {type(value).__name__} ({len(text)} characters)"


def _cap(message: str) -> str:
    return message if len(message) <= MAX_MESSAGE_CHARS else message[: MAX_MESSAGE_CHARS - 20] + " ... (cut short)"


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ProfileError(message)


def _check_ranges(section) -> None:
    """Every numeric field is finite and inside its declared range (``_num``)."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if "range" not in f.metadata:
            continue
        low, high = f.metadata["range"]
        above, below = f.metadata.get("open", (False, False))
        interval = f"{'(' if above else '['}{low}, {high}{')' if below else ']'}"
        for item in value if isinstance(value, list) else [value]:  # a list's range holds for each item
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                continue
            _check(math.isfinite(item), f"{f.name} must be finite, got {_short(item)}")
            inside = (low < item if above else low <= item) and (item < high if below else item <= high)
            _check(inside, f"{f.name} must be in {interval}, got {_short(item)}")


def _check_choices(section) -> None:
    """Every ``Literal`` field (or list of them) holds one of its choices (a section made in code
    is not coerced from YAML, so this runs at validation too)."""
    hints = typing.get_type_hints(type(section))
    for f in dataclasses.fields(section):
        annotation = hints[f.name]
        value = getattr(section, f.name)
        if typing.get_origin(annotation) is list:
            (annotation,) = typing.get_args(annotation)
            values = value
        else:
            values = [value]
        if typing.get_origin(annotation) is Literal:
            for item in values:
                _check(item in typing.get_args(annotation), _choice_message(f.name, item, annotation))


def _choice_message(name: str, value, annotation) -> str:
    return f"{name} must be one of {', '.join(map(str, typing.get_args(annotation)))}, got {_short(value)}"


def _coerce(value, annotation, where: str):
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ProfileError(f"{where}: expected a mapping, got {type(value).__name__}")
        return _build(annotation, value, where)
    if origin is list:
        (item,) = typing.get_args(annotation)
        if not isinstance(value, list):
            raise ProfileError(f"{where}: expected a list, got {type(value).__name__}")
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ProfileError(f"{where}: expected true or false, got {_short(value)}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(f"{where}: expected an integer, got {_short(value)}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"{where}: expected a number, got {_short(value)}")
        if isinstance(value, int) and abs(value) > 1e300:
            raise ProfileError(f"{where}: number out of range, got {_short(value)}")
        if not math.isfinite(value):
            raise ProfileError(f"{where}: expected a finite number, got {_short(value)}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ProfileError(f"{where}: expected a string, got {_short(value)}")
        return value
    if origin is Literal:
        if not isinstance(value, str) or value not in typing.get_args(annotation):
            raise ProfileError(f"{where}: must be one of {', '.join(map(str, typing.get_args(annotation)))}, got {_short(value)}")
        return value
    return value


def _build(cls, data: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in names]
    if unknown:
        shown = ", ".join(_short(k, 40) for k in unknown[:5]) + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else "")
        raise ProfileError(f"{where or 'top level'}: unknown key(s) {shown}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)
