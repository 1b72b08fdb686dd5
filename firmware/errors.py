"""The errors holocart raises for bad input: one small hierarchy the command line maps to exit 2.

Faults at run time are never exceptions: they become node state (error flags, FAULT, safe
outputs). These are for what is wrong before anything runs, each with a one-line message.
"""

from __future__ import annotations

__all__ = ["HolocartError", "UsageError", "ConfigError", "ProtocolError", "BusError"]


class HolocartError(ValueError):
    """Base of every error holocart reports to a user; str() is the one-line message."""


class UsageError(HolocartError):
    """A command-line argument is wrong (a bound, a combination, a file name)."""


class ConfigError(HolocartError):
    """A robot, scenario or sweep file is invalid: 'file:line: field: reason'."""


class ProtocolError(HolocartError):
    """A DBC (or a profile's frame table) and the firmware that reads it disagree."""


class BusError(HolocartError):
    """A bus spec is malformed, names an unknown interface, or the bus cannot be opened."""
