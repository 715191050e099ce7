"""The replay server's own errors (a capture's are ``sources.CaptureError``)."""

from __future__ import annotations

from ..errors import MocapstreamError


class ReplayError(MocapstreamError):
    """The server cannot start or stream (address in use, host unknown, bad options)."""


class StartTimeError(ReplayError, ValueError):
    """The start time is past the end of a capture: nothing would be sent."""


__all__ = ["ReplayError", "StartTimeError"]
