"""Every topic of a flight recording: its name, its schema (JSON Schema, draft 2020-12) and message builders.

Messages are JSON (``message_encoding`` "json"), schemas are JSON Schema (``schema_encoding`` "jsonschema"), so
Foxglove and any MCAP tool can decode them without project code. Every message carries ``sim_time_s``; the MCAP
log time is that simulation time in nanoseconds (``sim_time_ns``), the publish time the wall clock.

Numbers that can be infinite or not a number are ``number | null | "inf" | "-inf"`` (``_FLOAT``): the recorder
writes an infinity as the string "inf" or "-inf" and NaN as null (``core.jsonfloat``), and the reader turns the
strings back into floats wherever a topic's schema allows them (``decode``). Lists indexed by primitive have A
entries (A = the library's primitive count, 30 for the paper's library); the schemas do not fix A so that another
library records unchanged.

Adding a topic is one more ``Topic`` in ``TOPICS`` and, if wanted, a builder; the recorder and the reader
handle every topic in that tuple.

Foxglove views (``FOXGLOVE_TOPICS``) are protobuf channels of Foxglove's well-known schemas in the same file:
``/map/position`` (foxglove.LocationFix), ``/scene/tree`` and ``/scene/regions`` (foxglove.SceneUpdate, in the
``RUNWAY_FRAME``), ``/tf`` (foxglove.FrameTransform, runway frame in the ``MAP_FRAME``), ``/flight/log``
(foxglove.Log), and the other traffic as ``/map/traffic`` (foxglove.LocationFix per aircraft) and
``/scene/traffic`` (foxglove.SceneUpdate). ``logs.foxglove`` builds their messages; the recorder writes them
when its views are enabled.

The configuration is MCAP metadata named ``CONFIG_METADATA`` ("config"), a string -> string map made by
``flatten_metadata``: nested mappings (and dataclasses) become dotted keys ("search.c1"); a string value is kept
as is; every other value (number, bool, None, list) is its JSON text ("200", "true", "null", "[1, 2]").
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, cast

import numpy as np
from numpy.typing import ArrayLike

from core import jsonfloat
from core.airfield import course_to_bearing_deg
from core.kinematic import X, Y, Z
from core.traffic import TrafficState
from planner.flight import EVENT_KINDS

if TYPE_CHECKING:
    from planner.search import SearchResult, TreeSnapshot

JSON_SCHEMA_DIALECT: Final = "https://json-schema.org/draft/2020-12/schema"
CONFIG_METADATA: Final = "config"



@dataclass(frozen=True)
class Topic:
    """One channel of the recording: topic name, schema name and schema (a JSON Schema document as a dict)."""

    name: str
    schema_name: str
    schema: Mapping[str, Any]
    message_encoding: str = "json"
    schema_encoding: str = "jsonschema"

    @property
    def schema_data(self) -> bytes:
        """The schema record's bytes (UTF-8 JSON)."""
        return json.dumps(self.schema, sort_keys=True).encode()


# -- schema fragments ---------------------------------------------------------------------------------------
_NUM: Final[dict[str, Any]] = {"type": "number"}
#: A float that may be infinite ("inf" / "-inf") or NaN (null).
_FLOAT: Final[dict[str, Any]] = {"anyOf": [{"type": ["number", "null"]},
                                          {"type": "string", "enum": list(jsonfloat.INFINITY_STRINGS)}]}
_INT: Final[dict[str, Any]] = {"type": "integer"}
_STR: Final[dict[str, Any]] = {"type": "string"}
_SIM_TIME: Final[dict[str, Any]] = {"type": "number", "minimum": 0, "description": "simulation time (s)"}
_STEP: Final[dict[str, Any]] = {"type": "integer", "minimum": 0, "description": "decision index, from 0"}
_POINT: Final[dict[str, Any]] = {
    "type": "array", "items": _NUM, "minItems": 3, "maxItems": 3,
    "description": "[x_m, y_m, alt_m_msl], runway frame",
}


def _array(items: Mapping[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": dict(items)}
    if description:
        out["description"] = description
    return out


def _object(schema_name: str, description: str, properties: Mapping[str, Any]) -> dict[str, Any]:
    """A closed object schema: every property required, no others allowed."""
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": schema_name,
        "description": description,
        "type": "object",
        "properties": dict(properties),
        "required": list(properties),
        "additionalProperties": False,
    }


def _described(base: Mapping[str, Any], description: str) -> dict[str, Any]:
    return {**base, "description": description}


# -- the topics ---------------------------------------------------------------------------------------------
VEHICLE_STATE: Final = Topic("/vehicle/state", "ftr.VehicleState", _object(
    "ftr.VehicleState", "One telemetry sample of the aircraft.", {
        "sim_time_s": _SIM_TIME,
        "x_m": _described(_FLOAT, "runway frame x (m), along runway 08 -> 26"),
        "y_m": _described(_FLOAT, "runway frame y (m), 90 deg left of x"),
        "alt_m_msl": _described(_FLOAT, "altitude (m MSL)"),
        "lat_deg": _FLOAT,
        "lon_deg": _FLOAT,
        "heading_deg": _described(_FLOAT, "nose heading, degrees true [0, 360)"),
        "course_deg": _described(_FLOAT, "course over ground, degrees true [0, 360)"),
        "airspeed_m_s": _FLOAT,
        "groundspeed_m_s": _FLOAT,
        "vs_m_s": _described(_FLOAT, "vertical speed (m/s), climb positive"),
        "roll_deg": _described(_FLOAT, "right wing down positive"),
        "pitch_deg": _described(_FLOAT, "nose up positive"),
        "mode": _described(_STR, "autopilot flight mode, e.g. GUIDED"),
    }))

PLANNER_DECISION: Final = Topic("/planner/decision", "ftr.PlannerDecision", _object(
    "ftr.PlannerDecision", "One decision of the tree search; lists are per primitive (A entries).", {
        "step": _STEP,
        "sim_time_s": _SIM_TIME,
        "primitive": {
            "type": "object",
            "properties": {"index": {"type": "integer", "minimum": 0}, "name": _STR},
            "required": ["index", "name"],
            "additionalProperties": False,
        },
        "visits": _array({"type": "integer", "minimum": 0}, "root visit count per primitive"),
        "q": _array(_FLOAT, "mean backed-up value per primitive"),
        "prior": _array(_FLOAT, "policy prior per primitive"),
        "h": _array(_FLOAT, "mean normalised robustness per primitive"),
        "simulations": {"type": "integer", "minimum": 0},
        "planning_wall_s": {"type": "number", "minimum": 0},
        "budget": {
            "type": "object",
            "description": "the search's bound: simulations and/or wall-clock seconds (null when unbounded)",
            "properties": {"simulations": {"type": ["integer", "null"]}, "seconds": _FLOAT},
            "required": ["simulations", "seconds"],
            "additionalProperties": False,
        },
        "planned_from": _described(_POINT, "predicted start state of the plan, [x_m, y_m, alt_m_msl]"),
        "predicted_path": _array(_POINT, "the chosen primitive's samples, [x_m, y_m, alt_m_msl] each"),
    }))

_TREE_NODE_DOC: Final = "per node (n entries, node 0 the root)"
PLANNER_TREE: Final = Topic("/planner/tree", "ftr.PlannerTree", _object(
    "ftr.PlannerTree", "The search tree of one decision (planner.search.TreeSnapshot).", {
        "step": _STEP,
        "sim_time_s": _SIM_TIME,
        "position": _array(_POINT, f"node positions {_TREE_NODE_DOC}"),
        "parent": _array(_INT, f"parent node, -1 at the root, {_TREE_NODE_DOC}"),
        "action": _array(_INT, f"primitive into the node, -1 at the root, {_TREE_NODE_DOC}"),
        "visits": _array(_INT, f"visits of the edge into the node, {_TREE_NODE_DOC}"),
        "q": _array(_FLOAT, f"value of the edge into the node, {_TREE_NODE_DOC}"),
        "prior": _array(_FLOAT, f"prior of the edge into the node, {_TREE_NODE_DOC}"),
        "h": _array(_FLOAT, f"robustness term of the edge into the node, {_TREE_NODE_DOC}"),
        "root_u": _array(_FLOAT, "selection score U per root primitive"),
        "root_visits": _array(_INT, "visits per root primitive"),
        "root_q": _array(_FLOAT, "Q per root primitive"),
        "root_h": _array(_FLOAT, "H per root primitive"),
        "root_prior": _array(_FLOAT, "prior per root primitive"),
        "root_rho": _array(_FLOAT, "raw robustness (m) per root primitive"),
    }))

RULES_ROBUSTNESS: Final = Topic("/rules/robustness", "ftr.RulesRobustness", _object(
    "ftr.RulesRobustness", "Robustness (m) of each rule, for the flown trace and each root child's trace.", {
        "step": _STEP,
        "sim_time_s": _SIM_TIME,
        "flown": {"type": "object", "additionalProperties": _FLOAT,
                  "description": "rule name -> robustness of the trace flown so far"},
        "children": {"type": "object", "additionalProperties": _array(_FLOAT),
                     "description": "rule name -> robustness per root child (A entries)"},
    }))

LINK_COMMAND: Final = Topic("/link/command", "ftr.LinkCommand", _object(
    "ftr.LinkCommand", "One command or setpoint sent to the vehicle and its acknowledgement.", {
        "sim_time_s": _SIM_TIME,
        "wall_time_s": _described(_NUM, "wall clock when sent (s since the Unix epoch)"),
        "command": _described(_STR, "MAVLink message or command name, e.g. SET_POSITION_TARGET_GLOBAL_INT"),
        "params": {"type": "object", "description": "the command's parameters, SI units named in the keys"},
        "result": _described({"type": ["string", "null"]}, "ack name, e.g. MAV_RESULT_ACCEPTED; null if none"),
        "latency_s": _described(_FLOAT, "send to ack (s); null without an ack"),
    }))

FLIGHT_EVENT: Final = Topic("/flight/event", "ftr.FlightEvent", _object(
    "ftr.FlightEvent", "Something that happened to the flight.", {
        "sim_time_s": _SIM_TIME,
        "kind": {"type": "string", "enum": list(EVENT_KINDS)},
        "detail": {"type": "object"},
        "message": _described(_STR, "one plain sentence"),
    }))

_TRAFFIC_AIRCRAFT_PROPERTIES: Final[dict[str, Any]] = {
    "icao": _described(_INT, "ICAO 24-bit address"),
    "callsign": _STR,
    "report_time_s": _described(_NUM, "when its last report arrived (vehicle clock, s)"),
    "x_m": _described(_NUM, "runway frame x (m)"),
    "y_m": _described(_NUM, "runway frame y (m)"),
    "alt_m_msl": _described(_NUM, "altitude (m MSL)"),
    "course_deg": _described(_FLOAT, "course over ground, degrees true [0, 360); null when not reported"),
    "speed_m_s": _described(_FLOAT, "ground speed (m/s); null when not reported"),
    "vs_m_s": _described(_FLOAT, "vertical speed (m/s), climb positive; null when not reported"),
}
#: One other aircraft of /traffic, as last reported.
_TRAFFIC_AIRCRAFT: Final[dict[str, Any]] = {
    "type": "object", "properties": _TRAFFIC_AIRCRAFT_PROPERTIES, "required": list(_TRAFFIC_AIRCRAFT_PROPERTIES),
    "additionalProperties": False,
}

TRAFFIC: Final = Topic("/traffic", "ftr.Traffic", _object(
    "ftr.Traffic", "The other aircraft the vehicle reports (ADSB_VEHICLE), once a second while there are any.", {
        "sim_time_s": _SIM_TIME,
        "aircraft": _array(_TRAFFIC_AIRCRAFT, "by ICAO address; empty once the last one is no longer heard"),
    }))

TOPICS: Final[tuple[Topic, ...]] = (
    VEHICLE_STATE, PLANNER_DECISION, PLANNER_TREE, RULES_ROBUSTNESS, LINK_COMMAND, FLIGHT_EVENT, TRAFFIC,
)
TOPICS_BY_NAME: Final[dict[str, Topic]] = {t.name: t for t in TOPICS}


# -- Foxglove views (protobuf, Foxglove's well-known schemas) ----------------------------------------------
#: Frame of every runway-frame scene entity: origin at the runway 08 threshold, +x toward the 26 threshold,
#: +y 90 deg left, z = altitude MSL (m).
RUNWAY_FRAME: Final = "runway"
#: East-North-Up frame at the runway 08 threshold on the ground (z = height above the field, m): the 3-D
#: panel's display frame; FOXGLOVE_TRANSFORM places the runway frame in it.
MAP_FRAME: Final = "map"


@dataclass(frozen=True)
class FoxgloveTopic:
    """A view for Foxglove: a channel of protobuf messages of one of Foxglove's well-known schemas.

    ``schema_name`` is the protobuf full name ("foxglove.LocationFix"); the message class comes from the
    maintained ``foxglove-schemas-protobuf`` package and the schema record is its FileDescriptorSet (built by
    ``mcap-protobuf-support``), so nothing here copies a definition. Builders live in ``logs.foxglove``.
    """

    name: str
    schema_name: str
    description: str = ""
    message_encoding: str = "protobuf"
    schema_encoding: str = "protobuf"

    @property
    def message_class(self) -> type[Any]:
        """The generated protobuf class, e.g. ``foxglove_schemas_protobuf.LocationFix_pb2.LocationFix``."""
        package, _, short = self.schema_name.rpartition(".")
        if package != "foxglove" or not short:
            raise ValueError(f"not a Foxglove schema name: {self.schema_name!r}")
        module = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
        return cast(type[Any], getattr(module, short))

    @property
    def schema_data(self) -> bytes:
        """The schema record's bytes: the serialised FileDescriptorSet of the message and its dependencies."""
        from mcap_protobuf.schema import build_file_descriptor_set

        return bytes(build_file_descriptor_set(self.message_class).SerializeToString())


MAP_POSITION: Final = FoxgloveTopic("/map/position", "foxglove.LocationFix",
                                    "every /vehicle/state sample with a position, for the Map panel")
SCENE_TREE: Final = FoxgloveTopic("/scene/tree", "foxglove.SceneUpdate",
                                  "each decision's search tree as lines in the runway frame, coloured by visits")
SCENE_REGIONS: Final = FoxgloveTopic("/scene/regions", "foxglove.SceneUpdate",
                                     "the rule regions as boxes and the runway, once at the start")
FOXGLOVE_TRANSFORM: Final = FoxgloveTopic("/tf", "foxglove.FrameTransform",
                                          "the runway frame in the map frame, once at the start")
FLIGHT_LOG: Final = FoxgloveTopic("/flight/log", "foxglove.Log", "every /flight/event, for the Log panel")
MAP_TRAFFIC: Final = FoxgloveTopic("/map/traffic", "foxglove.LocationFix",
                                   "every /traffic aircraft, frame_id its callsign, for the Map panel")
SCENE_TRAFFIC: Final = FoxgloveTopic("/scene/traffic", "foxglove.SceneUpdate",
                                     "the /traffic aircraft as markers in the runway frame")
FOXGLOVE_TOPICS: Final[tuple[FoxgloveTopic, ...]] = (
    MAP_POSITION, SCENE_TREE, SCENE_REGIONS, FOXGLOVE_TRANSFORM, FLIGHT_LOG, MAP_TRAFFIC, SCENE_TRAFFIC,
)
FOXGLOVE_TOPICS_BY_NAME: Final[dict[str, FoxgloveTopic]] = {t.name: t for t in FOXGLOVE_TOPICS}


def topic(name: str) -> Topic:
    """The topic called ``name``; ValueError naming the valid topics otherwise."""
    try:
        return TOPICS_BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown topic {name!r}; topics: {', '.join(TOPICS_BY_NAME)}") from None


def sim_time_ns(sim_time_s: float) -> int:
    """MCAP log time: simulation time (s, finite, >= 0) in integer nanoseconds."""
    t = float(sim_time_s)
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"simulation time must be a finite number of seconds >= 0, got {sim_time_s!r}")
    return round(t * 1e9)


# -- JSON conversion ----------------------------------------------------------------------------------------
def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: numpy arrays and scalars become lists and Python numbers, tuples lists,
    dataclasses and mappings dicts with string keys, infinities "inf" / "-inf" and NaN None. TypeError for
    anything else."""
    if isinstance(value, np.generic):  # before the Python types: np.float64 is a float, np.str_ a str
        return jsonable(value.item())
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, float):
        return jsonfloat.to_json(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON: {value!r}")


def decode(value: Any, schema: Mapping[str, Any]) -> Any:
    """A decoded JSON message (or part of one) with every "inf" / "-inf" where ``schema`` allows a ``_FLOAT``
    turned back into a float; everything else, and whatever the schema does not describe, as it is."""
    if isinstance(value, str):
        if schema.get("anyOf") == _FLOAT["anyOf"]:
            number = jsonfloat.from_json(value)
            return value if number is None else number
        return value
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        rest = schema.get("additionalProperties")
        other: Mapping[str, Any] = rest if isinstance(rest, Mapping) else {}
        return {k: decode(v, properties.get(k, other)) for k, v in value.items()}
    if isinstance(value, list):
        items = schema.get("items")
        return [decode(v, items) for v in value] if isinstance(items, Mapping) else value
    return value


def flatten_metadata(values: Mapping[str, Any] | Any, prefix: str = "") -> dict[str, str]:
    """A mapping or dataclass (possibly nested) as MCAP metadata: dotted keys, string values (see module doc)."""
    if dataclasses.is_dataclass(values) and not isinstance(values, type):
        values = {f.name: getattr(values, f.name) for f in dataclasses.fields(values)}
    if not isinstance(values, Mapping):
        raise TypeError(f"metadata must be a mapping or a dataclass, got {type(values).__name__}")
    out: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) or (dataclasses.is_dataclass(value) and not isinstance(value, type)):
            out.update(flatten_metadata(value, prefix=f"{name}."))
        elif isinstance(value, str):
            out[name] = value
        else:
            out[name] = json.dumps(jsonable(value))
    return out


# -- message builders (dicts matching the schemas; decision and robustness ones already plain JSON) ---------
def _point(p: ArrayLike) -> list[float]:
    """[x, y, alt] of a (3,) point or a (6,) state."""
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.size not in (3, 6):
        raise ValueError(f"a point needs (x, y, alt) or a 6-column state, got {a.size} values")
    return [float(a[X]), float(a[Y]), float(a[Z])]


def _path(samples: ArrayLike) -> list[list[float]]:
    """[[x, y, alt], ...] of (T, 3) points or (T, 6) states."""
    a = np.asarray(samples, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (3, 6):
        raise ValueError(f"a path needs (T, 3) points or (T, 6) states, got shape {a.shape}")
    return a[:, [X, Y, Z]].tolist()


def decision_message(step: int, sim_time_s: float, result: SearchResult, primitive_name: str,
                     planned_from: ArrayLike, predicted_path: ArrayLike) -> dict[str, Any]:
    """/planner/decision from a search result; ``planned_from`` (3,) or (6,) the predicted start state,
    ``predicted_path`` (T, 3) or (T, 6) the chosen primitive's samples."""
    cfg = result.config
    return jsonable({
        "step": int(step), "sim_time_s": float(sim_time_s),
        "primitive": {"index": int(result.action), "name": str(primitive_name)},
        "visits": result.visits, "q": result.q, "prior": result.prior, "h": result.h,
        "simulations": int(result.simulations), "planning_wall_s": float(result.elapsed_s),
        "budget": {"simulations": cfg.simulations, "seconds": cfg.budget_s},
        "planned_from": _point(planned_from), "predicted_path": _path(predicted_path),
    })


def tree_message(step: int, sim_time_s: float, snapshot: TreeSnapshot) -> dict[str, Any]:
    """/planner/tree: the snapshot's arrays plus step and simulation time."""
    return {"step": int(step), "sim_time_s": float(sim_time_s), **snapshot.to_dict()}


def robustness_message(step: int, sim_time_s: float, flown: Mapping[str, float],
                       children: Mapping[str, ArrayLike]) -> dict[str, Any]:
    """/rules/robustness: ``flown`` rule -> robustness (m) of the flown trace, ``children`` rule -> (A,)."""
    return jsonable({"step": int(step), "sim_time_s": float(sim_time_s), "flown": dict(flown),
                     "children": {k: np.asarray(v, dtype=float).reshape(-1) for k, v in children.items()}})


def command_message(sim_time_s: float, wall_time_s: float, command: str, params: Mapping[str, Any],
                    result: str | None, latency_s: float | None) -> dict[str, Any]:
    """/link/command: one command sent and its acknowledgement (``result`` None when there was none)."""
    return {"sim_time_s": float(sim_time_s), "wall_time_s": float(wall_time_s), "command": command,
            "params": dict(params), "result": result, "latency_s": latency_s}


def event_message(sim_time_s: float, kind: str, message: str,
                  detail: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """/flight/event; ``kind`` one of EVENT_KINDS."""
    if kind not in EVENT_KINDS:
        raise ValueError(f"unknown event kind {kind!r}; kinds: {', '.join(EVENT_KINDS)}")
    return {"sim_time_s": float(sim_time_s), "kind": kind, "detail": dict(detail or {}), "message": message}


def traffic_message(sim_time_s: float, aircraft: Sequence[TrafficState]) -> dict[str, Any]:
    """/traffic: the other aircraft at ``sim_time_s`` (``core.traffic.TrafficState``, runway frame)."""
    def num(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {"sim_time_s": float(sim_time_s), "aircraft": [
        {"icao": int(a.icao), "callsign": a.callsign, "report_time_s": float(a.time_s), "x_m": float(a.x_m),
         "y_m": float(a.y_m), "alt_m_msl": float(a.alt_m_msl),
         "course_deg": num(float(course_to_bearing_deg(a.course_rad))),
         "speed_m_s": num(a.speed_m_s), "vs_m_s": num(a.vs_m_s)} for a in aircraft]}


def state_message(*, sim_time_s: float, x_m: float, y_m: float, alt_m_msl: float, lat_deg: float,
                  lon_deg: float, heading_deg: float, course_deg: float, airspeed_m_s: float,
                  groundspeed_m_s: float, vs_m_s: float, roll_deg: float, pitch_deg: float,
                  mode: str) -> dict[str, Any]:
    """/vehicle/state: one telemetry sample (units in the names; angles in degrees, bearings true)."""
    return {
        "sim_time_s": float(sim_time_s), "x_m": x_m, "y_m": y_m, "alt_m_msl": alt_m_msl,
        "lat_deg": lat_deg, "lon_deg": lon_deg, "heading_deg": heading_deg, "course_deg": course_deg,
        "airspeed_m_s": airspeed_m_s, "groundspeed_m_s": groundspeed_m_s, "vs_m_s": vs_m_s,
        "roll_deg": roll_deg, "pitch_deg": pitch_deg, "mode": mode,
    }
