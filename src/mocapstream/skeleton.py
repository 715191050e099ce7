"""The 59-segment skeletons that Noitom's streams use.

``AXIS_STUDIO`` follows MocapApi's body table (docs/RECORD.md) exactly, including its parents.
``LEGACY`` is the older Perception Neuron / PN Pro order that Axis Neuron and Axis
Studio's "legacy" skeleton setting broadcast (Spine3 instead of Neck1). Neither stream says which
order it uses, so decoders take a skeleton argument.

One documented difference: MocapApi's table parents both shoulders to Spine1 (index 8), while
Noitom's library and its PNS.bvh template parent them (and the neck) to Spine2 (Spine3 in the
legacy tree). ``Skeleton.parents`` is MocapApi's table; ``Skeleton.bvh_parents`` is Noitom's tree,
which is what every BVH consumer applies, so BVH conversion uses it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

N_SEGMENTS = 59

# (identifier, human label, parent index) in index order: MocapApi's table (docs/RECORD.md).
_AXIS_STUDIO_TABLE: tuple[tuple[str, str, int], ...] = (
    ("Hips", "Hips", -1),
    ("RightUpLeg", "Right Upper Leg", 0),
    ("RightLeg", "Right Lower Leg", 1),
    ("RightFoot", "Right Foot", 2),
    ("LeftUpLeg", "Left Upper Leg", 0),
    ("LeftLeg", "Left Lower Leg", 4),
    ("LeftFoot", "Left Foot", 5),
    ("Spine", "Lower Spine", 0),
    ("Spine1", "Middle Spine", 7),
    ("Spine2", "Upper Spine", 8),
    ("Neck", "Lower Neck", 9),
    ("Neck1", "Upper Neck", 10),
    ("Head", "Head", 11),
    ("RightShoulder", "Right Shoulder", 8),
    ("RightArm", "Right Upper Arm", 13),
    ("RightForeArm", "Right Forearm", 14),
    ("RightHand", "Right Hand", 15),
    ("RightHandThumb1", "Right Thumb Proximal", 16),
    ("RightHandThumb2", "Right Thumb Medial", 17),
    ("RightHandThumb3", "Right Thumb Distal", 18),
    ("RightInHandIndex", "Right Index Metacarpal", 16),
    ("RightHandIndex1", "Right Index Proximal", 20),
    ("RightHandIndex2", "Right Index Medial", 21),
    ("RightHandIndex3", "Right Index Distal", 22),
    ("RightInHandMiddle", "Right Middle Metacarpal", 16),
    ("RightHandMiddle1", "Right Middle Proximal", 24),
    ("RightHandMiddle2", "Right Middle Medial", 25),
    ("RightHandMiddle3", "Right Middle Distal", 26),
    ("RightInHandRing", "Right Ring Metacarpal", 16),
    ("RightHandRing1", "Right Ring Proximal", 28),
    ("RightHandRing2", "Right Ring Medial", 29),
    ("RightHandRing3", "Right Ring Distal", 30),
    ("RightInHandPinky", "Right Pinky Metacarpal", 16),
    ("RightHandPinky1", "Right Pinky Proximal", 32),
    ("RightHandPinky2", "Right Pinky Medial", 33),
    ("RightHandPinky3", "Right Pinky Distal", 34),
    ("LeftShoulder", "Left Shoulder", 8),
    ("LeftArm", "Left Upper Arm", 36),
    ("LeftForeArm", "Left Forearm", 37),
    ("LeftHand", "Left Hand", 38),
    ("LeftHandThumb1", "Left Thumb Proximal", 39),
    ("LeftHandThumb2", "Left Thumb Medial", 40),
    ("LeftHandThumb3", "Left Thumb Distal", 41),
    ("LeftInHandIndex", "Left Index Metacarpal", 39),
    ("LeftHandIndex1", "Left Index Proximal", 43),
    ("LeftHandIndex2", "Left Index Medial", 44),
    ("LeftHandIndex3", "Left Index Distal", 45),
    ("LeftInHandMiddle", "Left Middle Metacarpal", 39),
    ("LeftHandMiddle1", "Left Middle Proximal", 47),
    ("LeftHandMiddle2", "Left Middle Medial", 48),
    ("LeftHandMiddle3", "Left Middle Distal", 49),
    ("LeftInHandRing", "Left Ring Metacarpal", 39),
    ("LeftHandRing1", "Left Ring Proximal", 51),
    ("LeftHandRing2", "Left Ring Medial", 52),
    ("LeftHandRing3", "Left Ring Distal", 53),
    ("LeftInHandPinky", "Left Pinky Metacarpal", 39),
    ("LeftHandPinky1", "Left Pinky Proximal", 55),
    ("LeftHandPinky2", "Left Pinky Medial", 56),
    ("LeftHandPinky3", "Left Pinky Distal", 57),
)


@dataclass(frozen=True)
class Skeleton:
    """A named 59-segment tree: identifiers, labels and parents in wire (index) order."""

    name: str
    names: tuple[str, ...]
    labels: tuple[str, ...]
    parents: tuple[int, ...]
    bvh_parents: tuple[int, ...]
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (len(self.names) == len(self.labels) == len(self.parents) == len(self.bvh_parents)):
            raise ValueError("names, labels and parents must have the same length")
        object.__setattr__(self, "_index", {n: i for i, n in enumerate(self.names)})
        for table in (self.parents, self.bvh_parents):
            for i, p in enumerate(table):
                if (i == 0) != (p == -1) or p >= i:
                    raise ValueError(f"{self.name}: segment {i} must have an earlier parent")

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index(self, name: str) -> int:
        """Index of a segment identifier; KeyError names the skeleton when it is unknown."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"{name!r} is not a segment of the {self.name} skeleton") from None

    def name_of(self, index: int) -> str:
        return self.names[index]

    def label_of(self, index_or_name: int | str) -> str:
        return self.labels[self._resolve(index_or_name)]

    def parent(self, index_or_name: int | str, *, bvh: bool = False) -> int:
        """Parent index (-1 for the root), from MocapApi's table or, with ``bvh``, Noitom's tree."""
        return (self.bvh_parents if bvh else self.parents)[self._resolve(index_or_name)]

    def children(self, index_or_name: int | str, *, bvh: bool = False) -> tuple[int, ...]:
        i = self._resolve(index_or_name)
        table = self.bvh_parents if bvh else self.parents
        return tuple(j for j, p in enumerate(table) if p == i)

    def path_to_root(self, index_or_name: int | str, *, bvh: bool = False) -> tuple[int, ...]:
        """The segment itself, then each ancestor up to and including Hips."""
        i = self._resolve(index_or_name)
        table = self.bvh_parents if bvh else self.parents
        path = [i]
        while table[i] != -1:
            i = table[i]
            path.append(i)
        return tuple(path)

    def parent_array(self, *, bvh: bool = False) -> np.ndarray:
        return np.array(self.bvh_parents if bvh else self.parents, dtype=np.int64)

    def _resolve(self, index_or_name: int | str) -> int:
        if isinstance(index_or_name, str):
            return self.index(index_or_name)
        i = int(index_or_name)
        if not 0 <= i < len(self.names):
            raise IndexError(f"segment index {i} out of range 0..{len(self.names) - 1}")
        return i


def _noitom_parents(names: tuple[str, ...], seed_parents: tuple[int, ...], chest: str) -> tuple:
    """Noitom's own tree: the shoulders hang from the top spine segment, not from Spine1."""
    chest_index = names.index(chest)
    out = list(seed_parents)
    for side in ("RightShoulder", "LeftShoulder"):
        out[names.index(side)] = chest_index
    return tuple(out)


_NAMES = tuple(r[0] for r in _AXIS_STUDIO_TABLE)
_LABELS = tuple(r[1] for r in _AXIS_STUDIO_TABLE)
_PARENTS = tuple(r[2] for r in _AXIS_STUDIO_TABLE)

AXIS_STUDIO = Skeleton(
    name="axis-studio",
    names=_NAMES,
    labels=_LABELS,
    parents=_PARENTS,
    bvh_parents=_noitom_parents(_NAMES, _PARENTS, "Spine2"),
)

# Legacy: index 10 Spine3, 11 Neck, 12 Head (no Neck1). The legacy tree's parents are Noitom's
# (shoulders and neck from Spine3), as in Axis Neuron's BVH exports; MocapApi has no table for it.
_LEGACY_NAMES = (*_NAMES[:10], "Spine3", "Neck", "Head", *_NAMES[13:])
_LEGACY_LABELS = (*_LABELS[:10], "Top Spine", "Neck", "Head", *_LABELS[13:])
_LEGACY_PARENTS = _noitom_parents(_LEGACY_NAMES, _PARENTS, "Spine3")

LEGACY = Skeleton(
    name="legacy",
    names=_LEGACY_NAMES,
    labels=_LEGACY_LABELS,
    parents=_LEGACY_PARENTS,
    bvh_parents=_LEGACY_PARENTS,
)

SKELETONS: dict[str, Skeleton] = {AXIS_STUDIO.name: AXIS_STUDIO, LEGACY.name: LEGACY}


def get(skeleton: str | Skeleton) -> Skeleton:
    """A skeleton by name (``axis-studio`` / ``legacy``), or the skeleton itself."""
    if isinstance(skeleton, Skeleton):
        return skeleton
    try:
        return SKELETONS[skeleton]
    except KeyError:
        raise ValueError(
            f"unknown skeleton {skeleton!r}; known: {', '.join(SKELETONS)}"
        ) from None


def for_format(format: str, skeleton: str | Skeleton | None = None) -> Skeleton:
    """The skeleton a stream of ``format`` is read (or sent) with: ``skeleton`` when given, else
    the format's own. Kept for callers: the codec registry decides
    (``codecs.registry.skeleton_for``, ``Codec.default_skeleton``)."""
    from .codecs.registry import skeleton_for

    return skeleton_for(format, skeleton)


def __getattr__(name: str) -> tuple[str, ...]:
    if name == "LEGACY_FORMATS":  # Axis Neuron's wire formats, from the codec registry
        from .codecs.registry import FORMATS

        return tuple(c.name for c in FORMATS.values() if c.default_skeleton == LEGACY.name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["AXIS_STUDIO", "LEGACY", "N_SEGMENTS", "SKELETONS", "Skeleton",
           "for_format", "get"]
