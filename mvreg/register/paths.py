"""Settings addressed by dotted paths over nested frozen dataclasses (:func:`apply_settings`): what
:meth:`mvreg.register.RegisterConfig.with_settings`, registration config files and ``--set`` share. A path
into an absent optional part creates it with its defaults; a part set to ``None`` / ``"none"`` removes it;
values are coerced to the field's type (strings as a command line gives them). The ``check*`` helpers are
how the parts refuse a value, each with a message that names the setting."""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from typing import Any, Callable, Mapping


def check(ok: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``ok``: the one way a part refuses a value."""
    if not ok:
        raise ValueError(message)


def check_int(name: str, v, least: int = 1) -> None:
    check(isinstance(v, int) and not isinstance(v, bool) and v >= least,
           f"{name} must be an integer >= {least}, got {v!r}")  # fmt: skip


def check_choice(name: str, v, allowed: tuple) -> None:
    check(v in allowed, f"{name} must be one of {allowed}, got {v!r}")


def check_finite(name: str, v, least: float | None = None, what: str = "") -> None:
    ok = isinstance(v, (int, float)) and math.isfinite(v) and (least is None or v >= least)
    check(ok, f"{name} must be finite{'' if least is None else f' and >= {least:g}'}{what}, got {v!r}")


def apply_settings(part, settings: Mapping[str, Any], source: str = "settings",
                   special: Mapping[str, Callable] | None = None):
    """A copy of the frozen dataclass ``part`` with ``settings`` (``{"a.b.c": value}``) applied, every part
    rebuilt (so each checks its fields again, and the outer rules run once, after all of them).
    ``special``: fields parsed by their own function ``f(value, where)`` (e.g. a list of levels).

    Raises:
        ValueError: an unknown path (naming the valid keys there) or a value of the wrong type.
    """
    tree = _as_tree(part)
    for path, value in settings.items():
        _set_path(tree, type(part), str(path).split("."), value, f"{source}: {path}", special or {})
    return _from_tree(type(part), tree)


def _part_type(annotation) -> type | None:
    """The dataclass a field holds (``X`` or ``X | None``), or ``None`` for a plain value (or a tuple)."""
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        return annotation
    if typing.get_origin(annotation) is tuple:
        return None
    for arg in typing.get_args(annotation):
        if isinstance(arg, type) and dataclasses.is_dataclass(arg):
            return arg
    return None


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls, globalns=vars(sys.modules[cls.__module__]))


def _optional(annotation) -> bool:
    return type(None) in typing.get_args(annotation) or (
        isinstance(annotation, types.UnionType) and type(None) in annotation.__args__
    )


def _as_tree(part) -> dict[str, Any]:
    """A part as a dict of its fields, nested parts as dicts (``None`` stays ``None``)."""
    out = {}
    for f in dataclasses.fields(part):
        v = getattr(part, f.name)
        out[f.name] = _as_tree(v) if dataclasses.is_dataclass(v) else v
    return out


def _from_tree(cls, tree: dict[str, Any]):
    hints = _hints(cls)
    kw = {}
    for name, v in tree.items():
        sub = _part_type(hints[name])
        kw[name] = _from_tree(sub, v) if sub is not None and isinstance(v, dict) else v
    return cls(**kw)


def _set_path(tree: dict, cls, keys: list[str], value, where: str, special) -> None:
    hints = _hints(cls)
    key = keys[0]
    if key not in hints:
        raise ValueError(f"{where}: unknown key {key!r}; valid keys here: {', '.join(hints)}")
    if key in special and len(keys) == 1:
        tree[key] = special[key](value, where)
        return
    sub = _part_type(hints[key])
    if len(keys) > 1:
        if sub is None:
            raise ValueError(f"{where}: {key!r} is a value, not a part with keys")
        if tree.get(key) is None:  # entering an absent stage creates it with its defaults
            tree[key] = _as_tree(sub())
        _set_path(tree[key], sub, keys[1:], value, where, special)
        return
    if sub is not None:
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            if not _optional(hints[key]):
                raise ValueError(f"{where}: {key} is not optional")
            tree[key] = None
        elif isinstance(value, Mapping):
            tree[key] = tree.get(key) or _as_tree(sub())
            for k, v in value.items():
                _set_path(tree[key], sub, [k], v, f"{where}.{k}", special)
        else:
            raise ValueError(f"{where}: {key} is a part: give its keys ({key}.KEY=VALUE) or none")
        return
    tree[key] = _coerce(value, tree.get(key), hints[key], where)


def _coerce(value, current, annotation, where: str):
    """A value read from a file or the command line as the field's type (bool, int, float, str, tuple)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):  # X | None: the X
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    kind = typing.get_origin(annotation) or annotation
    try:
        if kind is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                return value.lower() in ("true", "1", "yes", "on")
            raise ValueError
        if kind is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if kind is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if kind is tuple:
            items = value.split(",") if isinstance(value, str) else list(value)
            return tuple(float(x) for x in items)
        if kind is str:
            if not isinstance(value, str):
                raise ValueError
            return value
    except (TypeError, ValueError):
        pass
    raise ValueError(f"{where} must be {getattr(kind, '__name__', kind)}, got {value!r}")
