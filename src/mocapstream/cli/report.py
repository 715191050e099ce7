"""One JSON schema for every command's ``--json`` (docs/CLI.md shows it with examples).

Each line on stdout is one JSON object with ``schema`` (``SCHEMA``), ``command`` and ``type``
("progress" for the periodic lines of a live command, "summary" for the last one, "info" for
``mocapstream info``). The quantities commands share have one key each (``SHARED``), numbers are
numbers, per-avatar data is an object keyed by the avatar index, and wall times are ISO 8601
strings (``*_at``) next to seconds since the epoch (``*_wall_s``), never raw nanoseconds. The
command-specific keys stay beside them (``receiver``, ``streams``, ``replay``, ...).

``SHARED`` and ``PER_AVATAR`` are data: the docs list them and the tests validate every
command's lines against them with ``validate``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from typing import Any

SCHEMA = "mocapstream.cli/1"
TYPES = ("progress", "summary", "info")

NUMBER = (int, float)
_NONE = type(None)

#: key -> (accepted JSON types, meaning): the same key for the same quantity in every command
SHARED: dict[str, tuple[tuple[type, ...], str]] = {
    "schema": ((str,), f'schema version, "{SCHEMA}"'),
    "command": ((str,), "the command that wrote the line (listen, subscribe, ...)"),
    "type": ((str,), "progress (periodic), summary (the last line) or info"),
    "frames": ((int,), "frames: received (listen, subscribe, publish, demo), written (record), "
               "played (replay), held (info), converted (convert)"),
    "gaps": ((int,), "frames missing by frame number"),
    "duplicates": ((int,), "frames received again"),
    "reordered": ((int,), "frames that came after a later one"),
    "restarts": ((int,), "frame counter restarts"),
    "malformed": ((dict,), "malformed packets by kind, {kind: count}"),
    "malformed_total": ((int,), "malformed packets, all kinds"),
    "lost_pct": ((*NUMBER, _NONE), "Lost: percent of segment-frames flagged lost (null: the "
                 "format does not carry it)"),
    "rate_hz": ((*NUMBER, _NONE), "frame rate in Hz (null: unknown)"),
    "latency_ms": ((dict, _NONE), "receive-to-delivery latency, {p50, p99} in ms"),
    "duration_s": ((*NUMBER, _NONE), "seconds the command ran, or the capture lasts"),
    "uptime_s": ((*NUMBER,), "seconds since the receiver started"),
    "per_avatar": ((dict,), 'per avatar, {"<index>": {frames, ...}}'),
    "time_at": ((str,), "wall time of the line, ISO 8601 UTC"),
    "time_wall_s": ((*NUMBER,), "the same, seconds since the epoch"),
}

#: keys of a ``per_avatar`` entry (others may follow: name, file, ...)
PER_AVATAR: dict[str, tuple[tuple[type, ...], str]] = {
    "frames": ((int,), "frames of this avatar"),
    "name": ((str,), "the avatar's name, when the stream carries one"),
    "rate_hz": ((*NUMBER, _NONE), "frame rate in Hz"),
    "gaps": ((int,), "frames missing by frame number"),
    "duplicates": ((int,), "frames received again"),
    "reordered": ((int,), "frames that came after a later one"),
    "restarts": ((int,), "frame counter restarts"),
    "lost_pct": ((*NUMBER, _NONE), "Lost percent of segment-frames"),
    "latency_ms": ((dict, _NONE), "{p50, p99} in ms"),
}


def iso(wall_s: float) -> str:
    """A wall time as ISO 8601 UTC with microseconds."""
    t = _dt.datetime.fromtimestamp(wall_s, tz=_dt.timezone.utc)
    return t.isoformat(timespec="microseconds").replace("+00:00", "Z")


def _number(text: str) -> Any:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        return text
    return v if math.isfinite(v) else text


def _value(key: str, value: Any, text: bool) -> Any:
    """Numbers as numbers, objects as objects; ``text``: values stored as text (MCAP metadata)
    are decoded too."""
    if isinstance(value, dict):
        return normalize(value, text=text)
    if isinstance(value, (list, tuple)):
        return [_value(key, v, text) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    if text and isinstance(value, str):
        s = value.strip()
        if len(s) > 1 and s[0] in "{[" and s[-1] in "}]":
            try:
                return _value(key, json.loads(s), text)
            except ValueError:
                return value
        if s and (s[0].isdigit() or s[0] == "-") and key not in {"command", "software"}:
            return _number(s)
    return value


def normalize(d: dict, *, text: bool = False) -> dict:
    """``d`` with the schema's value rules applied, recursively: ``X_wall_ns`` replaced by
    ``X_at`` (ISO 8601) and ``X_wall_s``; with ``text``, numeric strings and JSON in a string
    decoded (for metadata that stores every value as text)."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        key = str(key)
        value = _value(key, value, text)
        if key.endswith("_wall_ns") and isinstance(value, (int, float)):
            base = key[: -len("_wall_ns")]
            out[f"{base}_at"] = iso(value / 1e9)
            out[f"{base}_wall_s"] = round(value / 1e9, 6)
            continue
        out[key] = value
    return out


def _latency_ms(lat: dict | None) -> dict | None:
    if not lat or lat.get("p50_us") is None:
        return None
    return {"p50": round(lat["p50_us"] / 1000, 3), "p99": round(lat["p99_us"] / 1000, 3)}


def live_stats(stats: dict) -> dict:
    """The shared keys of a ``Receiver.stats()``-shaped dict (listen, subscribe, publish, demo),
    followed by the dict itself (``receiver``, ``streams``) for the details."""
    receiver = stats.get("receiver", {})
    streams = stats.get("streams", {})
    per_avatar: dict[str, dict] = {}
    for key, s in sorted(streams.items(), key=lambda kv: int(kv[0])):
        per_avatar[str(key)] = {
            "frames": int(s.get("frames", 0)),
            "name": s.get("name") or "",
            "rate_hz": s.get("rate_hz"),
            "gaps": int(s.get("gaps", 0)),
            "duplicates": int(s.get("duplicates", 0)),
            "reordered": int(s.get("reordered", 0)),
            "restarts": int(s.get("restarts", 0)),
            "lost_pct": s.get("lost_pct"),
            "latency_ms": _latency_ms(s.get("latency")),
        }
    lost = [p["lost_pct"] for p in per_avatar.values() if p["lost_pct"] is not None]
    rates = [p["rate_hz"] for p in per_avatar.values() if p["rate_hz"] is not None]
    return {
        "frames": int(receiver.get("frames", sum(p["frames"] for p in per_avatar.values()))),
        "gaps": sum(p["gaps"] for p in per_avatar.values()),
        "duplicates": sum(p["duplicates"] for p in per_avatar.values()),
        "reordered": sum(p["reordered"] for p in per_avatar.values()),
        "restarts": sum(p["restarts"] for p in per_avatar.values()),
        "malformed": dict(receiver.get("malformed") or {}),
        "malformed_total": int(receiver.get("malformed_total", 0)),
        "lost_pct": round(sum(lost) / len(lost), 4) if lost else None,
        "rate_hz": round(sum(rates), 3) if rates else None,
        "uptime_s": float(receiver.get("uptime_s", 0.0)),
        "per_avatar": per_avatar,
        **stats,
    }


def record(command: str, kind: str, body: dict) -> dict:
    """One line's object: the envelope, then ``body`` normalized, then the line's wall time."""
    import time

    if kind not in TYPES:
        raise ValueError(f"type must be one of {TYPES}, got {kind!r}")
    now = time.time()
    return {"schema": SCHEMA, "command": command, "type": kind, **normalize(body),
            "time_at": iso(now), "time_wall_s": round(now, 6)}


def json_line(command: str, kind: str, body: dict) -> str:
    """``record`` as one line of JSON, newline included."""
    return json.dumps(record(command, kind, body), separators=(",", ":"), default=_default) + "\n"


def _default(value: Any) -> Any:
    if hasattr(value, "item") and callable(value.item):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return str(value)


def validate(obj: Any) -> list[str]:
    """What in ``obj`` breaks the schema (empty: nothing). For tests and for consumers."""
    problems: list[str] = []
    if not isinstance(obj, dict):
        return [f"not an object: {type(obj).__name__}"]
    for key in ("schema", "command", "type"):
        if key not in obj:
            problems.append(f"missing {key!r}")
    if obj.get("schema") != SCHEMA:
        problems.append(f"schema is {obj.get('schema')!r}, not {SCHEMA!r}")
    if obj.get("type") not in TYPES:
        problems.append(f"type {obj.get('type')!r} not one of {TYPES}")

    def check(where: str, d: dict, spec: dict) -> None:
        for key, (types, _) in spec.items():
            if key in d:
                v = d[key]
                if isinstance(v, bool) or not isinstance(v, types):
                    problems.append(f"{where}{key} is {type(v).__name__}: {v!r:.60}")

    check("", obj, SHARED)
    for a, entry in (obj.get("per_avatar") or {}).items():
        if not str(a).isdigit() or not isinstance(entry, dict):
            problems.append(f"per_avatar[{a!r}] is not an object keyed by an avatar index")
            continue
        check(f"per_avatar[{a}].", entry, PER_AVATAR)
    if isinstance(obj.get("latency_ms"), dict) and set(obj["latency_ms"]) != {"p50", "p99"}:
        problems.append("latency_ms keys are not {p50, p99}")

    def no_raw(d: Any, where: str) -> None:  # no nanosecond wall times, no JSON in strings
        if isinstance(d, dict):
            for k, v in d.items():
                if str(k).endswith("_wall_ns"):
                    problems.append(f"{where}{k}: raw nanoseconds")
                if isinstance(v, str) and len(v) > 1 and v[0] in "{[" and v[-1] in "}]":
                    problems.append(f"{where}{k}: JSON inside a string")
                no_raw(v, f"{where}{k}.")
        elif isinstance(d, list):
            for v in d:
                no_raw(v, where)

    no_raw(obj, "")
    return problems


__all__ = ["PER_AVATAR", "SCHEMA", "SHARED", "TYPES", "iso", "json_line", "live_stats",
           "normalize", "record", "validate"]
