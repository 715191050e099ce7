"""The capture CSV's columns: names in the dataset's order, and a header mapped onto the record.

Column names follow the dataset CSV layout: ``Frame-No``, then for each segment in index
order ``<Id>-Sensor-Lost`` and its 20 float components, ``<Id>-<Group>-<Quantity>-<x|y|z|w>``.
A file may hold them in any order; :func:`map_header` turns its header into index arrays that
gather each record field from the file's columns in one numpy take.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CsvFormatError
from ..record import FLOATS_PER_SEGMENT, QUANTITIES
from ..skeleton import AXIS_STUDIO, LEGACY, N_SEGMENTS, Skeleton

FRAME_COLUMN = "Frame-No"

#: Columns per segment: Lost, then the float components.
COLUMNS_PER_SEGMENT = 1 + FLOATS_PER_SEGMENT

#: Columns of a complete file: Frame-No + 59 x 21 = 1240.
N_COLUMNS = 1 + N_SEGMENTS * COLUMNS_PER_SEGMENT

#: (field, first component, component count) of each quantity inside a segment's 20 floats.
FIELD_SLICES: tuple[tuple[str, int, int], ...] = tuple(
    (name, sum(len(q[3]) for q in QUANTITIES[:i]), len(comps))
    for i, (name, _, _, comps) in enumerate(QUANTITIES)
)


def segment_columns(segment: str) -> list[str]:
    """The 21 column names of one segment, in the dataset's order (Lost first)."""
    cols = [f"{segment}-Sensor-Lost"]
    for _, group, quantity, comps in QUANTITIES:
        cols.extend(f"{segment}-{group}-{quantity}-{c}" for c in comps)
    return cols


def column_names(skeleton: Skeleton = AXIS_STUDIO) -> list[str]:
    """All 1240 column names in the order the writer writes them."""
    names = [FRAME_COLUMN]
    for seg in skeleton.names:
        names.extend(segment_columns(seg))
    return names


def header_line(skeleton: Skeleton = AXIS_STUDIO) -> bytes:
    return (",".join(column_names(skeleton)) + "\n").encode("ascii")


def detect_skeleton(names: list[str]) -> Skeleton:
    """LEGACY when the header names Spine3 and not Neck1, else AXIS_STUDIO.

    Neither stream nor file says which order it uses; the segment names differ only there.
    """
    prefixes = {n.split("-", 1)[0] for n in names}
    if "Spine3" in prefixes and "Neck1" not in prefixes:
        return LEGACY
    return AXIS_STUDIO


@dataclass(frozen=True)
class ColumnMap:
    """Where each record field lives in a file's rows (indices into one parsed row)."""

    names: tuple[str, ...]  # the file's column names, in file order
    skeleton: Skeleton
    frame: int | None  # column of Frame-No, None when the file has none (frame = row index)
    lost: np.ndarray  # (59,) column of each segment's Lost
    floats: np.ndarray  # (59, 20) column of each float component, in record order
    canonical: bool  # exactly the writer's order (enables the fixed-layout fast path)
    segment_base: int | None  # first column of 59 consecutive 21-column segment blocks, if so

    @property
    def n_columns(self) -> int:
        return len(self.names)

    def name(self, column: int) -> str:
        """Header name of a 0-based column, or its position when the row is longer than that."""
        if 0 <= column < len(self.names):
            return self.names[column]
        return f"#{column + 1} (after the last header column)"

    def is_lost(self) -> np.ndarray:
        out = np.zeros(len(self.names), dtype=bool)
        out[self.lost] = True
        return out


def map_header(
    names: list[str], *, skeleton: Skeleton | None, path: str | None, line: int
) -> ColumnMap:
    """Check a header and map it onto the record; every problem named, all missing at once."""
    skel = skeleton if skeleton is not None else detect_skeleton(names)
    expected = column_names(skel)
    target = {n: i for i, n in enumerate(expected)}
    seen: dict[str, int] = {}
    unknown: list[str] = []
    for j, name in enumerate(names):
        if name == "":
            raise CsvFormatError(
                f"empty column name (header field {j + 1})", path=path, line=line, column=j + 1
            )
        if name in seen:
            raise CsvFormatError(
                f"duplicate column (also header field {seen[name] + 1})",
                path=path,
                line=line,
                column=name,
            )
        seen[name] = j
        if name not in target:
            unknown.append(name)
    if unknown:
        hint = ""
        if skeleton is not None and detect_skeleton(names) is not skeleton:
            hint = f" (the header looks like the {detect_skeleton(names).name} skeleton)"
        raise CsvFormatError(
            f"unknown column{'s' if len(unknown) > 1 else ''} for the {skel.name} skeleton"
            f"{hint}: {', '.join(unknown)}",
            path=path,
            line=line,
            column=unknown[0],
        )
    missing = [n for n in expected[1:] if n not in seen]
    if missing:
        raise CsvFormatError(
            f"{len(missing)} missing column{'s' if len(missing) > 1 else ''}: {', '.join(missing)}",
            path=path,
            line=line,
            column=missing[0],
        )
    src = np.array([seen.get(n, -1) for n in expected], dtype=np.intp)
    per_seg = src[1:].reshape(N_SEGMENTS, COLUMNS_PER_SEGMENT)
    frame = int(src[0]) if src[0] >= 0 else None
    base = int(per_seg[0, 0])
    blocks = base + np.arange(N_SEGMENTS * COLUMNS_PER_SEGMENT).reshape(per_seg.shape)
    return ColumnMap(
        names=tuple(names),
        skeleton=skel,
        frame=frame,
        lost=np.ascontiguousarray(per_seg[:, 0]),
        floats=np.ascontiguousarray(per_seg[:, 1:]),
        canonical=list(names) == expected,
        segment_base=base if np.array_equal(per_seg, blocks) else None,
    )


__all__ = [
    "COLUMNS_PER_SEGMENT",
    "FIELD_SLICES",
    "FRAME_COLUMN",
    "N_COLUMNS",
    "ColumnMap",
    "column_names",
    "detect_skeleton",
    "header_line",
    "map_header",
    "segment_columns",
]
