"""The project's error hierarchy: one base class and one subclass per kind of failure.

Library code raises these; only the command line (``app``) turns them into one plain sentence and the exit code
documented for that kind (``app.output.exit_code_for``).
"""

from __future__ import annotations


class ProjectError(Exception):
    """Base class of every error this project raises on purpose (never raised itself)."""


class ConfigError(ProjectError, ValueError):
    """A configuration value, command-line option or scenario name is invalid."""


class RulesError(ProjectError):
    """A rules file or STL formula cannot be used; the message names file, rule, position and cause."""


class DataError(ProjectError):
    """A demonstration, trace, log or checkpoint file is malformed; the message names the file and line."""


class LinkError(ProjectError):
    """The MAVLink link to the vehicle (or to a ground station) failed or was lost."""


class SimulationError(ProjectError):
    """A simulated aircraft cannot be started or stepped (JSBSim cannot trim, a backend used before reset)."""


class WorkerError(ProjectError):
    """A worker running one of a batch's jobs (an evaluation episode in a process pool or a Ray task) failed with
    an error that is not one of the project's: a crashed process, a lost node, a bug. The message names the job."""
