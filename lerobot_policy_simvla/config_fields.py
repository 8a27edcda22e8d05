"""How a config field is declared, once: its default, what it accepts, and its source or reason.

`knob(default, accepts, source)` declares a paper knob, `setting(default, accepts, why)` a field that is not
one. `accepts` is an `Accepts`: a test of the value and the words of the error message. `checks.check_config`
runs them when a config is built, tests/test_paper_contract.py reads the sources, and docs/reliability.md
lists what each field accepts (tests/test_layout.py checks it against these declarations).
"""

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Accepts:
    """What a config field accepts, declared once in its field's metadata (config_fields.knob):
    `test(value)` and the words of the error message ("expected ...")."""

    test: Callable[[object], bool]
    expected: str

    def __call__(self, value) -> bool:
        try:
            return bool(self.test(value))
        except (TypeError, ValueError):  # a value of the wrong kind (len of a float) is refused, not raised
            return False


def an_int(lo: int = 1, expected: str | None = None, optional: bool = False) -> Accepts:
    said = expected or f"{'None or ' if optional else ''}an int ≥ {lo}"
    return Accepts(lambda v: (optional and v is None) or is_int(v, lo), said)


def a_real(lo: float = 0.0, lo_open: bool = True, hi: float = math.inf, expected: str = "") -> Accepts:
    said = expected or (f"a float > {lo:g}" if lo_open else f"a float ≥ {lo:g}")
    return Accepts(lambda v: is_real(v, lo, lo_open, hi), said)


def reals(n: int, lo: float, lo_open: bool = False, hi: float = math.inf, expected: str = "") -> Accepts:
    def test(v):
        return isinstance(v, list | tuple) and len(v) == n and all(is_real(x, lo, lo_open, hi) for x in v)

    return Accepts(test, expected)


def one_of(*choices: str) -> Accepts:
    return Accepts(lambda v: v in choices, " or ".join(repr(c) for c in choices))


def optional_text(expected: str) -> Accepts:
    return Accepts(lambda v: v is None or (isinstance(v, str) and bool(v.strip())), expected)


A_FLAG = Accepts(lambda v: isinstance(v, bool), "true or false")
A_TEXT = Accepts(lambda v: isinstance(v, str) and bool(v), "a non-empty string")


def is_int(v, lo) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and lo <= v


def is_real(v, lo: float, lo_open: bool = False, hi: float = math.inf) -> bool:
    """A finite real number ≥ lo (> lo if lo_open) and < hi."""
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        return False
    return (lo < v if lo_open else lo <= v) and v < hi


def knob(default, accepts: Accepts, source: str):
    """A paper knob: its default, what it accepts, and where the default comes from."""
    return _field(default, accepts=accepts, source=source)


def redefault(config_class, name: str, default, source: str):
    """A subclass's paper knob that only changes `config_class`'s default (and cites its own source): it
    accepts what the field of `config_class` accepts, declared there once."""
    return knob(default, config_class.__dataclass_fields__[name].metadata["accepts"], source)


def setting(default, accepts: Accepts, why: str):
    """A field that is not a paper knob: its default, what it accepts, and why it exists."""
    return _field(default, accepts=accepts, why=why)


def _field(default, **metadata):
    if isinstance(default, dict | list):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=metadata)
    return field(default=default, metadata=metadata)
