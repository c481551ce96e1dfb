"""The exceptions microforce raises on purpose.

Every error a user can cause (a bad flag, file, model or payload) is a subclass of
`MicroforceError` and also of the builtin that fits, so callers may catch either. Only a
command's `main` catches them, to print one line and exit 2.
"""

from __future__ import annotations


class MicroforceError(Exception):
    """Base class of every error microforce raises deliberately."""


class FrameError(MicroforceError, ValueError):
    """A payload is not a valid microforce frame; the message says what is wrong."""


class ConfigError(MicroforceError, ValueError):
    """A command-line option, config file or profile is invalid."""


class ModelError(MicroforceError, ValueError):
    """A model file or model description is invalid."""


class RecordingError(MicroforceError, ValueError):
    """A recording is not readable as a microforce MCAP session."""
