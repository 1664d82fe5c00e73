"""Floats in the JSON the program writes (every ``--json`` output, ``results.json``, the MCAP JSON messages).

Strict JSON has no infinities and no NaN. An infinity is a real answer here (the robustness of a bounded
``eventually[a,b]`` whose window lies past the end of the trace is -inf, that of ``always[a,b]`` +inf), so it is
written as the string ``"inf"`` or ``"-inf"``; NaN (no value: no rule applies, 0/0) is written as ``null``.
Readers turn both strings back into floats with :func:`from_json`.
"""

from __future__ import annotations

import math
from typing import Final

#: How +inf and -inf are written.
POSITIVE_INFINITY: Final = "inf"
NEGATIVE_INFINITY: Final = "-inf"
INFINITY_STRINGS: Final = (POSITIVE_INFINITY, NEGATIVE_INFINITY)


def to_json(value: float) -> float | str | None:
    """``value`` as strict JSON: itself when finite, "inf" / "-inf" for an infinity, None (null) for NaN."""
    if math.isfinite(value):
        return value
    if math.isnan(value):
        return None
    return POSITIVE_INFINITY if value > 0 else NEGATIVE_INFINITY


def from_json(value: object) -> float | None:
    """A number read from JSON: an int or float as a float, "inf" / "-inf" as the infinity, anything else
    (null, NaN, another string, a bool, a list) None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        v = float(value)
        return None if math.isnan(v) else v
    if value == POSITIVE_INFINITY:
        return math.inf
    if value == NEGATIVE_INFINITY:
        return -math.inf
    return None
