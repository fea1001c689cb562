"""Strict dict -> dataclass parsing, shared by scene files and run configs.

``dataclass_from_dict(cls, data, where)`` builds a (frozen) dataclass from a mapping read from JSON,
TOML or YAML: unknown keys, missing required keys and values of the wrong type are errors that name
the file (``where``) and the dotted key path. Supported field types: ``int``, ``float`` (ints
accepted), ``bool``, ``str``, ``Literal[...]``, ``X | None``, unions of dataclasses (the first that
parses wins, so give each a ``Literal`` discriminator such as ``kind``), ``tuple[X, ...]``, fixed
tuples, ``list[X]``, ``dict[str, X]`` and nested dataclasses.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal

from pipeline.core.errors import ConfigError


def _strip_optional(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args
    return [tp]


def _convert(tp, value: Any, path: str, where: str, error: type[Exception]):
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise error(
                f"{where}: {path} must be one of {list(typing.get_args(tp))}, got {value!r}"
            )
        return value
    options = _strip_optional(tp)
    if len(options) > 1 or (options and options[0] is not tp):
        if value is None:
            return None
        last: Exception | None = None
        for opt in options:
            try:
                return _convert(opt, value, path, where, error)
            except error as e:
                last = e
        raise last  # type: ignore[misc]
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise error(f"{where}: {path} must be a table/mapping, got {type(value).__name__}")
        return dataclass_from_dict(tp, value, where, path, error)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise error(f"{where}: {path} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(
                _convert(args[0], v, f"{path}[{i}]", where, error) for i, v in enumerate(value)
            )
        if len(value) != len(args):
            raise error(f"{where}: {path} must have {len(args)} entries, got {len(value)}")
        return tuple(
            _convert(a, v, f"{path}[{i}]", where, error)
            for i, (a, v) in enumerate(zip(args, value))
        )
    if origin is list:
        (et,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise error(f"{where}: {path} must be a list, got {value!r}")
        return [_convert(et, v, f"{path}[{i}]", where, error) for i, v in enumerate(value)]
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if not isinstance(value, dict):
            raise error(f"{where}: {path} must be a table/mapping")
        return {str(k): _convert(vt, v, f"{path}.{k}", where, error) for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise error(f"{where}: {path} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(f"{where}: {path} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise error(f"{where}: {path} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise error(f"{where}: {path} must be a string, got {value!r}")
        return value
    raise error(f"{where}: {path}: unsupported type {tp}")


def dataclass_from_dict(
    cls, data: dict, where: str = "<dict>", path: str = "", error: type[Exception] = ConfigError
):
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{path}." if path else ""
        raise error(
            f"{where}: unknown key(s) {[prefix + u for u in unknown]} "
            f"(allowed in {path or 'the top level'}: {sorted(names)})"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(
                hints[f.name], data[f.name], f"{path}.{f.name}" if path else f.name, where, error
            )
        elif f.default is dataclasses.MISSING and (
            f.default_factory is dataclasses.MISSING  # type: ignore[misc]
        ):
            raise error(f"{where}: missing required key {path + '.' if path else ''}{f.name!r}")
    return cls(**kwargs)
