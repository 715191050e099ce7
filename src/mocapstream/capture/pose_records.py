"""BVH broadcasts as records: the receiver yields ``POSE_DTYPE`` for the BVH formats, while
recordings (CSV, MCAP) and the ZeroMQ envelope carry ``FRAME_DTYPE``. This turns a batch of poses
into records by forward kinematics through Noitom's tree
(``codecs.bvh_convert.pose_array_to_frames``, the same code as ``poses_to_frames``).

Filled: ``bone_quat`` (global orientation), ``joint_posi`` (m), ``frame`` (-1 when the legacy
header has none), ``avatar``, receive times. Everything else is NaN and Lost unknown (255):
BVH does not carry them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..record import FRAME_DTYPE
from ..skeleton import Skeleton


class FrameRecords:
    """Wraps a subscription (``await read(n, timeout)``) so that it always returns
    ``FRAME_DTYPE``: pose batches of a BVH receiver are converted, records pass through.

    ``skeleton`` None (the default) is the receiver's own (a ``Receiver`` subscription's, which
    follows its format: ``codecs.registry.skeleton_for``), else Axis Studio's."""

    def __init__(
        self,
        source: Any,
        *,
        skeleton: Skeleton | str | None = None,
        rotation_order: str = "YXZ",
    ) -> None:
        self.source = source
        if skeleton is None:
            rx = getattr(source, "_rx", None)
            skeleton = getattr(rx, "skeleton", None) or "axis-studio"
        self.skeleton = skeleton
        self.rotation_order = rotation_order

    def convert(self, batch: np.ndarray) -> np.ndarray:
        if batch.dtype == FRAME_DTYPE:
            return batch
        from ..codecs.bvh_convert import pose_array_to_frames

        return pose_array_to_frames(
            batch, skeleton=self.skeleton, rotation_order=self.rotation_order
        )

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        return self.convert(await self.source.read(n, timeout=timeout))

    def available(self) -> int:
        return self.source.available()

    def close(self) -> None:
        self.source.close()


__all__ = ["FrameRecords"]
