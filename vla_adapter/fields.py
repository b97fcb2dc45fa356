"""One place for the configs' field rules: ``Literal`` choices and ``checked`` fields, enforced by ``validate``.

    @dataclass
    class TrainConfig:
        max_steps: int = checked(300, "> 0", positive)  # optimizer steps
        mixed_precision: Literal["auto", "no", "bf16"] = "auto"

        def __post_init__(self):
            validate(self)  # cross-field rules (resume vs overwrite) follow by hand

A bad value is a one-line ``ValueError`` naming the class and the field: ``TrainConfig.max_steps must be > 0,
got 0``; ``TrainConfig.mixed_precision must be one of ('auto', 'no', 'bf16'), got 'fp16'``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, Literal, get_args, get_origin, get_type_hints

_MISSING: Any = dataclasses.MISSING


def checked(default: Any = _MISSING, rule: str = "", ok: Callable[[Any], bool] = bool, *, factory=_MISSING):
    """A dataclass field whose values must satisfy ``ok`` (said as ``rule`` in the error); ``factory`` for a
    mutable default (a list, a dict)."""
    return dataclasses.field(default=default, default_factory=factory, metadata={"rule": rule, "ok": ok})


def positive(v) -> bool:
    return v > 0


def non_negative(v) -> bool:
    return v >= 0


def at_least_one(v) -> bool:  # counts that must be >= 1 (0.5 is refused, as a count should be)
    return v >= 1


@functools.cache
def _hints(cls: type) -> dict:
    return get_type_hints(cls)  # each class's annotations resolved in its own module


def choices(cls: type, name: str) -> tuple:
    """The values a ``Literal`` field of ``cls`` allows, None left out (for help texts and CLI choices)."""
    return tuple(v for v in _literal_values(_hints(cls)[name]) or () if v is not None)


def validate(cfg) -> None:
    """Every ``Literal`` field holds one of its values and every ``checked`` field passes its rule (a field that
    a subclass redefines keeps its base's rule; a ``Literal`` annotation must be repeated)."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value, where = getattr(cfg, f.name), f"{type(cfg).__name__}.{f.name}"
        allowed = _literal_values(hints[f.name])
        if allowed is not None and value not in allowed:
            raise ValueError(f"{where} must be one of {choices(type(cfg), f.name)}, got {value!r}")
        rule = _rule(type(cfg), f.name)
        if rule is not None and not rule["ok"](value):
            raise ValueError(f"{where} must be {rule['rule']}, got {value!r}")


def field_rule(cls: type, name: str) -> str:
    """How a ``checked`` field's rule reads ('> 0'); '' for a field without one."""
    rule = _rule(cls, name)
    return rule["rule"] if rule else ""


def _rule(cls: type, name: str) -> dict | None:
    """The ``checked`` rule of field ``name``: its own, or where a subclass only changed the default
    (``num_steps: int = 1``), the nearest base class's."""
    for base in cls.__mro__:
        f = getattr(base, "__dataclass_fields__", {}).get(name)
        if f is not None and "ok" in f.metadata:
            return f.metadata
    return None


def _literal_values(hint) -> tuple | None:
    """The values of ``Literal[...]`` (with None for ``Literal[...] | None``); None for any other hint."""
    if get_origin(hint) is Literal:
        return get_args(hint)
    args = get_args(hint)
    literals = [a for a in args if get_origin(a) is Literal]
    if literals and all(get_origin(a) is Literal or a is type(None) for a in args):
        return tuple(v for a in literals for v in get_args(a)) + ((None,) if type(None) in args else ())
    return None
