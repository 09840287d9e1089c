"""The gtkit exception family.

Known, user-facing failures (bad input files, too few calibration pairs, a wrong image size)
raise a subclass of :class:`GtkitError`; the CLI prints its message as one line and exits 1.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class GtkitError(Exception):
    """Base class for errors a user can act on. The message names the file and the problem."""


class InputError(GtkitError):
    """An input file or folder is missing, unreadable or malformed."""


class CalibrationError(GtkitError):
    """Calibration could not be computed or loaded (too few pairs, bad board, bad YAML)."""


class ConfigError(GtkitError):
    """A parameter or config file is invalid."""
