"""A batch of frames or BVH poses as what a viewer draws: each segment's transform from its
parent (Noitom's tree) and every joint's position in the world, in metres, vectorised over the
batch. Records carry global orientations and positions; BVH poses carry local ones."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import quat
from ..codecs.bvh_convert import forward_kinematics, local_rotations, offsets_in_parents
from ..record import FRAME_DTYPE, LOST_UNKNOWN
from ..skeleton import Skeleton
from ..tpose import bone_offsets


@dataclass(frozen=True)
class Body:
    """N frames of one skeleton: ``rotation`` (N, 59, 4) and ``translation`` (N, 59, 3, m) of
    each segment in its parent's frame (Hips: in the world), ``position`` (N, 59, 3, m) of each
    joint in the world, ``lost`` (N, 59) as the record has it (255 = unknown)."""

    rotation: np.ndarray
    translation: np.ndarray
    position: np.ndarray
    lost: np.ndarray


def from_frames(frames: np.ndarray, skeleton: Skeleton) -> Body:
    """Local transforms of records: rotation conj(G_parent) * G_k, translation
    rotate(conj(G_parent), p_k - p_parent); Hips keeps its global G_0 and p_0."""
    if frames.dtype != FRAME_DTYPE:
        raise TypeError(f"expected FRAME_DTYPE records, got {frames.dtype}")
    parents = skeleton.parent_array(bvh=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        g = quat.normalize(frames["bone_quat"].astype(np.float64))
    p = frames["joint_posi"].astype(np.float64)
    rotation, g_parent_conj = local_rotations(g, parents)  # the BVH conversion's own math
    translation = p.copy()
    translation[:, 1:] = offsets_in_parents(g_parent_conj, p, parents)
    return Body(rotation, translation, p, frames["lost"])


def from_poses(poses: np.ndarray, skeleton: Skeleton) -> Body:
    """BVH poses (POSE_DTYPE): their local quaternions and translations (cm to m); a translation
    the stream lacks (sent without displacement: NaN) is the standard body's bone offset, so a
    figure is drawn whole. Lost is unknown: BVH does not carry it."""
    rotation = np.asarray(poses["quat"], dtype=np.float64)
    translation_cm = np.array(poses["translation"], dtype=np.float64)
    standard_cm = bone_offsets(skeleton, bvh=True) * 100.0
    missing = np.isnan(translation_cm)
    translation_cm[missing] = np.broadcast_to(standard_cm, translation_cm.shape)[missing]
    _, position = forward_kinematics(rotation, translation_cm, skeleton.parent_array(bvh=True))
    lost = np.full(position.shape[:2], LOST_UNKNOWN, dtype=np.uint8)
    return Body(rotation, translation_cm / 100.0, position, lost)
