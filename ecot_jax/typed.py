"""Typed frozen dataclasses from plain data (YAML, `--set key=value`): every value checked
against its field's type, an unknown key answered with the nearest valid one (`ecot_jax.config`
builds its Config and RunSpec with these)."""

from __future__ import annotations

import difflib
import types
import typing
from dataclasses import fields, is_dataclass, replace
from typing import Any, Optional

import yaml

from ecot_jax.errors import ConfigError




def type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        return " or ".join("None" if a is type(None) else type_name(a) for a in args)
    if origin in (tuple, list):
        args = typing.get_args(tp)
        inner = type_name(args[0]) if args else "any"
        return f"list of {inner}"
    if is_dataclass(tp):
        return f"section {tp.__name__}"
    return getattr(tp, "__name__", str(tp))


def hints(cls) -> dict:
    return typing.get_type_hints(cls)


def nearest_hint(name: str, options) -> str:
    m = difflib.get_close_matches(name, list(options), n=1, cutoff=0.0)
    return f" (nearest: {m[0]})" if m else ""


def all_keys(cls, prefix="") -> list[str]:
    out = []
    for f in fields(cls):
        tp = hints(cls)[f.name]
        k = prefix + f.name
        if is_dataclass(tp):
            out.extend(all_keys(tp, k + "."))
        else:
            out.append(k)
    return out


def unknown_key(key: str, root) -> ConfigError:
    """`key` is not a key of the dataclass `root`: name the nearest one that is."""
    keys = all_keys(root)
    m = difflib.get_close_matches(key, keys, n=1, cutoff=0.0)
    near = m[0] if m else keys[0]
    return ConfigError(f"unknown config key {key!r}; nearest valid key: {near}")


def field_type(root, path: list[str], full_key: str):
    """The type of the field at `path` (the dotted key's parts) below the dataclass `root`."""
    tp: Any = root
    for part in path:
        if not is_dataclass(tp):
            raise unknown_key(full_key, root)
        h = hints(tp)
        if part not in h:
            raise unknown_key(full_key, root)
        tp = h[part]
    if is_dataclass(tp):
        raise ConfigError(f"{full_key!r} is a section, not a value; set one of its keys, e.g. "
                          f"{full_key}.{fields(tp)[0].name}=...")
    return tp


def set_path(obj, path: list[str], value):
    if len(path) == 1:
        return replace(obj, **{path[0]: value})
    child = getattr(obj, path[0])
    return replace(obj, **{path[0]: set_path(child, path[1:], value)})


def bad_type(key: str, tp, value, raw=None) -> ConfigError:
    shown = raw if raw is not None else repr(value)
    return ConfigError(f"{key}: expected {type_name(tp)}, got {shown!r}")


def coerce(obj: Any, tp: Any, key: str, raw: Optional[str] = None, root=None) -> Any:
    """`obj` (parsed YAML, or `raw` from the command line) as a value of type `tp`, or a
    ConfigError naming `key` and the expected type; `root`: the top dataclass, for the nearest
    valid key of an unknown one."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if obj is None or (isinstance(obj, str) and obj.lower() in ("none", "null") and type(None) in args):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(obj, a, key, raw, root)
            except ConfigError as e:
                errors.append(e)
        raise bad_type(key, tp, obj, raw)
    if origin in (tuple, list):
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        if isinstance(obj, str) and raw is not None and "," in obj:
            obj = [yaml.safe_load(p.strip()) for p in obj.split(",")]
        if not isinstance(obj, (list, tuple)):
            raise bad_type(key, tp, obj, raw)
        vals = tuple(coerce(v, inner, f"{key}[{i}]", root=root) for i, v in enumerate(obj)) if inner is not Any else tuple(obj)
        return vals if origin is tuple else list(vals)
    if tp is Any:
        return obj
    if tp is bool:
        if isinstance(obj, bool):
            return obj
        raise bad_type(key, tp, obj, raw)
    if tp is int:
        if isinstance(obj, bool) or not isinstance(obj, int):
            if isinstance(obj, float) and obj.is_integer() and raw is None:
                return int(obj)
            raise bad_type(key, tp, obj, raw)
        return obj
    if tp is float:
        if isinstance(obj, bool):
            raise bad_type(key, tp, obj, raw)
        if isinstance(obj, (int, float)):
            return float(obj)
        if isinstance(obj, str):
            try:
                return float(obj)  # yaml reads "1e-3" as a string
            except ValueError:
                pass
        raise bad_type(key, tp, obj, raw)
    if tp is str:
        if obj is None or (raw is not None and raw in ("None", "null", "~")):
            raise bad_type(key, tp, obj, raw)
        if isinstance(obj, str):
            return obj
        if raw is not None:  # command line: "--set sim.suite=123" is the string "123"
            return raw
        raise bad_type(key, tp, obj, raw)
    if is_dataclass(tp):
        if not isinstance(obj, dict):
            raise bad_type(key, tp, obj, raw)
        return from_plain(tp, obj, prefix=key + ".", root=root)
    raise ConfigError(f"{key}: unsupported field type {tp}")


def from_plain(cls, d: dict, prefix: str, root=None):
    """An instance of the dataclass `cls` from a plain dict, every value checked and coerced."""
    root = cls if root is None else root
    if not isinstance(d, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {d!r}")
    h = hints(cls)
    kwargs = {}
    for k, v in d.items():
        if k not in h:
            raise unknown_key(prefix + str(k), root)
        kwargs[k] = coerce(v, h[k], prefix + k, root=root)
    return cls(**kwargs)


def to_plain(obj):
    if is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    return obj


def deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
