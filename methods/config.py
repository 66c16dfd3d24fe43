"""Typed ``--set key=value`` overrides for dataclass configs.

Keys may be dotted to reach nested dataclasses (``model.context=20``). Values are parsed to the
field's type; unknown keys are answered with the closest names; all before any work starts.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing

from tasks.errors import BenchError, unknown_choice


def _parse(text: str, annotation, key: str):
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        annotation = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    try:
        if annotation is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if annotation is int:
            value = float(text)  # accept 1e5
            if value != int(value):
                raise ValueError
            return int(value)
        if annotation is float:
            return float(text)
        if annotation is str:
            return text
        if origin in (tuple, list):
            items = json.loads(text) if text.startswith("[") else [t for t in text.split(",") if t]
            item_type = args[0] if args else str
            parsed = [_parse(str(i), item_type, key) for i in items]
            return tuple(parsed) if origin is tuple else parsed
    except (ValueError, json.JSONDecodeError):
        pass
    else:
        raise BenchError(f"--set {key}: unsupported field type {annotation}")
    name = getattr(annotation, "__name__", str(annotation))
    raise BenchError(f"--set {key}={text}: expected {name}")


def apply_overrides(config, overrides: list[str]):
    """Return a copy of dataclass ``config`` with ``key=value`` overrides applied (validated)."""
    for item in overrides or []:
        if "=" not in item:
            raise BenchError(f"--set expects key=value, got {item!r}")
        key, text = (part.strip() for part in item.split("=", 1))
        valid = _all_keys(config)
        if key not in valid:
            sections = {k.rsplit(".", 1)[0] for k in valid if "." in k}
            if key in sections:
                raise BenchError(f"--set {key}: is a section; set one of its keys, e.g. {key}.<key>")
            raise unknown_choice("config key", key, valid)
        config = _set(config, key.split("."), text, key)
    return config


def _set(config, path: list[str], text: str, full_key: str):
    name = path[0]
    if len(path) > 1:
        value = _set(getattr(config, name), path[1:], text, full_key)
    else:
        value = _parse(text, typing.get_type_hints(type(config))[name], full_key)
    try:
        return dataclasses.replace(config, **{name: value})
    except (ValueError, TypeError) as error:
        raise BenchError(f"--set {full_key}={text}: {error}") from None


def _all_keys(config, prefix: str = "") -> list[str]:
    keys = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            keys += _all_keys(value, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))
