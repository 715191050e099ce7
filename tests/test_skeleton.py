"""The skeletons against MocapApi's body table (docs/RECORD.md; also parsed from the original
data description when a checkout has it beside the repository) and the legacy order."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mocapstream import skeleton
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

from .conftest import REPO, SHARED

SEED = SHARED / "seed" / "000_da1591a1925596cb.txt"


def _seed_rows() -> list[tuple[str, str, int, int]]:
    rows = []
    for line in SEED.read_text(encoding="utf-8").splitlines():
        parts = line.split("\t")
        if len(parts) == 4 and re.fullmatch(r"\d+", parts[2]):
            label, ident, index, parent = parts
            rows.append((label, ident, int(index), -1 if parent == "Root node" else int(parent)))
    return rows


@pytest.mark.skipif(not SEED.is_file(), reason="seed document not available")
def test_axis_studio_matches_seed_table_row_by_row() -> None:
    rows = _seed_rows()
    # The table's extraction broke its last row; the rest must match exactly.
    assert len(rows) == 58
    for label, ident, index, parent in rows:
        assert AXIS_STUDIO.names[index] == ident
        assert AXIS_STUDIO.labels[index] == label
        assert AXIS_STUDIO.parents[index] == parent
    assert "LeftHandPinky3" in SEED.read_text(encoding="utf-8")


def test_last_row_repaired_as_the_issue_states() -> None:
    assert AXIS_STUDIO.names[58] == "LeftHandPinky3"
    assert AXIS_STUDIO.labels[58] == "Left Pinky Distal"
    assert AXIS_STUDIO.parents[58] == 57


def test_shape_of_both_skeletons() -> None:
    for sk in (AXIS_STUDIO, LEGACY):
        assert len(sk.names) == len(sk.parents) == 59
        assert len(set(sk.names)) == 59
        assert sk.parents[0] == -1 and sk.names[0] == "Hips"
        assert all(0 <= p < i for i, p in enumerate(sk.parents) if i)


def test_legacy_spine_order() -> None:
    assert LEGACY.names[7:13] == ("Spine", "Spine1", "Spine2", "Spine3", "Neck", "Head")
    assert "Neck1" not in LEGACY and "Neck1" in AXIS_STUDIO
    assert "Spine3" not in AXIS_STUDIO
    # Every other index names the same segment in both orders.
    same = [i for i in range(59) if i not in (10, 11, 12)]
    assert [LEGACY.names[i] for i in same] == [AXIS_STUDIO.names[i] for i in same]
    # Shoulders and neck hang from Spine3 in the legacy tree (as in Axis Neuron's BVH exports).
    assert LEGACY.parent("Neck") == LEGACY.index("Spine3")
    assert LEGACY.parent("RightShoulder") == LEGACY.parent("LeftShoulder") == 10
    assert LEGACY.parent("Head") == LEGACY.index("Neck")


def test_noitom_tree_differs_from_seed_only_at_the_shoulders() -> None:
    seed, bvh = np.array(AXIS_STUDIO.parents), np.array(AXIS_STUDIO.bvh_parents)
    differ = np.flatnonzero(seed != bvh).tolist()
    assert differ == [13, 36]
    assert seed[13] == seed[36] == 8  # Spine1 in MocapApi's table
    assert bvh[13] == bvh[36] == 9  # Spine2 in Noitom's tree


def test_lookups() -> None:
    sk = AXIS_STUDIO
    assert sk.index("RightForeArm") == 15
    assert sk.name_of(15) == "RightForeArm"
    assert sk.label_of("RightForeArm") == "Right Forearm"
    assert sk.parent("RightForeArm") == sk.index("RightArm")
    assert sk.children("RightHand") == (17, 20, 24, 28, 32)
    assert sk.children("Hips") == (1, 4, 7)
    assert sk.children("Spine1") == (9, 13, 36)
    assert sk.children("Spine2", bvh=True) == (10, 13, 36)
    assert sk.path_to_root("Head") == (12, 11, 10, 9, 8, 7, 0)
    assert sk.path_to_root("Hips") == (0,)
    assert sk.path_to_root("LeftHandPinky3", bvh=True)[-3:] == (9, 8, 7, 0)[-3:]
    with pytest.raises(KeyError, match="Spine3"):
        sk.index("Spine3")
    with pytest.raises(IndexError):
        sk.children(59)


def test_get_by_name() -> None:
    assert skeleton.get("legacy") is LEGACY
    assert skeleton.get(AXIS_STUDIO) is AXIS_STUDIO
    with pytest.raises(ValueError, match="axis-studio, legacy"):
        skeleton.get("nope")


def test_docs_record_table_is_the_skeletons() -> None:
    """docs/RECORD.md restates the body table for users; it must say what the code does."""
    text = (REPO / "docs" / "RECORD.md").read_text(encoding="utf-8")
    rows = [line.split("|")[1:-1] for line in text.splitlines()
            if line.startswith("| ") and line.split("|")[1].strip().isdigit()]
    assert [int(r[0]) for r in rows] == list(range(59))
    for i, (_, ident, label, parent, legacy, note) in enumerate(rows):
        assert ident.strip() == AXIS_STUDIO.names[i]
        assert label.strip() == AXIS_STUDIO.labels[i]
        p = AXIS_STUDIO.parents[i]
        assert parent.strip() == ("root" if p < 0 else f"{p} ({AXIS_STUDIO.names[p]})")
        assert (legacy.strip() or ident.strip()) == LEGACY.names[i]
        bp = AXIS_STUDIO.bvh_parents[i]
        assert note.strip() == ("" if bp == p else f"Noitom's tree: {bp} ({AXIS_STUDIO.names[bp]})")
