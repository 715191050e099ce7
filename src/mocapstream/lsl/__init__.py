"""Lab Streaming Layer: an outlet per avatar (``outlet``), an inlet back into records (``inlet``).

``channels`` and ``clock`` are pure (numpy only); ``outlet`` and ``inlet`` import pylsl (the
``mocapstream[lsl]`` extra) when they are used, never at import. docs/LSL.md describes the
streams.
"""

from __future__ import annotations
