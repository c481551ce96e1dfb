"""The exceptions microforce raises on purpose, and the exit status each one means.

Every error a user can cause or meet is a `MicroforceError`, and also the builtin that fits,
so callers may catch either. Two families, told apart by their exit status:

- `UsageError` (exit 2): what the user asked for cannot be done as asked: a bad flag,
  config, model file, recording or payload. Fixing the command line or the file fixes it.
- `RunError` (exit 1): the command was right, the world was not: no router, a busy
  port, a full disk or a read-only directory mid-run, a peer that went away or never answered.

Only a command's `main` (`microforce.bus.process.run_main`) catches them, to print one line
and exit with `exit_status`.
"""

from __future__ import annotations


class MicroforceError(Exception):
    """Base class of every error microforce raises deliberately."""

    exit_status = 2


class UsageError(MicroforceError):
    """The command, a flag, a file or a payload is not valid (exit status 2)."""

    exit_status = 2


class RunError(MicroforceError):
    """A valid command failed while it ran (exit status 1)."""

    exit_status = 1


class FrameError(UsageError, ValueError):
    """A payload is not a valid microforce frame; the message says what is wrong."""


class ConfigError(UsageError, ValueError):
    """A command-line option, config file or profile is invalid."""


class ModelError(UsageError, ValueError):
    """A model file or model description is invalid."""


class RecordingError(UsageError, ValueError):
    """A recording is not readable as a microforce MCAP session."""


class MessageError(UsageError, ValueError):
    """A status or control message is not valid JSON of its schema."""


class CommandRefusedError(UsageError):
    """A process refused a control command (unknown, malformed or not possible now)."""


class SessionError(RunError, ConnectionError):
    """A Zenoh session could not be opened (no router, a busy port, a refused handshake)."""


class ServeError(RunError, OSError):
    """A server could not listen (a busy port, an address not on this host): the message
    names the flag that changes it."""


class OutputError(RunError, OSError):
    """Writing an output failed while running (disk full, read-only directory, I/O error)."""


class NoAnswerError(RunError, TimeoutError):
    """A peer was asked and nobody answered in time (no such process is live)."""
