"""Exception types shared across layers, so callers can catch by kind."""

from __future__ import annotations

import types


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


class MissingExtra(MocapstreamError, ImportError):
    """A feature whose optional dependency is not installed; the message is the one-line hint
    that installs it (the CLI prints it and exits 1)."""

    def __init__(self, feature: str, extra: str, module: str) -> None:
        super().__init__(
            f"{feature} needs {module}: python3 -m pip install 'mocapstream[{extra}]'"
        )
        self.feature = feature
        self.extra = extra
        self.module = module


def require_extra(module: str, extra: str, feature: str) -> types.ModuleType:
    """Import an optional dependency where the feature that needs it starts, so that the core
    install never imports it and a missing one is a one-line hint, not a traceback."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name is not None and exc.name.split(".")[0] != module.split(".")[0]:
            raise  # the extra is installed but broken: show the real error
        raise MissingExtra(feature, extra, module.split(".")[0]) from None
