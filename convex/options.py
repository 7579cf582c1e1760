"""Checks of option dataclasses, shared by every layer: one error line that names the option.

An option dataclass validates itself in ``__post_init__``; :func:`check_fields` states a rule
once for several of its fields, e.g. ``check_fields(self, ("dt", "v_max"), positive, "must be
> 0")`` raises ``ValueError("dt must be > 0, got 0.0")`` for the first field that breaks it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any


def positive(value: Any) -> bool:
    """``value > 0``."""
    return value > 0


def nonnegative(value: Any) -> bool:
    """``value >= 0``."""
    return value >= 0


def positive_number(value: Any) -> bool:
    """A finite ``int`` or ``float`` above 0."""
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def open_unit(value: Any) -> bool:
    """``0 < value < 1``."""
    return 0.0 < value < 1.0


def at_least_one(value: Any) -> bool:
    """``value >= 1`` (counts: iterations, resamples)."""
    return value >= 1


def check_fields(
    options: Any, names: Iterable[str], test: Callable[[Any], bool], rule: str
) -> None:
    """Raise ``ValueError(f"{name} {rule}, got {value}")`` for the first of the fields ``names``
    of ``options`` whose value fails ``test``."""
    for name in names:
        value = getattr(options, name)
        if not test(value):
            raise ValueError(f"{name} {rule}, got {value}")
