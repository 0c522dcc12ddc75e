"""The gcs exception hierarchy.

Every error names the operation that failed, so that a message on stderr says what
gcs was doing, not only what went wrong::

    GcsError                 base of everything gcs raises on purpose
    ├── ConfigError          a config file, environment variable or flag is invalid
    ├── ScenarioError        a scenario / encounter file is invalid
    ├── InputError           one piece of input data is malformed (counted, skipped)
    ├── LogFileError         a log path does not exist or is not a tlog
    ├── LinkError            a MAVLink link could not be opened or written
    └── ViewError            the browser view could not be served (bind, port, token)
"""

from __future__ import annotations


class GcsError(Exception):
    """Base class. ``operation`` says what gcs was doing when it failed."""

    def __init__(self, operation: str, problem: str) -> None:
        super().__init__(f"{operation}: {problem}")
        self.operation = operation
        self.problem = problem


class ConfigError(GcsError):
    """Invalid configuration. ``key`` is the dotted name of the offending key."""

    def __init__(self, key: str, problem: str, source: str = "config") -> None:
        super().__init__(f"loading {source}", f"{key}: {problem}")
        self.key = key
        self.source = source


class ScenarioError(GcsError):
    """Invalid scenario or encounter file."""


class InputError(GcsError):
    """One malformed piece of input. ``kind`` is the counter it is tallied under."""

    def __init__(self, kind: str, problem: str, operation: str = "decoding input") -> None:
        super().__init__(operation, problem)
        self.kind = kind


class LogFileError(GcsError):
    """A log path that does not exist, cannot be read, or is not a tlog."""


class LinkError(GcsError):
    """A MAVLink link that could not be opened, read or written."""


class ViewError(GcsError):
    """The browser view could not be served: a bad bind address, a port in use, no token."""
