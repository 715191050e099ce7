"""The Foxglove channels of an MCAP capture (``create_capture(path, foxglove=True)``, ``record
--foxglove``, ``convert ... --foxglove``): per avatar ``/avatar/<i>/tf`` (foxglove.
FrameTransforms) and ``/avatar/<i>/skeleton`` (foxglove.SceneUpdate), one message each per frame,
written next to the frames through the writer's generic channels.

Here only what joins the two: the channels, the log times, the messages from
``scene.foxglove.SceneEncoder``. The writer knows nothing of Foxglove and the encoder nothing
of files; the schemas are the SDK's published FileDescriptorSets (``scene.schemas``), so this
needs the ``foxglove`` extra, asked for when the channels are made (before the file is).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..scene.foxglove import (
    MESSAGE_ENCODING,
    SCENE_SCHEMA,
    TF_SCHEMA,
    SceneEncoder,
    log_times_ns,
    skeleton_topic,
    tf_topic,
)
from ..skeleton import get as get_skeleton


def scene_schemas(feature: str = "Foxglove channels") -> dict[str, bytes]:
    """The two schemas' data; a missing foxglove-sdk raises ``MissingExtra`` (its one-line
    install hint)."""
    from ..scene.schemas import schema_data

    return {name: schema_data(name, feature=feature) for name in (TF_SCHEMA, SCENE_SCHEMA)}


class SceneChannels:
    """Adds the Foxglove scene of each batch of frames to ``writer`` (a ``McapWriter``).

    Log times: the frame's receive time where known, else its frame number at ``rate_hz`` from
    frame 0 (``scene.foxglove.log_times_ns``, what docs/FOXGLOVE.md states); without a rate, the
    writer's own rule. ``write(frames)`` gives the frames and their scene the same log time, so
    a viewer's transform and figure are those of the frame at that time.
    """

    def __init__(self, writer: Any, *, skeleton: Any = None, rate_hz: float | None = None,
                 schemas: dict[str, bytes] | None = None) -> None:
        schemas = schemas or scene_schemas()
        self._w = writer
        self._rate = rate_hz
        self.skeleton = get_skeleton(skeleton or "axis-studio")
        self._enc = SceneEncoder(self.skeleton)
        self._schema_ids = {name: writer.add_schema(name, "protobuf", data)
                            for name, data in schemas.items()}
        self._tf: dict[int, int] = {}  # avatar -> channel id
        self._scene: dict[int, int] = {}
        self.messages = 0

    def _channels(self, avatar: int) -> tuple[int, int]:
        if avatar not in self._tf:
            self._tf[avatar] = self._w.add_channel(tf_topic(avatar), self._schema_ids[TF_SCHEMA],
                                                   MESSAGE_ENCODING)
            self._scene[avatar] = self._w.add_channel(
                skeleton_topic(avatar), self._schema_ids[SCENE_SCHEMA], MESSAGE_ENCODING)
        return self._tf[avatar], self._scene[avatar]

    def log_times(self, frames: np.ndarray) -> np.ndarray:
        """The log times of a batch, for its frames and its scene alike."""
        if self._rate and not (frames["frame"][frames["recv_wall_ns"] <= 0] < 0).any():
            return log_times_ns(frames, self._rate)
        return self._w.log_times(frames)

    def write(self, frames: np.ndarray) -> None:
        """The frames (the lossless channel), then their transforms and figures."""
        if not len(frames):
            return
        times = self.log_times(frames)
        self._w.write(frames, log_times=times)
        msgs = self._enc.encode_frames(frames, times)
        avatars = frames["avatar"]
        uniq = np.unique(avatars)
        ids = np.array([self._channels(int(a)) for a in uniq.tolist()], dtype=np.uint16)
        chans = ids[np.searchsorted(uniq, avatars)].reshape(-1)  # tf, skeleton per frame
        payloads = [m for pair in zip(msgs.tf, msgs.skeleton, strict=True) for m in pair]
        self._w.write_messages(chans, np.repeat(times, 2), payloads,
                               sequences=np.repeat(frames["frame"] & 0xFFFFFFFF, 2))
        self.messages += len(payloads)


__all__ = ["SceneChannels", "scene_schemas"]
