"""Shared helpers for the frozen config dataclasses (env, td3, run, randomisation)."""

import dataclasses
import typing
from typing import Any, Callable, Mapping, Optional

# A field of these types needs no rule: any value of its type is valid.
_ANY_OF_TYPE = {bool: "a bool", str: "a string"}


def strict_from_dict(cls, values: Mapping[str, Any]):
    """`cls(**values)`, with a clear ValueError for a non-mapping or an unknown key."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{cls.__name__}.from_dict needs a mapping, got {type(values).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys: {sorted(known)}")
    return cls(**values)


def _checked_type(annotation) -> Optional[type]:
    """The type a field is checked against: bool, int, float, str, or tuple (for
    tuple[int, ...]); None for any other annotation (Optional[...], a bare tuple of pairs, a
    config), which the class checks itself."""
    if annotation in (bool, int, float, str):
        return annotation
    if typing.get_origin(annotation) is tuple and typing.get_args(annotation) == (int, Ellipsis):
        return tuple
    return None


def check_fields(config, rules: Optional[Mapping[str, tuple[Callable[[Any], bool], str]]] = None) -> None:
    """Validates and normalises the fields of a frozen dataclass in place (__post_init__).

    Each field annotated bool, int, float, str or tuple[int, ...] must hold that type (the
    dataclass's own annotation: `dataclasses.fields`), and pass its rule, where `rules` has
    one: field -> (check, what a valid value is); a number or tuple field must have one. An
    int is accepted for a float field and
    stored as a float, a list for a tuple field and stored as a tuple; a bool is never an
    int or float. A bad value is a ValueError naming the field.
    """
    cls = type(config).__name__
    rules = rules or {}
    checked = {f.name: kind for f in dataclasses.fields(config) if (kind := _checked_type(f.type)) is not None}
    unruled = {n for n, kind in checked.items() if kind not in _ANY_OF_TYPE} - set(rules)
    assert set(rules) <= set(checked) and not unruled, f"{cls}: rules {sorted(rules)} for fields {sorted(checked)}"
    for name, kind in checked.items():
        ok, meaning = rules.get(name, (lambda v: True, _ANY_OF_TYPE.get(kind, "")))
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
