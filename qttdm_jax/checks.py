"""Checks of values where they enter (the config, `make_train`), all failing with one message:
`invalid <name>=<value>: accepted values are <what>`. Code behind these entry points trusts its
arguments and checks only shapes, at trace time.
"""

from __future__ import annotations

import dataclasses
import decimal
import functools
import math
import typing
from typing import Any, Iterable, NoReturn

# Named ranges for `section`: a test, and the accepted values with {} standing for the type's name.
RANGES = {
    "positive": (lambda v: v > 0, "{} > 0"),
    "nonneg": (lambda v: v >= 0, "{} >= 0"),
    "prob": (lambda v: 0 <= v < 1, "{} in [0, 1)"),
    "unit": (lambda v: 0 <= v <= 1, "{} in [0, 1]"),
    "fraction": (lambda v: 0 < v <= 1, "{} in (0, 1]"),
}
TYPES = {  # annotation -> (test, name of its values)
    bool: (lambda v: isinstance(v, bool), "true or false"),
    int: (lambda v: is_int(v), "integers"),
    # inf passes every range test but breaks what it sizes (updates per step, learning rates)
    float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
            "finite numbers"),
    str: (lambda v: isinstance(v, str), "strings"),
}


def fail(name: str, value: Any, accepted: str) -> NoReturn:
    raise ValueError(f"invalid {name}={value!r}: accepted values are {accepted}")


def require(ok: bool, name: str, value: Any, accepted: str) -> None:
    if not ok:
        fail(name, value, accepted)


def shape(name: str, x: Any, expected: tuple) -> None:
    """Raise ValueError unless `x.shape == expected` (a trace-time check)."""
    if tuple(x.shape) != tuple(expected):
        raise ValueError(f"invalid {name} shape {tuple(x.shape)}: expected {tuple(expected)}")


def is_int(v: Any) -> bool:
    """A Python int that is not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


_SUFFIXES = {"k": 3, "m": 6}  # "500k", "1M": how budgets are written in RL papers


def parse_int(text: str) -> int:
    """The integer a text names: "500000", in exponent form "5e5", or with a k or M suffix "500k",
    "1.5M" (exactly: not through a float, which rounds past 2**53); ValueError for anything
    else, "1.5" and "inf" included."""
    t = text.strip()
    power = _SUFFIXES.get(t[-1:].lower(), 0)
    try:
        d = decimal.Decimal(t[:-1] if power else t)
    except decimal.InvalidOperation:
        raise ValueError(f"not an integer: {text!r}") from None
    if d.is_finite():  # the suffix moves the exponent: exact, where scaleb rounds to 28 digits
        sign, digits, exp = d.as_tuple()
        d = decimal.Decimal((sign, digits, exp + power))
    # adjusted() is the power of ten: "1e999999999" would take minutes to build as an int
    if not d.is_finite() or d.adjusted() > 100 or d != d.to_integral_value():
        raise ValueError(f"not an integer: {text!r}")
    return int(d)


def choice(name: str, value: Any, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    require(value in choices, name, value, "one of " + ", ".join(choices))


# The resolved field annotations of a class (strings under postponed evaluation), once a class.
type_hints = functools.cache(typing.get_type_hints)


def optional_type(tp: Any) -> tuple[Any, bool]:
    """(X, True) for an annotation `X | None`, (tp, False) otherwise."""
    args = typing.get_args(tp)
    if type(None) not in args:
        return tp, False
    (inner,) = [a for a in args if a is not type(None)]
    return inner, True


def section(obj: Any, prefix: str, choices: dict[str, Iterable[str]] | None = None,
            **ranges: str) -> None:
    """Check every field of the dataclass `obj` against its annotation (int, float, bool, str or
    X | None), `choices` (field -> accepted strings) and `ranges` (a name of `RANGES` -> the
    space-separated fields in it); errors name the field as `<prefix>.<field>`."""
    choices = choices or {}
    in_range = {n: RANGES[r] for r, names in ranges.items() for n in names.split()}
    hints = type_hints(type(obj))
    for f in dataclasses.fields(obj):
        name, v = f"{prefix}.{f.name}", getattr(obj, f.name)
        if f.name in choices:
            choice(name, v, choices[f.name])
            continue
        tp, optional = optional_type(hints[f.name])
        if optional and v is None:
            continue
        is_type, noun = TYPES[tp]
        test, accepted = in_range.get(f.name, (None, "{}"))
        ok = is_type(v) and (test is None or test(v))
        require(ok, name, v, accepted.format(noun) + (" or None" if optional else ""))
