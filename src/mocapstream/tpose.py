"""The standard body's geometry: T-pose joint positions and bone offsets of both skeletons.

Its own module because two layers need it: ``synth`` builds captures on it and the BVH codecs
check a stream's OFFSETs against it (``codecs.bvh_convert.offset_mismatch``); it depends on the
skeletons only.
"""

from __future__ import annotations

import numpy as np

from .skeleton import AXIS_STUDIO, Skeleton

# T-pose joint positions, metres, as (name, reference joint, offset from the reference). The
# reference is only for writing the table down; FK uses whatever parents the skeleton has.
# Right side only (x < 0); the left side mirrors x. Hand values: Noitom's default hand.
_TPOSE_RIGHT: tuple[tuple[str, str | None, tuple[float, float, float]], ...] = (
    ("Hips", None, (0.0, 0.95, 0.0)),
    ("RightUpLeg", "Hips", (-0.09, -0.02, 0.0)),
    ("RightLeg", "RightUpLeg", (0.0, -0.43, 0.0)),
    ("RightFoot", "RightLeg", (0.0, -0.42, 0.0)),
    ("Spine", "Hips", (0.0, 0.10, 0.0)),
    ("Spine1", "Spine", (0.0, 0.105, 0.0)),
    ("Spine2", "Spine1", (0.0, 0.105, 0.0)),
    ("Spine3", "Spine2", (0.0, 0.10, 0.0)),  # legacy skeleton only
    ("Neck", "Spine2", (0.0, 0.20, 0.0)),
    ("Neck1", "Neck", (0.0, 0.05, 0.0)),
    ("Head", "Neck1", (0.0, 0.06, 0.0)),
    ("RightShoulder", "Spine2", (-0.035, 0.15, 0.0)),
    ("RightArm", "RightShoulder", (-0.135, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-0.28, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-0.26, 0.0, 0.0)),
    ("RightHandThumb1", "RightHand", (-0.02489, 0.0019, 0.03121)),
    ("RightHandThumb2", "RightHandThumb1", (-0.03683, 0.0, 0.0)),
    ("RightHandThumb3", "RightHandThumb2", (-0.02558, 0.0, 0.0)),
    ("RightInHandIndex", "RightHand", (-0.03224, 0.00508, 0.01978)),
    ("RightHandIndex1", "RightInHandIndex", (-0.05217, -0.00091, 0.00999)),
    ("RightHandIndex2", "RightHandIndex1", (-0.03619, 0.0, 0.0)),
    ("RightHandIndex3", "RightHandIndex2", (-0.02052, 0.0, 0.0)),
    ("RightInHandMiddle", "RightHand", (-0.03382, 0.00517, 0.00757)),
    ("RightHandMiddle1", "RightInHandMiddle", (-0.05174, -0.00084, 0.00314)),
    ("RightHandMiddle2", "RightHandMiddle1", (-0.03949, 0.0, 0.0)),
    ("RightHandMiddle3", "RightHandMiddle2", (-0.02476, 0.0, 0.0)),
    ("RightInHandRing", "RightHand", (-0.03365, 0.00538, -0.00129)),
    ("RightHandRing1", "RightInHandRing", (-0.04635, -0.00022, -0.00479)),
    ("RightHandRing2", "RightHandRing1", (-0.03442, 0.0, 0.0)),
    ("RightHandRing3", "RightHandRing2", (-0.02388, 0.0, 0.0)),
    ("RightInHandPinky", "RightHand", (-0.03161, 0.00469, -0.01202)),
    ("RightHandPinky1", "RightInHandPinky", (-0.04141, -0.00022, -0.01091)),
    ("RightHandPinky2", "RightHandPinky1", (-0.02757, 0.0, 0.0)),
    ("RightHandPinky3", "RightHandPinky2", (-0.01742, 0.0, 0.0)),
)


def _tpose_table() -> dict[str, np.ndarray]:
    pos: dict[str, np.ndarray] = {}
    for name, ref, off in _TPOSE_RIGHT:
        pos[name] = (pos[ref] if ref else 0.0) + np.array(off)
        if name.startswith("Right"):
            pos["Left" + name[5:]] = pos[name] * np.array([-1.0, 1.0, 1.0])
    return pos


_TPOSE = _tpose_table()


def tpose_positions(skeleton: Skeleton = AXIS_STUDIO) -> np.ndarray:
    """(59, 3) joint positions in the T-pose, metres, Hips at 0.95 m above the floor."""
    return np.stack([_TPOSE[n] for n in skeleton.names])


def bone_offsets(skeleton: Skeleton = AXIS_STUDIO, *, bvh: bool = False) -> np.ndarray:
    """(59, 3) T-pose offset of each joint from its parent's (root: its position), metres.

    ``bvh`` gives the offsets along Noitom's tree (what a BVH file's OFFSET lines hold, in m).
    """
    p = tpose_positions(skeleton)
    parents = skeleton.parent_array(bvh=bvh)
    out = p - p[np.maximum(parents, 0)]
    out[parents < 0] = p[parents < 0]
    return out


#: End Sites (the tips a BVH file draws past its leaf joints), metres in the leaf's frame: Axis
#: Neuron's default actor's. Right side; the left mirrors x.
_END_SITES_RIGHT: dict[str, tuple[float, float, float]] = {
    "RightFoot": (0.0, -0.0769, 0.175),
    "Head": (0.0, 0.1595, 0.0),
    "RightHandThumb3": (-0.02194, 0.0, 0.0),
    "RightHandIndex3": (-0.01805, 0.0, 0.0),
    "RightHandMiddle3": (-0.01975, 0.0, 0.0),
    "RightHandRing3": (-0.01857, 0.0, 0.0),
    "RightHandPinky3": (-0.01645, 0.0, 0.0),
}


def end_sites(skeleton: Skeleton = AXIS_STUDIO) -> dict[int, np.ndarray]:
    """Leaf joint index -> its End Site offset (3,), metres (the standard body's; no motion
    depends on it: it only gives the last bone a length in an animation tool)."""
    table = dict(_END_SITES_RIGHT)
    for name, off in _END_SITES_RIGHT.items():
        if name.startswith("Right"):
            table["Left" + name[5:]] = (-off[0], off[1], off[2])
    return {skeleton.index(n): np.array(v) for n, v in table.items() if n in skeleton}


__all__ = ["bone_offsets", "end_sites", "tpose_positions"]
