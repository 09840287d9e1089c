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


# Characters a terminal does not show: a byte-order mark, zero-width spaces and joiners,
# non-breaking spaces, bidi marks. A message quoting a header or a cell shows them escaped.
_INVISIBLE = {
    "\ufeff": "\\ufeff (byte-order mark)",
    "\u200b": "\\u200b",
    "\u200c": "\\u200c",
    "\u200d": "\\u200d",
    "\u2060": "\\u2060",
    "\u00a0": "\\xa0",
    "\u200e": "\\u200e",
    "\u200f": "\\u200f",
}


def visible(value: object) -> str:
    """``repr``-like text of ``value`` (a str, or a list of them) with invisible characters and
    undecodable bytes (lone surrogates) spelled out, for error messages."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(visible(v) for v in value) + "]"
    if not isinstance(value, str):
        return repr(value)
    text = value.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    for ch, spelled in _INVISIBLE.items():
        text = text.replace(ch, spelled)
    return repr(text).replace("\\\\", "\\")


def text_of_file(path: object, what: str = "file") -> str:
    """The text of a small UTF-8 file (a byte-order mark is dropped).

    Raises:
        InputError: missing or unreadable, binary (NUL bytes) or not UTF-8; the message names
            the file and, for a decoding problem, the byte offset.
    """
    from pathlib import Path

    p = Path(path)  # type: ignore[arg-type]
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{p}: {what} not found") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    if b"\x00" in data:
        raise InputError(f"{p}: binary data (NUL bytes), expected a UTF-8 text {what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{p}: not UTF-8 text (invalid byte 0x{data[exc.start]:02x} at offset {exc.start})"
        ) from None
