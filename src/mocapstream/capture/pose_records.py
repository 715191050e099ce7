"""BVH broadcasts as records: the receiver yields ``POSE_DTYPE`` for the BVH formats, while
recordings (CSV, MCAP) and the ZeroMQ envelope carry ``FRAME_DTYPE``. This turns a batch of poses
into records by forward kinematics through Noitom's tree, as
``codecs.bvh_convert.poses_to_frames`` does for ``Pose`` objects, vectorised over the batch.

Filled: ``bone_quat`` (global orientation), ``joint_posi`` (m), ``frame`` (-1 when the legacy
header has none), ``avatar``, receive times. Everything else is NaN and Lost unknown (255):
BVH does not carry them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import quat
from ..record import FRAME_DTYPE, empty_frames
from ..skeleton import Skeleton
from ..skeleton import get as get_skeleton


def pose_records_to_frames(
    poses: np.ndarray, *, skeleton: Skeleton | str = "axis-studio", rotation_order: str = "YXZ"
) -> np.ndarray:
    """``FRAME_DTYPE`` records of a ``POSE_DTYPE`` batch (see the module docstring)."""
    from ..codecs.bvh import euler_to_quat

    n = len(poses)
    out = empty_frames(n)
    if n == 0:
        return out
    skel = get_skeleton(skeleton) if isinstance(skeleton, str) else skeleton
    parents = skel.parent_array(bvh=True)
    local = euler_to_quat(poses["euler"].astype(np.float64), rotation_order)  # (N, 59, 4)
    t = poses["translation"].astype(np.float64) / 100.0  # cm -> m, in the parent's frame
    g = np.empty_like(local)
    pos = np.empty_like(t)
    g[:, 0], pos[:, 0] = local[:, 0], t[:, 0]
    for k in range(1, len(parents)):
        par = parents[k]
        g[:, k] = quat.multiply(g[:, par], local[:, k])
        pos[:, k] = pos[:, par] + quat.rotate(g[:, par], t[:, k])
    out["bone_quat"] = g
    out["joint_posi"] = pos
    for name in ("frame", "avatar", "recv_mono_ns", "recv_wall_ns"):
        out[name] = poses[name]
    return out


class FrameRecords:
    """Wraps a subscription (``await read(n, timeout)``) so that it always returns
    ``FRAME_DTYPE``: pose batches of a BVH receiver are converted, records pass through."""

    def __init__(
        self, source: Any, *, skeleton: Skeleton | str = "axis-studio", rotation_order: str = "YXZ"
    ) -> None:
        self.source = source
        self.skeleton = skeleton
        self.rotation_order = rotation_order

    def convert(self, batch: np.ndarray) -> np.ndarray:
        if batch.dtype == FRAME_DTYPE:
            return batch
        return pose_records_to_frames(
            batch, skeleton=self.skeleton, rotation_order=self.rotation_order
        )

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        return self.convert(await self.source.read(n, timeout=timeout))

    def available(self) -> int:
        return self.source.available()

    def close(self) -> None:
        self.source.close()


__all__ = ["FrameRecords", "pose_records_to_frames"]
