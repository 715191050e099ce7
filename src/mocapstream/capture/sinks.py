"""Sinks of every writable kind of capture behind one interface (what ``create_capture`` returns).

``write(batch)`` appends FRAME_DTYPE records (any avatars), ``flush()`` hands whole rows / a
whole MCAP chunk (with its CRC) to the OS, ``close(summary=None)`` ends the file (an MCAP stores
``summary`` in it); ``files()`` is the file of each avatar, ``outputs()`` every file with its
frame count, ``size()`` the bytes so far. A sink is a context manager.

- ``McapSink``: one ``.mcap`` file, a channel per avatar (``capture.mcap``); with
  ``foxglove=True`` also each avatar's Foxglove channels (``capture.mcap_scene``);
- ``CsvSink``: the dataset CSV, one file per avatar (the layout has no avatar column). The first
  avatar seen (or ``main_avatar``) writes the path exactly; any other avatar ``k`` writes
  ``<stem>.avatar<k><ext>`` next to it (``take.csv.gz`` -> ``take.avatar1.csv.gz``).

With ``staging`` (``output_files.StagedOutputs``) each file is written under a working name that
``staging.commit()`` moves into place (``convert``: nothing half-written under a final name).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..framenumbers import OrderNumbers
from ..record import by_avatar
from .kinds import split_name
from .output_files import StagedOutputs

log = logging.getLogger("mocapstream.record")


def avatar_path(out: Path, avatar: int) -> Path:
    """Where a CSV sink puts an avatar other than its main one."""
    stem, ext = split_name(out)
    return Path(out).with_name(f"{stem}.avatar{int(avatar)}{ext}")


class _Sink:
    def flush(self) -> None:  # pragma: no cover - every sink has its own
        raise NotImplementedError

    def close(self, summary: Mapping[str, Any] | None = None) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class McapSink(_Sink):
    """``metadata``: the session metadata (text values); ``skeleton`` goes into it (unless it
    says one). ``names``: avatar index -> name, or a callable giving them, asked when an avatar
    first appears (channel metadata is written once). ``compression``: ``none``, ``zstd`` or
    ``lz4`` per chunk. ``rate_hz``: log-time spacing for frames without receive times (a CSV's,
    a BVH file's). An existing file is refused unless ``overwrite``.

    ``foxglove``: also write each avatar's Foxglove transforms and figure (``capture.mcap_scene``;
    the ``foxglove`` extra, asked for before the file is created) for ``skeleton`` (else the
    one ``metadata`` names, else Axis Studio's), with the frames' log times."""

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        metadata: Mapping[str, str] | None = None,
        overwrite: bool = False,
        names: Callable[[], Mapping[int, str]] | Mapping[int, str] | None = None,
        compression: str = "none",
        rate_hz: float | None = None,
        skeleton: Any = None,
        staging: StagedOutputs | None = None,
        foxglove: bool = False,
    ) -> None:
        from .mcap import McapWriter

        schemas = None
        if foxglove:  # a missing extra is said before anything is written
            from .mcap_scene import scene_schemas

            schemas = scene_schemas()
        self.path = Path(out)
        meta = dict(metadata or {})
        if skeleton is not None:
            meta.setdefault("skeleton", getattr(skeleton, "name", str(skeleton)))
        target = self.path
        if staging is not None:
            target, overwrite = staging.stage(self.path), True  # a new empty working file
        self._w = McapWriter(target, metadata=meta, overwrite=overwrite,
                             compression=compression, fallback_rate_hz=rate_hz)
        self._scene: Any = None
        if foxglove:
            from .mcap_scene import SceneChannels

            self._scene = SceneChannels(self._w, skeleton=skeleton or meta.get("skeleton"),
                                        rate_hz=rate_hz, schemas=schemas)
        self._names = names
        self._seen: set[int] = set()

    def write(self, frames: np.ndarray) -> None:
        if self._names is not None:
            new = set(np.unique(frames["avatar"]).tolist()) - self._seen
            if new:
                names = (self._names() if callable(self._names) else self._names) or {}
                for a in new:
                    self._w.set_name(a, names.get(a, ""))
                self._seen |= new
        if self._scene is not None:
            self._scene.write(frames)  # the frames, then their scene, with one log time
        else:
            self._w.write(frames)

    def flush(self) -> None:
        self._w.flush()  # closes the MCAP chunk in progress: it is on disk whole, with its CRC

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        self._w.close(summary)

    def files(self) -> dict[int, str]:
        return {a: str(self.path) for a in self._w.per_avatar}

    def outputs(self) -> list[dict]:
        """Every file written, with its frame count."""
        return [{"path": str(self.path), "frames": self._w.frames_written}]

    def size(self) -> int:
        return self._w.size_estimate


class CsvSink(_Sink):
    """``skeleton``: the header's segment names (default Axis Studio's). ``compresslevel``: gzip
    level of a ``.gz`` name (1 by default: a recorder must keep up in real time).

    Frame-No must be a number: records without one (a negative ``frame``, e.g. an MCAP of a
    stream without frame indices made before the receiver numbered them by arrival) are
    numbered by their position in their avatar's stream (``framenumbers.OrderNumbers``)."""

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        overwrite: bool = False,
        skeleton: Any = None,
        staging: StagedOutputs | None = None,
        main_avatar: int | None = None,
        compresslevel: int = 1,
    ) -> None:
        self.out = Path(out)
        self.main_avatar = main_avatar
        self.overwrite = overwrite
        self.skeleton = skeleton or "axis-studio"
        self.staging = staging
        self.compresslevel = compresslevel
        if self.out.exists() and not overwrite:
            raise FileExistsError(f"{self.out} exists (pass --overwrite to replace it)")
        self._writers: dict[int, Any] = {}
        self._paths: dict[int, Path] = {}
        self._order = OrderNumbers()

    def _writer(self, avatar: int) -> Any:
        from .csv import CsvWriter

        if self.main_avatar is None:
            self.main_avatar = avatar
        path = self.out if avatar == self.main_avatar else avatar_path(self.out, avatar)
        target, overwrite = path, self.overwrite
        if self.staging is not None:
            target, overwrite = self.staging.stage(path), True  # a new empty working file
        try:
            # gzip level 1: 4x faster than the default 6 (5.9k against 1.4k frames/s here) for
            # files about 25 % larger
            w = CsvWriter(target, overwrite=overwrite, skeleton=self.skeleton,
                          compresslevel=self.compresslevel)
        except FileExistsError:
            raise FileExistsError(f"{path} exists (pass --overwrite to replace it)") from None
        self._paths[avatar] = path
        self._writers[avatar] = w
        log.info("recording avatar %d to %s", avatar, path)
        return w

    def write(self, frames: np.ndarray) -> None:
        if not len(frames):
            return
        for a, part in by_avatar(self._order.fill(frames)):
            (self._writers.get(a) or self._writer(a)).write(part)

    def flush(self) -> None:
        for w in self._writers.values():
            w.flush()

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        for w in self._writers.values():
            w.close()

    def files(self) -> dict[int, str]:
        return {a: str(p) for a, p in self._paths.items()}

    def outputs(self) -> list[dict]:
        """Every file written (one per avatar, in order of appearance), with its frame count."""
        return [
            {"path": str(self._paths[a]), "frames": w.frames_written}
            for a, w in self._writers.items()
        ]

    def size(self) -> int:
        return sum(w.size_estimate for w in self._writers.values())


__all__ = ["CsvSink", "McapSink", "avatar_path"]
