"""Avatar names on the wire: UTF-8 text in a fixed 32-byte field (Calc, BVH) or in a text frame.

A Python ``str`` may hold lone surrogates (e.g. from ``os.fsdecode`` or ``surrogateescape``) that
have no UTF-8 form; ``str.encode`` would then raise a bare ``UnicodeEncodeError`` from deep in an
encoder. Every encoder goes through :func:`utf8_name` so the caller gets one clear message.
"""

from __future__ import annotations


def utf8_name(name: str, codec: str) -> bytes:
    """The UTF-8 bytes of ``name``; ValueError naming ``codec`` when it cannot be encoded."""
    try:
        return name.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError(
            f"{codec} encode: avatar name {name!r} cannot be encoded as UTF-8 "
            f"({exc.reason}: {name[exc.start:exc.end]!r} at index {exc.start})"
        ) from None
