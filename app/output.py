"""What commands print and return: exit codes, the error sentence, and strict JSON.

Exit codes (documented in the README): 0 success (for ``fly``: the wanted goal was reached), 1 the flight ended
otherwise, 2 a usage, configuration, rules or data error, 3 the link to the vehicle (or a ground station)
failed, 4 a simulated aircraft (or a worker flying episodes) failed. Each error class of ``core.errors`` maps to
one of them.
"""

from __future__ import annotations

import json
from typing import Any, Final

from core import jsonfloat
from core.errors import ConfigError, DataError, LinkError, ProjectError, RulesError, SimulationError, WorkerError

EXIT_OK: Final = 0
EXIT_NOT_REACHED: Final = 1
EXIT_USAGE: Final = 2
EXIT_LINK: Final = 3
EXIT_SIMULATION: Final = 4
EXIT_INTERRUPTED: Final = 130

#: The exit code of each kind of error (a subclass takes its nearest listed base).
ERROR_EXIT_CODES: Final[tuple[tuple[type[BaseException], int], ...]] = (
    (LinkError, EXIT_LINK),
    (SimulationError, EXIT_SIMULATION),
    (WorkerError, EXIT_SIMULATION),
    (ConfigError, EXIT_USAGE),
    (RulesError, EXIT_USAGE),
    (DataError, EXIT_USAGE),
    (ProjectError, EXIT_USAGE),
    (OSError, EXIT_USAGE),  # a file the user named cannot be read or written
)


def exit_code_for(error: BaseException) -> int:
    """The documented exit code of ``error`` (ERROR_EXIT_CODES); TypeError for an error no command expects."""
    for kind, code in ERROR_EXIT_CODES:
        if isinstance(error, kind):
            return code
    raise TypeError(f"no exit code for {type(error).__name__}")


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Make ``o`` strict JSON: infinities as "inf" / "-inf", NaN as None (``core.jsonfloat``)."""
    if isinstance(o, float):
        return jsonfloat.to_json(o)
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if hasattr(o, "tolist"):
        return _clean(o.tolist())
    return o


def json_line(obj: Any) -> str:
    """``obj`` as one line of strict JSON (numpy values as numbers, infinities as "inf" / "-inf", NaN as null)."""
    return json.dumps(_clean(obj), default=_json_default)


def print_json(obj: Any) -> None:
    """Print ``obj`` as the last line of a command's output (``--json``)."""
    print(json_line(obj), flush=True)
