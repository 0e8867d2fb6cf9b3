"""Typed profile sections from YAML mappings, with errors that name the key.

Every configuration section of the SITL is a frozen dataclass. :func:`build` turns the
mapping read from YAML into it, checking types, ranges (``field(metadata=check(...))``),
unknown keys and missing keys, and raises :class:`ProfileError` naming the dotted key path
(``sitl.vehicle.mass_kg``) and the reason. Nothing is silently defaulted that the dataclass
does not give a default for.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class ProfileError(ValueError):
    """A profile value is missing, unknown, of the wrong type or out of range."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"profile key '{key}': {reason}")
        self.key = key
        self.reason = reason


def check(predicate: Callable[[Any], bool], why: str) -> dict[str, Any]:
    """Field metadata: ``field(metadata=check(lambda v: v > 0, "must be > 0"))``."""
    return {"check": (predicate, why)}


def positive() -> dict[str, Any]:
    return check(lambda v: v > 0, "must be > 0")


def non_negative() -> dict[str, Any]:
    return check(lambda v: v >= 0, "must be >= 0")


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        kinds = [arg for arg in args if arg is not type(None)]
        if len(kinds) == 1:
            # ``X | None``: X's own error, which names the key inside a section
            return _convert(kinds[0], value, path)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except ProfileError as exc:
                errors.append(exc.reason)
        raise ProfileError(path, "; ".join(errors) or "no matching type")
    if origin is typing.Literal:
        if value not in args:
            raise ProfileError(path, f"must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ProfileError(path, f"must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, _join(path, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ProfileError(path, f"must have {len(args)} entries, got {len(value)}")
        return tuple(
            _convert(a, v, _join(path, i)) for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ProfileError(path, f"must be a mapping, got {type(value).__name__}")
        return {str(k): _convert(args[1], v, _join(path, str(k))) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ProfileError(path, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(path, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProfileError(path, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ProfileError(path, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ProfileError(path, f"must be a string, got {value!r}")
        return value
    raise TypeError(f"schema type {tp!r} at {path} is not supported")


def build(cls: type[T], data: Any, path: str = "") -> T:
    """Build dataclass ``cls`` from a YAML mapping; raise :class:`ProfileError` on bad input."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ProfileError(path or "<root>", f"must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        raise ProfileError(
            _join(path, unknown[0]), f"unknown key (expected one of: {', '.join(sorted(fields))})"
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(path, name)
        if name not in data:
            no_default = (
                f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            )
            if no_default:
                raise ProfileError(key, "missing")
            continue
        value = _convert(hints[name], data[name], key)
        if "check" in f.metadata and value is not None:
            predicate, why = f.metadata["check"]
            if not predicate(value):
                raise ProfileError(key, f"{why}, got {value!r}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ProfileError as exc:
        if path and not exc.key.startswith(path):
            raise ProfileError(_join(path, exc.key), exc.reason) from None
        raise
