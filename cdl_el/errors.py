"""Exception hierarchy of cdl-el.

Every error the toolkit raises on bad input derives from :class:`CdlError`. Each
message is one line that names the offending key, file or value and says how to
fix it; the CLI prints it without a traceback and exits with :attr:`CdlError.exit_code`.
A diverging simulation is not an exception: the run stops, keeps what it computed and
reports ``status = "diverged"`` (exit code 3).
"""

from __future__ import annotations


class CdlError(Exception):
    """Base class of every error cdl-el raises on purpose."""

    #: Exit code the CLI uses for this error.
    exit_code: int = 2


class ConfigError(CdlError):
    """A configuration key is unknown, of the wrong type or shape, or out of range.

    Attributes:
        key: Dotted name of the offending key (``"controller.K"``), or ``""``.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.detail = message
        # A command-line option is an option, not a config key.
        what = "option" if key.startswith("--") else "config key"
        super().__init__(f"{what} '{key}': {message}" if key else message)


class RobotError(CdlError):
    """A robot description cannot be loaded or is not a fixed-base serial arm."""


class GraphError(CdlError):
    """The communication graph violates Assumption 2 or is malformed."""


class LeaderError(CdlError):
    """The leader's matrix A0 violates Assumption 1 or has the wrong shape."""


class LearnedModelError(CdlError):
    """A saved learned model cannot be loaded, or does not match the run it is reused in."""


class RunDirectoryError(CdlError):
    """A run directory is missing, incomplete or of an unknown format."""

