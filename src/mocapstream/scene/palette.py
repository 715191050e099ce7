"""How every view shows sensor loss: one colour per Lost state, the same in Foxglove's figure
and in the plots, so a red joint means the same thing everywhere (docs/FOXGLOVE.md)."""

from __future__ import annotations

import numpy as np

#: RGBA, floats 0..1: measured (Lost 0), derived (Lost 1), Lost unknown (BVH, legacy Calc).
COLOR_MEASURED = (0.15, 0.75, 1.0, 1.0)
COLOR_LOST = (1.0, 0.2, 0.1, 1.0)
COLOR_UNKNOWN = (0.75, 0.75, 0.75, 1.0)

_PALETTE = np.array([COLOR_MEASURED, COLOR_LOST, COLOR_UNKNOWN], dtype=np.float64)


def lost_colors(lost: np.ndarray) -> np.ndarray:
    """(..., 4) RGBA of Lost flags (0, 1, anything else = unknown)."""
    lost = np.asarray(lost)
    return _PALETTE[np.where(lost == 0, 0, np.where(lost == 1, 1, 2))]
