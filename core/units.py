"""Unit conversions and physical constants. SI inside the project; these convert at its edges."""

from __future__ import annotations

from typing import Final

#: International knot (1852 m per hour) in m/s: 70 kt = 36.011 m/s.
KT_TO_M_S: Final = 1852.0 / 3600.0
#: International foot in metres.
FT_TO_M: Final = 0.3048
#: Feet per minute in m/s: 500 ft/min = 2.54 m/s.
FPM_TO_M_S: Final = FT_TO_M / 60.0
#: Standard gravity, m/s^2.
G_M_S2: Final = 9.81
