"""How the report writes a number: ``digits`` significant digits, ``n/a`` where there is none.

A metric can be missing (``None``: a roll-out set without the quantity) or undefined (``nan``,
``inf``: a ratio over a zero standard error); the report's sentences and tables write both as
``n/a`` and every other value in the ``g`` format with ``digits`` significant digits.
"""

from __future__ import annotations

import math


def fmt(value: float | None, digits: int = 3) -> str:
    """``value`` with ``digits`` significant digits (``g`` format); ``"n/a"`` for ``None``, nan
    and infinities."""
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"
