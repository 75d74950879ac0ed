"""Typed configs: every stage config read from TOML/JSON is checked field by field against its annotations.

One mechanism for all stages: :func:`check_fields` walks a dict (a file's table) against a config
dataclass's annotated field types (``typing.get_type_hints``) and returns the keyword arguments to
build it, converted where the type says so (an integer for a ``float``, a list for a ``tuple``, a
table for a nested config).  A value of the wrong type, or a key the class has no field for, is a
``ValueError`` of one line naming the file, the key and what was expected::

    run.toml: [fit] iters: expected an integer, got 'many'
    run.toml: [render] march.step: expected a number, got 'fine'

Types understood: ``bool``, ``int`` (not a bool; an integral float such as ``3.0`` is taken as 3),
``float`` (any non-bool number, stored as float), ``str``, ``typing.Literal`` choices, ``X | None``,
``list[X]``, ``tuple[X, ...]`` / ``tuple[X, Y]``, ``dict`` and nested config dataclasses (a table, or an
instance when built in code).  Anything else (arrays, callables) is passed through unchecked.
Ranges (``iters >= 1``, one of the backends) stay in each config's own ``validate`` / ``__post_init__``,
which now always compare values of the right type.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing

__all__ = ["check_fields", "check_value", "from_dict"]

_NONE = type(None)


@functools.lru_cache(maxsize=None)
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _unknown(where: str, prefix: str, bad: list[str], cls) -> ValueError:
    what = f"unknown option {bad[0]!r}" if len(bad) == 1 else f"unknown options {bad}"
    known = ", ".join(f.name for f in dataclasses.fields(cls))
    return ValueError(f"{where}: {prefix}{what} (the options of {cls.__name__} are: {known})")


def check_fields(cls, d, where: str = "config", prefix: str = "") -> dict:
    """Keyword arguments for ``cls(**kwargs)`` from ``d`` (a file's table or flags), checked and converted.

    Args:
        cls: a config dataclass.
        d: ``{field name: value}``, a subset of ``cls``'s fields.
        where: what the values came from, first in every message (a file name, ``"config"``).
        prefix: put before each key in messages (``"[fit] "`` for a table, ``"field."`` when nested).

    Raises:
        ValueError: ``d`` is not a table, has a key ``cls`` lacks, or a value of the wrong type;
            one line, e.g. ``"run.toml: [fit] iters: expected an integer, got 'many'"``.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: {prefix.strip() or cls.__name__}: expected a table of {cls.__name__} options, "
                         f"got {_show(d)}")
    names = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(str(k) for k in d if k not in names)
    if bad:
        raise _unknown(where, prefix, bad, cls)
    hints = _hints(cls)
    return {k: check_value(hints[k], v, where, f"{prefix}{k}") for k, v in d.items()}


def from_dict(cls, d, where: str = "config", prefix: str = ""):
    """``cls`` built from ``d`` after :func:`check_fields` (the class's own checks then run as usual)."""
    return cls(**check_fields(cls, d, where, prefix))


def _show(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _describe(tp) -> str:
    """What a type asks for, in words (for messages)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        parts = [_describe(a) for a in args if a is not _NONE]
        return " or ".join(parts) + (" (or nothing)" if _NONE in args else "")
    if origin is list or tp is list:
        return f"a list of {_plural(args[0])}" if args else "a list"
    if origin is tuple or tp is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})" if args else "a list"
    if origin is dict or tp is dict:
        return "a table"
    if dataclasses.is_dataclass(tp):
        return f"a table of {tp.__name__} options"
    return getattr(tp, "__name__", str(tp))


def _plural(tp) -> str:
    return {int: "integers", float: "numbers", str: "strings", bool: "true/false values"}.get(tp, _describe(tp))


def check_value(tp, v, where: str, key: str):
    """``v`` checked against the annotation ``tp`` and converted (module docstring); ValueError naming ``key``."""
    def fail():
        return ValueError(f"{where}: {key}: expected {_describe(tp)}, got {_show(v)}")

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        if not isinstance(v, bool):
            raise fail()
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not v.is_integer()):
            raise fail()
        return int(v)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise fail()
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise fail()
        return v
    if origin is typing.Literal:
        if not any(type(v) is type(a) and v == a for a in args):
            raise fail()
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and _NONE in args:
            return None
        rest = [a for a in args if a is not _NONE]
        if len(rest) == 1:  # X | None: X's own message (a nested table's names its key)
            return check_value(rest[0], v, where, key)
        for a in rest:
            try:
                return check_value(a, v, where, key)
            except ValueError:
                continue
        raise fail()
    if origin is list or tp is list:
        if not isinstance(v, (list, tuple)):
            raise fail()
        return [check_value(args[0], x, where, f"{key}[{i}]") for i, x in enumerate(v)] if args else list(v)
    if origin is tuple or tp is tuple:
        if not isinstance(v, (list, tuple)):
            raise fail()
        if not args:
            return tuple(v)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(check_value(args[0], x, where, f"{key}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise fail()
        return tuple(check_value(a, x, where, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, v)))
    if origin is dict or tp is dict:
        if not isinstance(v, dict):
            raise fail()
        return v
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(v, tp):
            return v
        if not isinstance(v, dict):
            raise fail()
        return from_dict(tp, v, where, f"{key}.")
    return v  # arrays, callables, paths: not a config value read from a file
