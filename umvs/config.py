"""Configs as small frozen dataclasses: strict loading from dicts and YAML.

Every component has its own frozen dataclass; presets are named instances. A config
travels as a plain dict (YAML, MLflow params, Ray's ``train_loop_config``) and comes
back through :func:`from_dict`, which rejects unknown keys and wrong types *naming the
key*, before any worker starts.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Opt:
    ...     lr: float = 1e-3
    ...     epochs: int = 10
    >>> from_dict(Opt, {"lr": 0.01}).lr
    0.01
    >>> from_dict(Opt, {"lrr": 0.01})
    Traceback (most recent call last):
    ...
    umvs.errors.ConfigError: config field lrr: expected one of the fields epochs, lr, got 'lrr'
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, TypeVar, Union, cast, get_args, get_origin, get_type_hints

import yaml

from umvs.errors import ConfigError
from umvs.io.atomic import atomic_write_text

T = TypeVar("T")


def to_dict(config: Any) -> dict:
    """A dataclass config as a plain dict of plain values (tuples become lists)."""
    return _plain(dataclasses.asdict(config))


def from_dict(cls: type[T], data: Mapping[str, Any] | None, *, prefix: str = "", source: str | None = None) -> T:
    """Build the dataclass ``cls`` from ``data``, checking every key and type.

    Missing keys take the dataclass defaults; unknown keys and wrong types raise
    :class:`ConfigError` naming the dotted key (and ``source``, e.g. the YAML file).
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(prefix.rstrip(".") or "<root>", f"a mapping of {cls.__name__} fields", type(data).__name__, source)
    fields = {f.name: f for f in dataclasses.fields(cast(Any, cls)) if f.init}
    hints = get_type_hints(cls)
    for key in data:
        if key not in fields:
            raise ConfigError(prefix + str(key), "one of the fields " + ", ".join(sorted(fields)), repr(key), source)
    values = {name: _coerce(hints[name], data[name], prefix + name, source) for name in fields if name in data}
    try:
        return cls(**values)
    except ConfigError as exc:  # a component's own range check: its full dotted key and the file
        field = exc.field if not prefix or exc.field.startswith(prefix) else prefix + exc.field
        if field == exc.field and (exc.source or not source):
            raise
        raise ConfigError(field, exc.expected_text, exc.got, exc.source or source) from None


def replace(config: T, **changes: Any) -> T:
    """Like :func:`dataclasses.replace`, but nested dicts update nested configs and
    every value is checked as :func:`from_dict` would."""
    merged = deep_merge(to_dict(config), changes)
    return from_dict(type(config), merged)


def load_yaml(cls: type[T], path: str | os.PathLike) -> T:
    """Read ``path`` with ``yaml.safe_load`` and build ``cls`` from it."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError("<file>", "an existing YAML config file", str(path)) from None
    except yaml.YAMLError as exc:
        raise ConfigError("<file>", "valid YAML", str(exc).splitlines()[0], str(path)) from None
    return from_dict(cls, data, source=str(path))


def save_yaml(config: Any, path: str | os.PathLike) -> Path:
    """Write ``config`` as YAML (temp name, then rename) and return the path."""
    path = Path(path)
    atomic_write_text(path, yaml.safe_dump(to_dict(config), sort_keys=False))
    return path


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict → ``{"a.b": value}``, the shape MLflow params want."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


# --------------------------------------------------------------------------- helpers


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def deep_merge(base: dict, changes: Mapping[str, Any]) -> dict:
    """``base`` with ``changes`` merged in: nested mappings merge key by key, anything
    else (dataclass configs as their dicts) replaces the value."""
    out = dict(base)
    for key, value in changes.items():
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            value = to_dict(value)
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(tp: Any, value: Any, key: str, source: str | None) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        config_type = cast(type, tp)
        if dataclasses.is_dataclass(value) and isinstance(value, config_type):
            return value
        return from_dict(config_type, value, prefix=key + ".", source=source)
    if origin in (Union, types.UnionType):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(option, value, key, source)
            except ConfigError:
                continue  # the next option may fit
        raise ConfigError(key, " or ".join(_type_name(o) for o in options), repr(value), source)
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(key, "one of " + ", ".join(repr(a) for a in get_args(tp)), repr(value), source)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"a list ({_type_name(tp)})", repr(value), source)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(key, f"a list of {len(args)} items", repr(value), source)
            items = [_coerce(a, v, f"{key}[{i}]", source) for i, (a, v) in enumerate(zip(args, value))]
        else:
            item_type = args[0] if args else Any
            items = [_coerce(item_type, v, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (dict, Mapping) or tp in (dict,):
        if not isinstance(value, Mapping):
            raise ConfigError(key, "a mapping", repr(value), source)
        return dict(value)
    if tp is Any or tp is typing.Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, "true or false", repr(value), source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, "an integer", repr(value), source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, "a number", repr(value), source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, "a string", repr(value), source)
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(key, _type_name(tp), repr(value), source)
    return value
