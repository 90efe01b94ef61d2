"""Exception types of aerograsp.

Every error names the field, the value and the limit it broke, so that the operator can act on
one line. The library raises; only the CLI turns these into exit codes.
"""

from __future__ import annotations


class AerograspError(Exception):
    """Base of every error the project raises on purpose."""

    exit_code = 1


class ConfigError(AerograspError, ValueError):
    """A configuration or mission value is missing, unknown, non-finite or out of range."""

    exit_code = 2


class MissionError(ConfigError):
    """A mission file breaks its schema or asks for an impossible timeline."""


class InputRejected(AerograspError, ValueError):
    """A value arriving from a device or a socket is non-finite or out of range; it is dropped."""


class DeviceError(AerograspError):
    """A device did not answer, answered wrongly, or reported a fault."""

    exit_code = 3


class PreflightError(AerograspError):
    """Arming was refused: the message lists every problem found."""

    exit_code = 4

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("preflight failed: " + "; ".join(self.problems))


class HardwareMixError(AerograspError):
    """Some but not all devices of the hardware backend were found."""

    exit_code = 5


class LogError(AerograspError):
    """A path given as a flight log is missing, unreadable, not a flight log, or holds no flight."""

    exit_code = 8


MAX_ECHOED_CHARS = 80  # a rejected value is shown, but never as a 200 kB line


def echoed(value: object) -> str:
    """``repr(value)``, shortened to :data:`MAX_ECHOED_CHARS` with its length said."""
    text = repr(value)
    if len(text) <= MAX_ECHOED_CHARS:
        return text
    return f"{text[:MAX_ECHOED_CHARS - 20]}… ({len(text)} characters)"


def field_error(field: str, value: object, limit: str) -> ConfigError:
    """The one message shape for a bad value: ``field = value: limit``."""
    return ConfigError(f"{field} = {echoed(value)}: {limit}")
