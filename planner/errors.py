"""The project's error hierarchy.

Library code raises these; only the command line (``app``) turns them into one plain sentence and an exit code.
"""

from __future__ import annotations


class FlightError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(FlightError, ValueError):
    """A configuration value, command-line option or scenario name is invalid."""


class RulesError(FlightError):
    """A rules file or STL formula cannot be used; the message names file, rule, position and cause."""


class DataError(FlightError):
    """A demonstration or trace file is malformed; the message names the file and line."""


class LinkError(FlightError):
    """The MAVLink link to the vehicle failed or was lost."""
