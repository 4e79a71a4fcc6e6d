"""Shared helper for the frozen config dataclasses (env, run)."""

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
