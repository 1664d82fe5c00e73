"""The parameter protocol as the vehicle serves it: a table of named values, PARAM_REQUEST_LIST / _READ and
PARAM_SET answered as ArduPilot answers them (PARAM_VALUE with the value in force, unknown names unanswered).

``default_params`` is the simulated ArduPlane's table: ArduPlane's names where ArduPlane has the parameter
(AIRSPEED_MIN / _MAX / _CRUISE in m/s, ROLL_LIMIT_DEG, SYSID_THISMAV, MAV_GCS_SYSID, the GCS failsafe's FS_GCS_ENABL,
FS_LONG_TIMEOUT and FS_LONG_ACTN) plus SIM_SPEEDUP.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.airframe import CESSNA_172
from core.errors import ConfigError
from mav.messages import MAVMessage

log = logging.getLogger(__name__)

INT16: Final = mavlink.MAV_PARAM_TYPE_INT16
REAL32: Final = mavlink.MAV_PARAM_TYPE_REAL32


@dataclass
class Param:
    """A parameter: value, MAV_PARAM_TYPE, allowed range [low, high] and whether PARAM_SET may change it."""

    name: str
    value: float
    param_type: int
    low: float
    high: float
    writable: bool = True


def default_params(system_id: int, speedup: float) -> list[Param]:
    """The simulated vehicle's table: the Cessna 172's envelope (``core.airframe.CESSNA_172``) under ArduPlane's
    names. AIRSPEED_MIN / AIRSPEED_MAX (m/s) bound MAV_CMD_GUIDED_CHANGE_SPEED; SYSID_THISMAV, ROLL_LIMIT_DEG and
    SIM_SPEEDUP describe the vehicle and are read-only."""
    c172 = CESSNA_172
    return [
        Param("SYSID_THISMAV", float(system_id), INT16, 1, 255, writable=False),
        Param("MAV_GCS_SYSID", 255.0, INT16, 1, 255),
        Param("AIRSPEED_MIN", c172.airspeed_min_m_s, REAL32, 5.0, 100.0),
        Param("AIRSPEED_MAX", c172.airspeed_max_m_s, REAL32, 5.0, 100.0),
        Param("AIRSPEED_CRUISE", c172.airspeed_cruise_m_s, REAL32, 5.0, 100.0),
        Param("ROLL_LIMIT_DEG", c172.roll_limit_deg, REAL32, 0.0, 90.0, writable=False),
        # The rates an altitude change "as fast as allowed" (rate 0) is flown at, climbing and descending.
        Param("TECS_CLMB_MAX", c172.climb_max_m_s, REAL32, 0.1, 20.0),
        Param("TECS_SINK_MAX", c172.sink_max_m_s, REAL32, 0.1, 20.0),
        Param("SIM_SPEEDUP", float(speedup), REAL32, 0.0, math.inf, writable=False),
        # The ground-station heartbeat failsafe, as ArduPlane's (``mav.endpoint``): off by default, as there.
        Param("FS_GCS_ENABL", 0.0, INT16, 0, 3),
        Param("FS_LONG_TIMEOUT", 5.0, REAL32, 1.0, 300.0),
        Param("FS_LONG_ACTN", 0.0, INT16, 0, 1),
    ]


#: Pairs of parameters that must stay ordered (low < high) whatever PARAM_SET asks.
ORDERED_PAIRS: Final = (("AIRSPEED_MIN", "AIRSPEED_MAX"),)


class ParamTable:
    """Named parameters served over MAVLink; ``handle(msg, reply)`` answers the parameter messages (returns
    whether it was one) by calling ``reply`` with PARAM_VALUE messages."""

    def __init__(self, params: Sequence[Param]) -> None:
        self._params = list(params)
        self._index = {p.name: i for i, p in enumerate(self._params)}

    def __getitem__(self, name: str) -> float:
        return self._params[self._index[name]].value

    def values(self) -> dict[str, float]:
        return {p.name: p.value for p in self._params}

    def _value_msg(self, index: int) -> MAVMessage:
        p = self._params[index]
        return mavlink.MAVLink_param_value_message(p.name.encode("ascii"), p.value, p.param_type, len(self._params),
                                                   index)

    def handle(self, msg: MAVMessage, reply: Callable[[MAVMessage], None]) -> bool:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for index in range(len(self._params)):
                reply(self._value_msg(index))
        elif kind == "PARAM_REQUEST_READ":
            if msg.param_index == -1:
                found = self._index.get(msg.param_id)
            else:
                found = int(msg.param_index) if 0 <= msg.param_index < len(self._params) else None
            if found is not None:  # unknown parameters get no answer, as ArduPilot does
                reply(self._value_msg(found))
        elif kind == "PARAM_SET":
            found = self._index.get(msg.param_id)
            if found is not None:
                self._set(found, float(msg.param_value))
                # Both outcomes are answered with the value now in force, as ArduPilot does.
                reply(self._value_msg(found))
        else:
            return False
        return True

    def set(self, name: str, value: float) -> None:
        """Set ``name`` as PARAM_SET would; ConfigError for an unknown name or a value it refuses."""
        index = self._index.get(name)
        if index is None:
            raise ConfigError(f"no parameter {name!r}; the vehicle has {', '.join(self._index)}")
        if not self._set(index, float(value)):
            p = self._params[index]
            why = "read-only" if not p.writable else f"outside {p.low:g}..{p.high:g} or out of order"
            raise ConfigError(f"parameter {name} cannot be set to {value:g} ({why})")

    def _set(self, index: int, value: float) -> bool:
        p = self._params[index]
        if p.param_type != REAL32 and math.isfinite(value):
            value = float(round(value))
        ok = p.writable and math.isfinite(value) and p.low <= value <= p.high
        for low_name, high_name in ORDERED_PAIRS:
            if ok and p.name in (low_name, high_name):
                low = value if p.name == low_name else self[low_name]
                high = value if p.name == high_name else self[high_name]
                ok = low < high
        if ok:
            p.value = value
        else:
            log.info("refused PARAM_SET %s = %r", p.name, value)
        return ok
