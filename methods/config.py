"""Typed ``--set key=value`` overrides for dataclass configs.

Keys may be dotted to reach nested dataclasses (``model.context=20``). Values are parsed to the
field's type; unknown keys are answered with the closest names; all before any work starts.
"""

from __future__ import annotations

import dataclasses
import inspect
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
            in_a_section = [k for k in valid if k.rsplit(".", 1)[-1] == key]  # sigma -> method.sigma
            if in_a_section:
                raise BenchError(f"unknown config key {key!r}; did you mean {' or '.join(map(repr, in_a_section))}?")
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


def field_help(cls) -> dict[str, str]:
    """{field: help} from the ``Args:`` blocks of a dataclass's docstrings (its bases' too;
    ``a / b: text`` names two)."""
    helps: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass) and klass.__doc__:
            helps.update(_args_block(klass.__doc__))
    return helps


def _args_block(doc: str) -> dict[str, str]:
    doc = inspect.cleandoc(doc)
    lines = doc.split("Args:", 1)[1].splitlines() if "Args:" in doc else []
    helps: dict[str, str] = {}
    names: list[str] = []
    for line in lines:
        head, sep, text = line.strip().partition(": ")
        candidates = [n.strip() for n in head.split("/")]
        if sep and all(n.isidentifier() for n in candidates) and not line.startswith("        "):
            names = candidates
            for name in names:
                helps[name] = text.strip()
        elif names and line.strip():
            for name in names:
                helps[name] += " " + line.strip()
    return helps


def describe(config, profiled, prefix: str = "") -> list[dict]:
    """Every ``--set`` key of ``config`` with its type, default, the value ``profiled`` (the same
    config after a profile and overrides) gives it, and its help text."""
    rows = []
    helps = field_help(type(config))
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value, chosen = getattr(config, f.name), getattr(profiled, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(value, chosen, prefix + f.name + ".")
            continue
        hint = hints[f.name]
        rows.append({"key": prefix + f.name, "type": getattr(hint, "__name__", str(hint)).replace("typing.", ""),
                     "default": value, "value": chosen, "help": helps.get(f.name, "")})
    return rows
