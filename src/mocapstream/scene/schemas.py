"""The published Foxglove schemas, from Foxglove's SDK: a channel of ours carries exactly the
schema that Foxglove and Lichtblick decode, not a copy that could drift."""

from __future__ import annotations

from ..errors import require_extra
from .foxglove import SCENE_SCHEMA, TF_SCHEMA

_CLASSES = {TF_SCHEMA: "FrameTransforms", SCENE_SCHEMA: "SceneUpdate"}


def schema_data(name: str, *, feature: str = "Foxglove channels") -> bytes:
    """The schema's protobuf FileDescriptorSet; needs the ``foxglove`` extra (foxglove-sdk)."""
    try:
        cls_name = _CLASSES[name]
    except KeyError:
        raise ValueError(f"no Foxglove schema {name!r}: {sorted(_CLASSES)}") from None
    messages = require_extra("foxglove.messages", "foxglove", feature)
    schema = getattr(messages, cls_name).get_schema()
    if schema.name != name or schema.encoding != "protobuf":  # pragma: no cover - SDK change
        raise RuntimeError(f"foxglove-sdk's {cls_name} schema is {schema.name}/{schema.encoding}")
    return bytes(schema.data)
