"""Exception types shared across layers, so callers can catch by kind."""

from __future__ import annotations


class MocapstreamError(Exception):
    """Base of every error this library raises on purpose."""


class DecodeError(MocapstreamError, ValueError):
    """A packet or byte stream that does not follow its wire format.

    Subclasses name the way it is wrong; ``kind`` is a short stable label that the receiver
    uses to count malformed packets by kind.
    """

    kind = "malformed"


class CsvFormatError(MocapstreamError, ValueError):
    """A capture CSV that does not follow the layout; says the file, line and column."""

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        column: str | int | None = None,
    ) -> None:
        self.path = path
        self.line = line
        self.column = column
        where = ", ".join(
            part
            for part in (
                None if path is None else str(path),
                None if line is None else f"line {line}",
                None if column is None else f"column {column}",
            )
            if part
        )
        super().__init__(f"{where}: {message}" if where else message)
        self.message = message
