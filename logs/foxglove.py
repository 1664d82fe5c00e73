"""Foxglove views of a flight: messages of Foxglove's well-known protobuf schemas built from the project's own.

The classes come from the maintained ``foxglove-schemas-protobuf`` package (``logs.topics.FoxgloveTopic`` names
them); nothing here redefines a schema. The recorder calls these builders when its Foxglove views are on:

- ``location_fix``: a ``/vehicle/state`` sample -> foxglove.LocationFix (``/map/position``, the Map panel);
- ``tree_update``: a ``/planner/tree`` message -> foxglove.SceneUpdate (``/scene/tree``): one entity "tree" whose
  LINE_LIST joins each node to its parent, coloured by the visits of the edge (log scale, dark blue for few,
  yellow for the most visited); each decision replaces the previous tree (same entity id);
- ``regions_update``: rule regions -> foxglove.SceneUpdate (``/scene/regions``): one translucent box per region
  (regions named by the flight's rules in colour, the others faint grey), a label above each, and the runway;
- ``map_transform``: foxglove.FrameTransform (``/tf``) placing the runway frame in the map frame;
- ``log_entry``: a ``/flight/event`` message -> foxglove.Log (``/flight/log``, the Log panel).

Frames (``logs.topics``): ``runway`` is the project's runway frame (x along runway 08 -> 26, y left, z m MSL);
``map`` is East-North-Up at the runway 08 threshold on the ground (z = height above the field), a flat-earth
frame for the 3-D panel: pick ``map`` as its display frame.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from typing import Any, Final, Protocol

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp

from core import airfield, jsonfloat, units
from logs import topics as t
from planner import flight as fl

#: KBTP runway 8/26 is 4801 ft x 100 ft; the width is only drawn (the length comes from the thresholds).
RUNWAY_WIDTH_M: Final = 100.0 * units.FT_TO_M
#: Drawn thickness of the runway slab (m).
RUNWAY_SLAB_M: Final = 1.0
#: Where a region leaves an axis unbounded, its box is drawn this far (m): x, y out to the flight boundary
#: around the field centre, altitude from the field up to this ceiling (m MSL).
DRAW_CEILING_M_MSL: Final = airfield.FIELD_ELEVATION_M + 1500.0
#: Entity ids.
TREE_ENTITY: Final = "tree"
RUNWAY_ENTITY: Final = "runway"
#: Line width of the tree (screen pixels).
TREE_LINE_PX: Final = 2.0

#: Region colours (r, g, b) for regions the flight's rules name, in order; the others are faint grey.
REGION_PALETTE: Final = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.58, 0.4, 0.74),
                          (0.84, 0.15, 0.16), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.09, 0.75, 0.81))
_ACTIVE_ALPHA: Final = 0.22
_INACTIVE_RGBA: Final = (0.55, 0.55, 0.55, 0.07)
_RUNWAY_RGBA: Final = (0.15, 0.15, 0.15, 1.0)
#: Viridis at five stops: tree edges from few visits (dark blue) to many (yellow).
_VISITS_STOPS: Final = np.array([[0.267, 0.005, 0.329], [0.231, 0.322, 0.545], [0.129, 0.569, 0.549],
                                 [0.369, 0.788, 0.384], [0.993, 0.906, 0.144]])
_LOG_LEVELS: Final = {fl.EVENT_START: Log.INFO, fl.EVENT_GOAL: Log.INFO, fl.EVENT_END: Log.INFO,
                      fl.EVENT_MODE_CHANGE: Log.WARNING, fl.EVENT_LINK_LOST: Log.WARNING, fl.EVENT_ERROR: Log.ERROR}


class RegionLike(Protocol):
    """A box in the runway frame (``planner.rules.Region``): lower, upper (x m, y m, alt m MSL), +-inf where
    the region does not bound an axis."""

    @property
    def name(self) -> str: ...

    @property
    def lower(self) -> tuple[float, float, float]: ...

    @property
    def upper(self) -> tuple[float, float, float]: ...


def timestamp(sim_time_s: float) -> Timestamp:
    """Simulation time (s, >= 0) as a protobuf Timestamp (the MCAP log time, to the nanosecond)."""
    ns = t.sim_time_ns(sim_time_s)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _get(message: Any, name: str) -> Any:
    return message.get(name) if isinstance(message, Mapping) else getattr(message, name, None)


def _finite(value: Any) -> float | None:
    """``value`` as a float when it is a finite number, else None."""
    if value is None or isinstance(value, (bool, str)):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _rgba(rgb: Iterable[float], alpha: float) -> Color:
    r, g, b = (float(c) for c in rgb)
    return Color(r=r, g=g, b=b, a=float(alpha))


_IDENTITY: Final = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _vec(x: float, y: float, z: float) -> Vector3:
    return Vector3(x=float(x), y=float(y), z=float(z))


def _kv(values: Mapping[str, str]) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=v) for k, v in values.items()]


# -- /map/position ------------------------------------------------------------------------------------------
def location_fix(state: Any) -> LocationFix | None:
    """foxglove.LocationFix of a ``/vehicle/state`` message (mapping or object with its fields); None when it
    has no finite latitude and longitude. Altitude is m MSL; heading (course over ground, else nose heading)
    is radians clockwise from north; velocity is East-North-Up (m/s) from groundspeed, course and climb."""
    lat, lon = _finite(_get(state, "lat_deg")), _finite(_get(state, "lon_deg"))
    sim_time = _finite(_get(state, "sim_time_s"))
    if lat is None or lon is None or sim_time is None:
        return None
    fix = LocationFix(timestamp=timestamp(sim_time), frame_id="aircraft", latitude=lat, longitude=lon,
                      altitude=_finite(_get(state, "alt_m_msl")) or 0.0,
                      position_covariance_type=LocationFix.UNKNOWN)
    course = _finite(_get(state, "course_deg"))
    bearing = course if course is not None else _finite(_get(state, "heading_deg"))
    if bearing is not None:
        fix.heading = math.radians(bearing)
    speed = _finite(_get(state, "groundspeed_m_s"))
    if course is not None and speed is not None:
        fix.velocity.x = speed * math.sin(math.radians(course))
        fix.velocity.y = speed * math.cos(math.radians(course))
        fix.velocity.z = _finite(_get(state, "vs_m_s")) or 0.0
    return fix


# -- /map/traffic and /scene/traffic ------------------------------------------------------------------------
#: Size of an other aircraft's marker in the 3-D panel (m): large enough to see at the pattern's scale.
TRAFFIC_MARKER_M: Final = 60.0
#: A traffic marker disappears this long after its last update (s): an aircraft no longer heard fades out.
TRAFFIC_LIFETIME_S: Final = 2.5
_TRAFFIC_RGBA: Final = (0.85, 0.1, 0.1, 0.9)


def traffic_fixes(traffic: Mapping[str, Any]) -> list[LocationFix]:
    """One foxglove.LocationFix per aircraft of a ``/traffic`` message (``location_fix`` of its position, course
    and speeds), ``frame_id`` its callsign: the Map panel draws each frame in its own colour."""
    out = []
    for a in traffic.get("aircraft", ()):
        lat, lon, _ = airfield.runway_to_geodetic(float(a["x_m"]), float(a["y_m"]), float(a["alt_m_msl"]))
        fix = location_fix({"sim_time_s": traffic["sim_time_s"], "lat_deg": float(lat), "lon_deg": float(lon),
                            "alt_m_msl": a["alt_m_msl"], "course_deg": a.get("course_deg"),
                            "groundspeed_m_s": a.get("speed_m_s"), "vs_m_s": a.get("vs_m_s")})
        if fix is None:  # no finite position
            continue
        fix.frame_id = str(a.get("callsign") or a["icao"])
        out.append(fix)
    return out


def traffic_update(traffic: Mapping[str, Any]) -> SceneUpdate:
    """foxglove.SceneUpdate of a ``/traffic`` message: per aircraft an entity ``traffic/CALLSIGN`` in the runway
    frame, a red cube at its position with its callsign above, living TRAFFIC_LIFETIME_S unless renewed."""
    stamp = timestamp(float(traffic["sim_time_s"]))
    entities = []
    for a in traffic.get("aircraft", ()):
        x, y, z = float(a["x_m"]), float(a["y_m"]), float(a["alt_m_msl"])
        name = str(a.get("callsign") or a["icao"])
        cube = CubePrimitive(pose=Pose(position=_vec(x, y, z), orientation=_IDENTITY),
                             size=_vec(TRAFFIC_MARKER_M, TRAFFIC_MARKER_M, TRAFFIC_MARKER_M / 3),
                             color=_rgba(_TRAFFIC_RGBA[:3], _TRAFFIC_RGBA[3]))
        label = TextPrimitive(pose=Pose(position=_vec(x, y, z + TRAFFIC_MARKER_M), orientation=_IDENTITY),
                              billboard=True, font_size=12.0, scale_invariant=True, color=_rgba((0.5, 0, 0), 1.0),
                              text=name)
        lifetime = Duration(seconds=int(TRAFFIC_LIFETIME_S), nanos=int(TRAFFIC_LIFETIME_S % 1 * 1e9))
        entities.append(SceneEntity(timestamp=stamp, frame_id=t.RUNWAY_FRAME, id=f"traffic/{name}", cubes=[cube],
                                    texts=[label], lifetime=lifetime,
                                    metadata=_kv({"icao": f"{int(a['icao']):06X}", "kind": "traffic"})))
    return SceneUpdate(entities=entities)


# -- /scene/tree --------------------------------------------------------------------------------------------
def visits_colors(visits: Iterable[float]) -> np.ndarray:
    """(n, 3) RGB in [0, 1] for edge visit counts (n,): log(1 + visits) scaled by the largest, on viridis."""
    v = np.log1p(np.maximum(np.asarray(list(visits), dtype=float), 0.0))
    top = float(v.max()) if v.size else 0.0
    f = v / top if top > 0 else np.zeros_like(v)
    pos = f * (len(_VISITS_STOPS) - 1)
    lo = np.minimum(np.floor(pos).astype(int), len(_VISITS_STOPS) - 2)
    w = (pos - lo)[:, None]
    out: np.ndarray = _VISITS_STOPS[lo] * (1 - w) + _VISITS_STOPS[lo + 1] * w
    return out


def tree_update(tree: Mapping[str, Any]) -> SceneUpdate:
    """foxglove.SceneUpdate of a ``/planner/tree`` message: entity ``tree`` in the runway frame, a LINE_LIST
    with one segment per non-root node (parent position -> node position, m), each coloured by the visits of
    the edge into the node; metadata: step, nodes, root visits."""
    position = np.asarray(tree["position"], dtype=float).reshape(-1, 3)
    parent = np.asarray(tree["parent"], dtype=int).reshape(-1)
    visits = np.asarray(tree["visits"], dtype=float).reshape(-1)
    if not (position.shape[0] == parent.shape[0] == visits.shape[0]):
        raise ValueError(f"a tree needs one position, parent and visit count per node, got {position.shape[0]}, "
                         f"{parent.shape[0]} and {visits.shape[0]}")
    kids = np.flatnonzero(parent >= 0)
    colors = visits_colors(visits[kids])
    # Edges with unusable positions (never expanded, nan) are left out; the rest keep their colour.
    keep = np.isfinite(position[kids]).all(axis=1) & np.isfinite(position[parent[kids]]).all(axis=1)
    kids, colors = kids[keep], colors[keep]
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=TREE_LINE_PX, scale_invariant=True,
                         pose=Pose(orientation=_IDENTITY))
    for node, rgb in zip(kids, colors, strict=True):
        for p in (position[parent[node]], position[node]):
            line.points.append(Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])))
            line.colors.append(_rgba(rgb, 0.9))
    step = int(tree.get("step", 0))
    entity = SceneEntity(timestamp=timestamp(float(tree["sim_time_s"])), frame_id=t.RUNWAY_FRAME, id=TREE_ENTITY,
                         lines=[line], metadata=_kv({"step": str(step), "nodes": str(int(position.shape[0])),
                                                     "root_visits": str(int(visits[0]) if visits.size else 0)}))
    return SceneUpdate(entities=[entity])


# -- /scene/regions -----------------------------------------------------------------------------------------
def regions_named_in(names: Iterable[str], formulas: Iterable[str]) -> list[str]:
    """The region names (in the order given) that occur as whole words in any of the formulas' texts."""
    text = "\n".join(formulas)
    return [n for n in names if re.search(rf"(?<![A-Za-z0-9_]){re.escape(n)}(?![A-Za-z0-9_])", text)]


def drawn_box(lower: Iterable[float], upper: Iterable[float]) -> tuple[np.ndarray, np.ndarray]:
    """Finite (3,) lower and upper corners (x m, y m, alt m MSL) to draw a region: unbounded x, y stop at the
    flight boundary around the field centre, altitude at the field and at ``DRAW_CEILING_M_MSL``."""
    lo = np.array(list(lower), dtype=float)
    hi = np.array(list(upper), dtype=float)
    cx, cy = airfield.FIELD_CENTER_XY_M
    r = airfield.BOUNDARY_RADIUS_M
    floor = np.array([cx - r, cy - r, airfield.FIELD_ELEVATION_M])
    ceil = np.array([cx + r, cy + r, DRAW_CEILING_M_MSL])
    lo = np.where(np.isfinite(lo), lo, floor)
    hi = np.where(np.isfinite(hi), hi, ceil)
    lo[2] = max(lo[2], airfield.FIELD_ELEVATION_M)
    hi = np.maximum(hi, lo)
    return lo, hi


def _bound_text(v: float) -> float | str | None:
    return jsonfloat.to_json(v)  # "inf" / "-inf" where a region does not bound an axis, as in every JSON output


def regions_update(regions: Mapping[str, RegionLike] | Iterable[RegionLike], active: Iterable[str] = (),
                   sim_time_s: float = 0.0) -> SceneUpdate:
    """foxglove.SceneUpdate of the rule regions and the runway, in the runway frame.

    One entity per region (id = region name): a translucent cube, coloured when the region is in ``active``
    (the regions the flight's rules name) and faint grey otherwise, with its name as a label above it. The
    entity's metadata keeps the exact bounds (``lower``, ``upper``: JSON [x_m, y_m, alt_m_msl], "inf" where
    unbounded) and ``active``, so a reader gets the regions back (``region_boxes``). Entity ``runway``: a dark
    slab between the thresholds, ``RUNWAY_WIDTH_M`` wide, on the field elevation."""
    items = list(regions.values()) if isinstance(regions, Mapping) else list(regions)
    wanted = set(active)
    stamp = timestamp(sim_time_s)
    entities: list[SceneEntity] = []
    n_active = 0
    for region in items:
        lo, hi = drawn_box(region.lower, region.upper)
        centre, size = (lo + hi) / 2.0, hi - lo
        is_active = region.name in wanted
        if is_active:
            color = _rgba(REGION_PALETTE[n_active % len(REGION_PALETTE)], _ACTIVE_ALPHA)
            n_active += 1
        else:
            color = Color(r=_INACTIVE_RGBA[0], g=_INACTIVE_RGBA[1], b=_INACTIVE_RGBA[2], a=_INACTIVE_RGBA[3])
        cube = CubePrimitive(pose=Pose(position=_vec(centre[0], centre[1], centre[2]),
                                       orientation=_IDENTITY),
                             size=_vec(size[0], size[1], size[2]), color=color)
        label = TextPrimitive(pose=Pose(position=_vec(centre[0], centre[1], hi[2] + 30.0),
                                        orientation=_IDENTITY),
                              billboard=True, font_size=14.0 if is_active else 11.0, scale_invariant=True,
                              color=_rgba((0.1, 0.1, 0.1) if is_active else (0.4, 0.4, 0.4), 1.0),
                              text=region.name)
        meta = {"kind": "region", "active": "true" if is_active else "false",
                "lower": json.dumps([_bound_text(float(v)) for v in region.lower]),
                "upper": json.dumps([_bound_text(float(v)) for v in region.upper])}
        entities.append(SceneEntity(timestamp=stamp, frame_id=t.RUNWAY_FRAME, id=region.name, cubes=[cube],
                                    texts=[label], metadata=_kv(meta)))
    length = airfield.RUNWAY_LENGTH_M
    runway = CubePrimitive(
        pose=Pose(position=_vec(length / 2.0, 0.0, airfield.FIELD_ELEVATION_M + RUNWAY_SLAB_M / 2),
                  orientation=_IDENTITY),
        size=_vec(length, RUNWAY_WIDTH_M, RUNWAY_SLAB_M),
        color=Color(r=_RUNWAY_RGBA[0], g=_RUNWAY_RGBA[1], b=_RUNWAY_RGBA[2], a=_RUNWAY_RGBA[3]))
    entities.append(SceneEntity(timestamp=stamp, frame_id=t.RUNWAY_FRAME, id=RUNWAY_ENTITY, cubes=[runway],
                                metadata=_kv({"kind": "runway", "length_m": f"{length:.1f}",
                                              "width_m": f"{RUNWAY_WIDTH_M:.2f}"})))
    return SceneUpdate(entities=entities)


def region_boxes(update: SceneUpdate) -> dict[str, tuple[tuple[float, float, float], tuple[float, float, float],
                                                        bool]]:
    """Region name -> (lower, upper, active) read back from a ``regions_update`` message (exact bounds, +-inf
    where unbounded); the runway and foreign entities are skipped."""
    out: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], bool]] = {}
    for entity in update.entities:
        meta = {kv.key: kv.value for kv in entity.metadata}
        if meta.get("kind") != "region":
            continue
        lo, hi = (tuple(float(v) for v in json.loads(meta[k])) for k in ("lower", "upper"))
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"region {entity.id!r}: bounds need three values, got {lo} and {hi}")
        out[entity.id] = ((lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]), meta.get("active") == "true")
    return out


# -- /tf ----------------------------------------------------------------------------------------------------
def map_transform(sim_time_s: float = 0.0) -> FrameTransform:
    """foxglove.FrameTransform of the runway frame (child) in the map frame (parent): a turn about up by the
    angle from east to the runway's +x (90 deg - runway bearing) and a drop by the field elevation, so that the
    ground of the map frame is z = 0 (flat earth about the 08 threshold)."""
    yaw = math.radians(90.0 - airfield.RUNWAY_BEARING_DEG)
    return FrameTransform(timestamp=timestamp(sim_time_s), parent_frame_id=t.MAP_FRAME,
                          child_frame_id=t.RUNWAY_FRAME,
                          translation=_vec(0.0, 0.0, -airfield.FIELD_ELEVATION_M),
                          rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)))


# -- /flight/log --------------------------------------------------------------------------------------------
def log_entry(event: Any) -> Log:
    """foxglove.Log of a ``/flight/event`` message: its sentence, name "flight.<kind>", level INFO (start,
    goal, end), WARNING (mode change, link lost) or ERROR."""
    kind = str(_get(event, "kind"))
    return Log(timestamp=timestamp(float(_get(event, "sim_time_s"))), level=_LOG_LEVELS.get(kind, Log.UNKNOWN),
               message=str(_get(event, "message") or ""), name=f"flight.{kind}")


# -- reading back -------------------------------------------------------------------------------------------
def decode(topic: str, data: bytes) -> Any:
    """The protobuf message recorded on a Foxglove topic of ``logs.topics.FOXGLOVE_TOPICS``. ValueError for
    another topic or bytes that do not parse."""
    spec = t.FOXGLOVE_TOPICS_BY_NAME.get(topic)
    if spec is None:
        raise ValueError(f"{topic!r} is not a Foxglove topic; they are: {', '.join(t.FOXGLOVE_TOPICS_BY_NAME)}")
    try:
        return spec.message_class.FromString(data)
    except Exception as e:  # protobuf raises its own DecodeError (a plain Exception subclass)
        raise ValueError(f"a {spec.schema_name} message on {topic} does not parse: {e}") from e
