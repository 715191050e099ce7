"""``convert``: one capture to another (MCAP <-> CSV, MCAP -> MCAP, CSV -> CSV, BVH -> either;
any of them -> BVH for animation tools; Parquet <-> any of them, docs/DATAFRAME.md).

Reads through ``open_capture`` and writes through ``create_capture``, so every kind the table in
``capture.kinds`` knows converts the same way. CSV output follows the CSV sink's rule: the first
avatar writes ``dst`` exactly, any other avatar k writes ``<stem>.avatar<k><ext>`` next to it.
A dataset CSV carries no avatar index; ``avatar`` sets it for its records.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MocapstreamError
from .kinds import KINDS, CaptureError, capture_kind

#: Log-time spacing of frames without receive times when neither the input nor the caller
#: gives a rate (nothing is recorded as the output's rate then).
DEFAULT_RATE_HZ = 60.0

#: Records read at a time.
BATCH = 1024
#: Records read at a time from an MCAP (binary: larger batches cost nothing).
MCAP_BATCH = 4096


class ConvertOptionError(MocapstreamError, ValueError):
    """Paths or options that cannot go together (the input as output, an option for another
    kind, a skeleton the input contradicts): the command line's fault, status 2 in the CLI.
    Whatever the data does wrong is another error (status 1)."""


def _input_kind(src: str) -> str:
    try:
        return capture_kind(src, what="input format").name
    except CaptureError as exc:
        raise ConvertOptionError(str(exc)) from None


def _output_kind(dst: str) -> Any:
    try:
        return capture_kind(dst, writable=True, what="output format")
    except CaptureError as exc:
        raise ConvertOptionError(str(exc)) from None


def check_paths(src: str, dst: str, *, compression: str = "none",
                foxglove: bool = False, offsets: Any = None, displacement: bool = False,
                lost_sidecar: bool = False) -> None:
    """The mistakes a command line can make, before anything opens (``ConvertOptionError``): an
    unknown kind of input or output, ``compression`` or ``foxglove`` for an output that takes
    none, a BVH output option (``offsets``, ``displacement``, ``lost_sidecar``) for another."""
    _input_kind(src)
    out = _output_kind(dst)
    if compression != "none" and "compression" not in out.write_options:
        raise ConvertOptionError(f"{dst}: --compression applies to .mcap output only")
    if foxglove and "foxglove" not in out.write_options:
        raise ConvertOptionError(f"{dst}: --foxglove applies to .mcap output only")
    for option, given in (("offsets", offsets is not None), ("displacement", displacement),
                          ("lost_sidecar", lost_sidecar)):
        if given and option not in out.write_options:
            raise ConvertOptionError(f"{dst}: --{option.replace('_', '-')} applies to .bvh "
                                     "output only")


def _batches(reader: Any, kind: str) -> tuple[Iterator[np.ndarray], int | None]:
    """The input's batches and an estimate of its frame count (for a progress bar)."""
    if kind == "mcap":
        from ..record import FRAME_DTYPE

        estimate = os.path.getsize(reader.path) // (FRAME_DTYPE.itemsize + 31)
        return _numbered(reader.frames(MCAP_BATCH)), estimate
    if kind == "bvh":
        return reader.frames(BATCH), reader.count()
    if kind == "parquet":
        return reader.frames(MCAP_BATCH), reader.count()
    return reader.frames(BATCH), None


def convert(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    avatar: int | None = None,
    rate_hz: float | None = None,
    progress: Any = None,
    skip_damaged: bool = False,
    compression: str = "none",
    skeleton: str | None = None,
    rotation_order: str | None = None,
    foxglove: bool = False,
    offsets: Any = None,
    displacement: bool = False,
    lost_sidecar: bool = False,
) -> dict:
    """Convert ``src`` to ``dst`` (their kinds from ``capture.kinds``); returns a summary dict
    (``frames``, ``per_avatar``, ``files``: avatar -> file written, and for MCAP input
    ``input_closed`` / ``damaged`` / ``damage_text``, for BVH input ``skeleton`` /
    ``rotation_order`` / ``per_joint_translation``).

    A BVH motion file becomes records by the forward kinematics of a live BVH stream, with the
    skeleton and rotation order the file states; ``skeleton`` / ``rotation_order`` that
    contradict it are refused (``BvhSettingsError``); they apply to BVH input only. The rate
    the input states (a BVH file's Frame Time, a rate in a CSV's name) goes into an MCAP's
    session metadata and spaces the log times of frames without receive times; ``rate_hz``
    does when the input states none (and is recorded as the output's rate; None: 60 Hz
    spacing, no rate recorded). Records without frame numbers (an MCAP of a stream that
    had none) are numbered by their position in their avatar's stream.

    The output appears only when complete (``output_files.StagedOutputs``): a failure or an
    interruption leaves no output, and an existing ``dst`` stays as it was. A damaged MCAP
    chunk stops the conversion (``McapFormatError``) unless ``skip_damaged``; then the
    summary's ``damaged`` says what was skipped. ``progress``: an object whose ``total`` is
    set to the estimated frame count and whose ``update(n)`` is called after each batch.
    Warnings (a torn last row, an MCAP not closed) go through ``warnings``.

    ``foxglove`` (MCAP output): each avatar's Foxglove transforms and figure too
    (``capture.mcap_scene``), for the input's skeleton, with the frames' log times: receive
    times where known, else frame numbers at the rate. Needs the ``foxglove`` extra: without it
    ``MissingExtra`` is raised before anything is opened.

    BVH output (``capture.bvh_writer``, docs/BVH_EXPORT.md): one file per avatar (as CSV), the
    input's skeleton (``skeleton``, when given, must agree with what the input states),
    ``rotation_order`` the order written (default YXZ; for BVH input the file's own order is
    read whatever it says), ``offsets`` (``median`` by default, ``first``, ``standard``),
    ``displacement`` (6 channels on every joint), ``lost_sidecar`` (the Lost flags next to each
    file); Frame Time from the rate the input states, else ``rate_hz``. The summary's
    ``bvh_output`` says per avatar what was written (rate, offsets, held NaN values, sidecar).
    """
    from .open import create_capture, open_capture
    from .output_files import StagedOutputs, check_output

    src, dst = str(src), str(dst)
    if Path(src).resolve() == Path(dst).resolve():
        raise ConvertOptionError("input and output are the same file")
    check_paths(src, dst, compression=compression, foxglove=foxglove, offsets=offsets,
                displacement=displacement, lost_sidecar=lost_sidecar)
    if foxglove:
        from .mcap_scene import scene_schemas

        scene_schemas("convert --foxglove")  # the extra, before anything is opened
    in_kind = _input_kind(src)
    out_kind = _output_kind(dst).name
    bvh_out = out_kind == "bvh"
    if "parquet" in (in_kind, out_kind):  # the extra, before anything is opened
        from .parquet import require_parquet

        require_parquet(f"{'reading' if in_kind == 'parquet' else 'writing'} Parquet")
    if in_kind != "bvh" and not bvh_out and (skeleton is not None or rotation_order is not None):
        raise ConvertOptionError(f"{src}: a skeleton or rotation order applies to BVH input or "
                                 "output only")
    options: dict[str, Any] = {"avatar": avatar}
    bvh: dict[str, Any] | None = None
    if bvh_out:  # the order is the one written; the input's skeleton must be the one asked
        bvh = {"rotation_order": rotation_order or "YXZ", "offsets": offsets or "median",
               "displacement": displacement, "lost_sidecar": lost_sidecar,
               "skeleton": skeleton}
    if in_kind == "bvh":
        options.update(skeleton=skeleton, rotation_order=None if bvh_out else rotation_order)
        reader = open_capture(src, kind=in_kind, **options)  # refuses a contradiction
        check_output(dst, overwrite=overwrite)  # before reading frames: the error names dst
    else:
        check_output(dst, overwrite=overwrite)  # before anything is read: the error names dst
        if in_kind == "mcap":
            options.update(avatar=None, skip_damaged=skip_damaged)  # every avatar
        reader = open_capture(src, kind=in_kind, **options)
    with reader:
        return _convert(reader, in_kind, src, dst, out_kind, overwrite=overwrite,
                        rate_hz=rate_hz, progress=progress, compression=compression,
                        staging=StagedOutputs(overwrite=overwrite),
                        create_capture=create_capture, foxglove=foxglove, bvh=bvh)


def _bvh_settings(reader: Any, src: str, bvh: dict[str, Any], rate_hz: float) -> dict[str, Any]:
    """The BVH sink's options: the skeleton the input states (one asked that contradicts it is
    refused), the rate it states, else ``rate_hz``."""
    stated = reader.metadata.get("skeleton")
    asked = bvh["skeleton"]
    if asked is not None and stated is not None and stated != asked:
        raise ConvertOptionError(f"{src} states the {stated} skeleton, not {asked} as asked; "
                                 "leave --skeleton out to use the input's")
    return {**bvh, "skeleton": asked or stated or "axis-studio",
            "rate_hz": reader.rate_hz or rate_hz}


def _convert(reader: Any, in_kind: str, src: str, dst: str, out_kind: str, *, overwrite: bool,
             rate_hz: float | None, progress: Any, compression: str, staging: Any,
             create_capture: Any, foxglove: bool = False,
             bvh: dict[str, Any] | None = None) -> dict:
    given_rate = rate_hz
    rate_hz = DEFAULT_RATE_HZ if rate_hz is None else rate_hz
    batches, estimate = _batches(reader, in_kind)
    if progress is not None:
        progress.total = estimate
    per_avatar: dict[int, int] = {}
    metadata: dict[str, str] = {"converted_from": os.path.basename(src)}
    known_rate: float | None = None
    if in_kind == "bvh":
        meta = reader.metadata
        metadata.update(skeleton=meta["skeleton"], rotation_order=meta["rotation_order"],
                        records_from=f"BVH poses by forward kinematics "
                                     f"({meta['rotation_order']})")
        known_rate = reader.rate_hz
    elif in_kind == "csv":
        from .csv_info import rate_from_name

        known_rate = rate_from_name(src)
    if known_rate:  # the rate the input states (Frame Time, a rate in a CSV's name) goes
        metadata["rate_hz"] = f"{known_rate:g}"  # along, as replay and info read it
        rate_hz = known_rate
    elif given_rate is not None and not reader.rate_hz:
        # an input that states no rate and has no receive times to give one: the caller's
        # word is recorded, so replay and info read it back instead of guessing
        metadata["rate_hz"] = f"{given_rate:g}"
        known_rate = given_rate
    names: dict[int, str] = {}
    if in_kind == "mcap":
        # the source's session metadata and avatar names travel along
        first = next(batches, None)
        meta = reader.metadata
        metadata.update(_provenance(meta["session"]))
        names = dict(meta["avatar_names"])
        batches = _chain(first, batches)
    elif in_kind == "parquet":  # its session and avatar names travel along, as an MCAP's
        session = reader.metadata["session"]
        # what the output states itself is not repeated as provenance
        stated_again = {"skeleton", "rate_hz", "avatar", "avatar_name"}
        if out_kind == "parquet":
            stated_again.add("source")
        metadata.update(_provenance(session, stated_again))
        names = dict(reader.metadata.get("avatar_names") or {})
    if in_kind in ("mcap", "parquet") and reader.rate_origin == "recorded rate":
        # frames without receive times whose rate an earlier convert recorded: it goes along
        rate_hz = known_rate = reader.rate_hz or rate_hz
        metadata["rate_hz"] = f"{rate_hz:g}"
    sink: Any = None
    n = 0
    try:
        if out_kind == "mcap":
            # frames without receive times (a dataset CSV) get log times spaced at ``rate_hz``
            # the input's skeleton goes along (a legacy take stays legacy, Spine3 and all)
            sink = create_capture(dst, staging=staging, metadata=metadata, rate_hz=rate_hz,
                                  compression=compression, names=names or None,
                                  skeleton=reader.metadata.get("skeleton"),
                                  foxglove=True if foxglove else None)
        elif bvh is not None:
            sink = create_capture(dst, overwrite=overwrite, staging=staging,
                                  **_bvh_settings(reader, src, bvh, rate_hz))
        elif "metadata" in KINDS[out_kind].write_options:  # Parquet: the session goes along
            stated = reader.metadata.get("session") or {}
            if "source" in stated:  # where the frames came from, under the MCAP's own name
                metadata.setdefault("source", stated["source"])
            sink = create_capture(dst, overwrite=overwrite, staging=staging, metadata=metadata,
                                  skeleton=reader.metadata.get("skeleton"),
                                  rate_hz=known_rate or reader.rate_hz, names=names or None)
        else:
            sink = create_capture(dst, overwrite=overwrite, staging=staging,
                                  skeleton=reader.metadata.get("skeleton"))
        for b in batches:
            sink.write(b)
            n += len(b)
            for a, c in zip(*np.unique(b["avatar"], return_counts=True), strict=True):
                per_avatar[int(a)] = per_avatar.get(int(a), 0) + int(c)
            if progress is not None:
                progress.update(len(b))
        if n == 0:  # an output with nothing in it would only hide that the input was empty
            raise MocapstreamError(f"{src} holds no frames: {dst} not written")
        summary: dict[str, Any] = {
            "input": src,
            "output": dst,
            "frames": n,
            "per_avatar": {str(a): c for a, c in sorted(per_avatar.items())},
        }
        sink.close(summary)
        staging.commit()
    except BaseException:  # failed or interrupted (Ctrl-C, SIGTERM): leave no output
        if sink is not None:
            with contextlib.suppress(Exception):
                sink.close({"frames": n, "stop_reason": "failed"})
        staging.abort()
        raise
    summary["files"] = {str(a): p for a, p in sink.files().items()}
    if bvh is not None:
        summary["bvh_output"] = sink.summary()
        summary["rate_origin"] = reader.rate_origin or "rate_hz"
    if in_kind == "bvh":
        meta = reader.metadata
        summary["skeleton"], summary["rotation_order"] = meta["skeleton"], meta["rotation_order"]
        summary["per_joint_translation"] = meta["per_joint_translation"]
    if in_kind == "mcap":
        summary["input_closed"] = reader.closed
        summary["damaged"] = reader.damage_summary()
        summary["damage_text"] = reader.damage_text()
    return summary


def _provenance(session: dict[str, str], skip: set[str] | frozenset[str] = frozenset()
                ) -> dict[str, str]:
    """The input's session as the output's provenance: ``source.<key>`` for each of its keys,
    one level only (a key already ``source.<key>``, from an earlier conversion, is kept as it is
    and wins over a key it would repeat), without the keys in ``skip``."""
    out = {k: v for k, v in session.items() if k.startswith("source.")}
    for k, v in session.items():
        if not k.startswith("source.") and k not in skip:
            out.setdefault(f"source.{k}", v)
    return out


def _numbered(batches: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """Records without frame numbers (an MCAP made before the receiver numbered such streams by
    arrival) numbered by their position in their avatar's stream, in every output format."""
    from ..framenumbers import OrderNumbers

    order = OrderNumbers()
    for b in batches:
        yield order.fill(b)


def _chain(first: np.ndarray | None, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    if first is not None:
        yield first
    yield from rest


__all__ = ["ConvertOptionError", "check_paths", "convert"]
