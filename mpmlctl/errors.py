"""One small exception tree. The CLI turns each into one line and exit code 2 (usage/config) or 1."""

from __future__ import annotations


class MpmlError(Exception):
    """Base of every error this tool reports to a user. The message is one line: what, where, how to fix."""

    exit_code = 1


class ConfigError(MpmlError):
    """A profile, an override or a command-line value is wrong."""

    exit_code = 2


class PluginError(ConfigError):
    """A plugin is unknown, fails to import, or does not meet its contract."""


class ActionError(MpmlError, ValueError):
    """An action handed to a plant or returned by a controller has the wrong shape or is not finite."""


class RunError(MpmlError):
    """A run folder, checkpoint or policy file is missing, corrupt or does not match."""

    exit_code = 2


class HardwareError(MpmlError):
    """The servo bus failed or a safety limit tripped; torque has been switched off."""
