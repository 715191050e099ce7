"""Sensor records (FRAME_DTYPE) to BVH Poses and back, so captures can go out as Axis Studio's
BVH broadcast.

A record's ``bone_quat`` is each segment's global orientation and ``joint_posi`` its joint's global
position in metres. A BVH frame holds each joint's rotation relative to its parent and, with
WithDisp = 1, its translation in the parent's frame in cm (BVH's OFFSET, per frame):

    local_k       = conj(G_parent) * G_k                       (Hips: G_0)
    translation_k = rotate(conj(G_parent), p_k - p_parent) * 100 (Hips: p_0 * 100)

with the parents of Noitom's tree (``Skeleton.bvh_parents``: the shoulders hang from Spine2, or
Spine3 in the legacy tree, not from Spine1 as the MocapApi data description's table,
``Skeleton.parents``, says), since that is the tree every BVH consumer applies. Axis Studio
with WithDisp = 1 sends, for joints other than Hips, the skeleton's (near constant) bone
offsets; ours are the same quantity measured from the record, so they vary a little when the
record's bone lengths do. With WithDisp = 0 only Hips's translation travels.

``poses_to_frames`` (Pose objects) and ``pose_array_to_frames`` (a ``POSE_DTYPE`` batch, as the
BVH receiver yields) are the inverse (forward kinematics), for round trips: they fill ``bone_quat``,
``joint_posi`` (NaN where a joint's translation is absent), ``frame`` and ``avatar``; every other
field is NaN and Lost is unknown, since BVH does not carry them.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .. import quat
from ..record import as_frames, empty_frames
from ..skeleton import AXIS_STUDIO, Skeleton
from ..skeleton import get as get_skeleton
from .bvh import POSE_DTYPE, Pose, _check_order, euler_to_quat


def local_rotations(g: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's rotation in its parent's frame, ``conj(G_parent) * G_k`` (Hips: G_0), from
    global orientations (N, 59, 4); also ``conj(G_parent)`` of segments 1.., for
    ``offsets_in_parents``. ``parents[0]`` is the root (Noitom's tree: ``bvh=True``)."""
    local = g.copy()
    g_parent_conj = quat.conjugate(g[:, parents[1:]])
    local[:, 1:] = quat.multiply(g_parent_conj, g[:, 1:])
    return local, g_parent_conj


def offsets_in_parents(g_parent_conj: np.ndarray, p: np.ndarray,
                       parents: np.ndarray) -> np.ndarray:
    """Joints 1.. in their parent's frame, ``rotate(conj(G_parent), p_k - p_parent)``, in the
    unit of the global positions ``p`` (N, 59, 3)."""
    return quat.rotate(g_parent_conj, p[:, 1:] - p[:, parents[1:]])


def frames_to_pose_array(
    frames: np.ndarray,
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    with_disp: bool = True,
    with_quat: bool = True,
) -> np.ndarray:
    """A POSE_DTYPE batch, one pose per record: local Euler angles (degrees, in
    ``rotation_order``), their quaternions (NaN without ``with_quat``: an encoder does not read
    them) and translations (cm) through Noitom's tree; without ``with_disp`` only Hips's
    translation (the others NaN). ``frame``, ``avatar`` and the receive times are copied. NaN
    inputs give NaN outputs (which the encoders refuse)."""
    frames = as_frames(frames)
    skel = get_skeleton(skeleton)
    order = _check_order(rotation_order)
    out = np.zeros(len(frames), POSE_DTYPE)
    if len(frames) == 0:
        return out
    parents = skel.parent_array(bvh=True)
    g = quat.normalize(frames["bone_quat"].astype(np.float64))  # (N, 59, 4)
    p = frames["joint_posi"].astype(np.float64)  # (N, 59, 3) m
    local, g_parent_conj = local_rotations(g, parents)
    out["euler"] = quat.to_euler(local, order)
    # of the float32 angles, as a decoder computes them
    out["quat"] = euler_to_quat(out["euler"], order) if with_quat else np.nan
    translation = out["translation"]
    translation[:, 0] = p[:, 0] * 100.0
    if with_disp:
        translation[:, 1:] = offsets_in_parents(g_parent_conj, p, parents) * 100.0
    else:
        translation[:, 1:] = np.nan
    for name in ("frame", "avatar", "recv_mono_ns", "recv_wall_ns"):
        out[name] = frames[name]
    return out


def frames_to_poses(
    frames: np.ndarray,
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    with_disp: bool = True,
    avatar_name: str = "",
) -> list[Pose]:
    """One Pose per record (``frames_to_pose_array`` as single-frame Poses, for callers that
    want Pose objects; the replay path keeps the array)."""
    skel = get_skeleton(skeleton)
    order = _check_order(rotation_order)
    arr = frames_to_pose_array(frames, skeleton=skel, rotation_order=order, with_disp=with_disp,
                               with_quat=False)  # a Pose computes its quaternions on use
    poses = []
    for i in range(len(arr)):
        row = arr[i]
        poses.append(Pose(
            avatar_index=int(row["avatar"]),
            avatar_name=avatar_name,
            frame_index=int(row["frame"]),
            translation=row["translation"],
            euler=row["euler"],
            rotation_order=order,
            with_disp=with_disp,
            skeleton=skel.name,
            recv_mono_ns=int(row["recv_mono_ns"]),
            recv_wall_ns=int(row["recv_wall_ns"]),
        ))
    return poses


def forward_kinematics(
    local: np.ndarray, translation_cm: np.ndarray, parents: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global orientations (N, 59, 4) and joint positions (N, 59, 3) in m from local rotations
    (N, 59, 4) and translations in the parent's frame (N, 59, 3) in cm; ``parents[0]`` is the
    root and every parent comes before its children. One loop over the joints, vectorised over N.
    """
    t = np.asarray(translation_cm, dtype=np.float64) / 100.0
    g = np.empty(local.shape, dtype=np.float64)
    pos = np.empty_like(t)
    g[:, 0], pos[:, 0] = local[:, 0], t[:, 0]
    for k in range(1, len(parents)):
        par = parents[k]
        g[:, k] = quat.multiply(g[:, par], local[:, k])
        pos[:, k] = pos[:, par] + quat.rotate(g[:, par], t[:, k])
    return g, pos


def _frames_from_fk(
    euler: np.ndarray, translation_cm: np.ndarray, skeleton: Skeleton, rotation_order: str
) -> np.ndarray:
    out = empty_frames(len(euler))
    if len(euler):
        local = euler_to_quat(euler, rotation_order)  # (N, 59, 4), float64
        g, pos = forward_kinematics(local, translation_cm, skeleton.parent_array(bvh=True))
        out["bone_quat"] = g
        out["joint_posi"] = pos
    return out


def pose_array_to_frames(
    poses: np.ndarray, *, skeleton: Skeleton | str = AXIS_STUDIO, rotation_order: str = "YXZ"
) -> np.ndarray:
    """``poses_to_frames`` for a ``POSE_DTYPE`` batch (what a BVH receiver yields): the local
    rotations come from ``euler`` in ``rotation_order``; ``frame`` (-1: none), ``avatar`` and the
    receive times are copied."""
    out = _frames_from_fk(
        poses["euler"], poses["translation"], get_skeleton(skeleton), rotation_order
    )
    for name in ("frame", "avatar", "recv_mono_ns", "recv_wall_ns"):
        out[name] = poses[name]
    return out


def poses_to_frames(
    poses: Iterable[Pose], *, skeleton: Skeleton | str | None = None
) -> np.ndarray:
    """Global bone orientations and joint positions (m) by forward kinematics through Noitom's
    tree; ``skeleton`` None takes each pose's own. All poses must share one rotation order."""
    poses = list(poses)
    if not poses:
        return empty_frames(0)
    names = {p.skeleton for p in poses} if skeleton is None else {get_skeleton(skeleton).name}
    orders = {p.rotation_order for p in poses}
    if len(names) != 1 or len(orders) != 1:
        raise ValueError("poses_to_frames needs one skeleton and one rotation order")
    out = _frames_from_fk(
        np.stack([p.euler for p in poses]),
        np.stack([p.translation for p in poses]),
        get_skeleton(names.pop()),
        orders.pop(),
    )
    out["avatar"] = [p.avatar_index for p in poses]
    out["frame"] = [-1 if p.frame_index is None else p.frame_index for p in poses]
    out["recv_mono_ns"] = [p.recv_mono_ns for p in poses]
    out["recv_wall_ns"] = [p.recv_wall_ns for p in poses]
    return out


#: How far (cm) a stream's per-joint translation may be from the chosen skeleton's standard
#: offset, on the joints where the two skeletons differ, before ``offset_mismatch`` speaks.
#: Real bodies differ from the standard by a few cm (Axis Neuron's default actor: at most 2 cm
#: on those joints), while the wrong skeleton puts most of them 5-10 cm off.
OFFSET_TOLERANCE_CM = 4.0


def _differing_joints() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Indices where the two skeletons' standard offsets (Noitom's tree) differ, and those
    offsets in cm per skeleton."""
    from ..skeleton import LEGACY, SKELETONS
    from ..tpose import bone_offsets

    std = {n: bone_offsets(s, bvh=True) * 100.0 for n, s in SKELETONS.items()}
    diff = np.linalg.norm(std[AXIS_STUDIO.name] - std[LEGACY.name], axis=1) > 1.0
    return np.flatnonzero(diff), std


def offset_mismatch(
    translation_cm: np.ndarray, skeleton: Skeleton | str, tolerance_cm: float = OFFSET_TOLERANCE_CM
) -> str | None:
    """A warning when a stream's per-joint translation (one frame, (59, 3) cm in the parent's
    frame, as BVH with WithDisp = 1 carries it) contradicts ``skeleton``: on the joints where
    the two skeletons differ (the neck chain and the shoulders), a joint farther than
    ``tolerance_cm`` from the skeleton's standard offset. None when it fits, or when the frame
    carries no per-joint translation (NaN). Says whether the other skeleton fits instead."""
    skel = get_skeleton(skeleton)
    t = np.asarray(translation_cm, dtype=np.float64)
    idx, std = _differing_joints()
    if not np.isfinite(t[idx]).all():
        return None
    off = np.linalg.norm(t[idx] - std[skel.name][idx], axis=1)
    if not (off > tolerance_cm).any():
        return None
    worst = int(idx[int(np.argmax(off))])
    other = next(n for n in std if n != skel.name)
    fits_other = bool((np.linalg.norm(t[idx] - std[other][idx], axis=1) <= tolerance_cm).all())
    return (
        f"the stream's bone offsets do not fit the {skel.name} skeleton "
        f"({skel.names[worst]} is {float(off.max()):.1f} cm from its standard offset)"
        + (f"; they fit the {other} skeleton: give --skeleton {other}" if fits_other else "")
        + "; positions of the neck, head and shoulders may be off by 10 cm or more"
    )


__all__ = ["OFFSET_TOLERANCE_CM", "forward_kinematics", "frames_to_pose_array", "frames_to_poses",
           "offset_mismatch",
           "pose_array_to_frames", "poses_to_frames"]
