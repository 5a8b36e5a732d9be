"""Exceptions raised for user mistakes.

Every error a user can cause (a bad file, a bad config value, an unknown component name) raises a
subclass of :class:`OysterError`, whose message names the file, log, frame and field involved
and what was expected. Bugs inside oyster still raise ordinary Python exceptions.
"""

from __future__ import annotations


class OysterError(Exception):
    """Base class of every error oyster raises for bad input or bad configuration."""


class DataError(OysterError):
    """Input data is missing, corrupt or inconsistent (names the file, log, frame and field)."""


class ConfigError(OysterError):
    """A configuration value or component name is invalid (names the key and what was expected)."""


class RegistryError(ConfigError, KeyError):
    """A component name is not registered, or registered twice.

    Also a ``KeyError`` so that ``dict``-style callers can catch it; ``str()`` gives the plain
    message rather than ``KeyError``'s quoted repr.
    """

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0]) if self.args else ""


class OutputError(OysterError):
    """An output cannot be written where asked (not a folder, no permission, disk full, the
    command's own input); names the option, the path and the reason."""
