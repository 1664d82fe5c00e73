"""Flight recording (MCAP): topic names and schemas, the recorder, and the reader.

The planner never imports this package; the app hands the planner's results to a ``Recorder``.
"""

from logs.reader import FlightLog, LoggedMessage, read_flight
from logs.recorder import Recorder, default_log_path, encode_json
from logs.topics import (
    CONFIG_METADATA,
    EVENT_KINDS,
    FLIGHT_EVENT,
    LINK_COMMAND,
    PLANNER_DECISION,
    PLANNER_TREE,
    RULES_ROBUSTNESS,
    TOPICS,
    VEHICLE_STATE,
    Topic,
    command_message,
    decision_message,
    event_message,
    flatten_metadata,
    jsonable,
    robustness_message,
    state_message,
    tree_message,
)

__all__ = [
    "CONFIG_METADATA",
    "EVENT_KINDS",
    "FLIGHT_EVENT",
    "LINK_COMMAND",
    "PLANNER_DECISION",
    "PLANNER_TREE",
    "RULES_ROBUSTNESS",
    "TOPICS",
    "VEHICLE_STATE",
    "FlightLog",
    "LoggedMessage",
    "Recorder",
    "Topic",
    "command_message",
    "decision_message",
    "default_log_path",
    "encode_json",
    "event_message",
    "flatten_metadata",
    "jsonable",
    "read_flight",
    "robustness_message",
    "state_message",
    "tree_message",
]
