"""Shared helpers for the frozen config dataclasses (env, td3, run)."""

import dataclasses
from typing import Any, Mapping


def strict_from_dict(cls, values: Mapping[str, Any]):
    """`cls(**values)`, with a clear ValueError for a non-mapping or an unknown key."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{cls.__name__}.from_dict needs a mapping, got {type(values).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys: {sorted(known)}")
    return cls(**values)


def check_fields(config, rules: Mapping[str, tuple]) -> None:
    """Validates and normalises the fields of a frozen dataclass in place (__post_init__).

    `rules`: field -> (type, check, what a valid value is). An int is accepted for a
    float field and stored as a float, a list for a tuple field (of ints) and stored as a
    tuple; a bool is never an int or float. A bad value is a ValueError naming the field.
    """
    cls = type(config).__name__
    for name, (kind, ok, meaning) in rules.items():
        value = getattr(config, name)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if kind is tuple and isinstance(value, list):
            value = tuple(value)
        object.__setattr__(config, name, value)
        typed = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
        if kind is tuple:
            typed = typed and all(isinstance(w, int) and not isinstance(w, bool) for w in value)
        if not typed or not ok(value):
            raise ValueError(f"{cls}.{name} must be {meaning}, got {value!r}")
