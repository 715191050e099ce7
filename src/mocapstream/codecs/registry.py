"""The codec registry: one ``Codec`` per wire format, the only place format names are known.

Why: the framer, the receiver, the replay packetiser, ``skeleton_for`` and the command
line's ``--format`` choices all need the same facts about a format (its start token, whether the
wire numbers frames, the records it yields, its default skeleton, its encoder). They look them up
here, so adding a format is one codec module and one ``register`` call below.

Every codec takes the same keywords, with the same meaning:

- decode side: ``skeleton`` (None: the format's own, see ``default_skeleton``), ``rotation_order``
  (BVH Euler order; Calc records carry quaternions, so Calc ignores it) and ``allow_nonfinite``
  (keep NaN / inf floats; BVH payloads must be finite whatever it says);
- encode side: the same three plus ``avatar_name``, and the format's own keywords listed in
  ``Codec.encode_options`` (e.g. Calc's ``field_mask``, BVH's ``with_disp``).

The common keywords are accepted by every codec, so code that loops over ``FORMATS`` can pass
them all; where one has no effect the paragraph above says so. Any other keyword raises
``TypeError`` naming the codec and the keywords it takes.

A codec module provides three functions with those keywords: ``decode_named(data, ...)`` ->
(records of the codec's dtype, {avatar index: name}), ``decode_records_into(data, out, *,
recv_mono_ns, recv_wall_ns, ...)`` -> count (in the Calc modules, another name of
``decode_into``) and ``encode_records(records, ...)`` -> one packet per record. The codec
modules' own older functions (``bvh.decode(data, order, skeleton)`` -> Poses,
``calc.encode(frame)`` ...) keep their signatures for existing callers. Sans-IO.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from types import ModuleType
from typing import Any

import numpy as np

from ..skeleton import AXIS_STUDIO
from ..skeleton import get as get_skeleton

#: Keywords every codec's decode side takes.
DECODE_OPTIONS = ("skeleton", "rotation_order", "allow_nonfinite")
#: Keywords every codec's encode side takes (each codec adds its own, ``encode_options``).
ENCODE_OPTIONS = (*DECODE_OPTIONS, "avatar_name")


@dataclass(frozen=True)
class Codec:
    """One wire format: facts about it and its sans-IO decode / encode entry points.

    ``start_token``: the bytes every frame starts with (b"" for a text format cut at ``||``).
    ``poses``: the records are ``POSE_DTYPE`` (BVH: translation, Euler angles, quaternions), else
    ``FRAME_DTYPE`` (Calc: the sensor record). ``numbered``: the wire carries a frame number (the
    legacy BVH header and the text form do not; their decoders give frame -1). ``batched``: the
    live receiver stages full frames of this format and decodes them in batches
    (``codecs.calc_batch``). ``default_skeleton``: the skeleton a stream of this format is read
    with when none is given (Axis Neuron's formats: legacy).
    """

    name: str
    module_name: str
    start_token: bytes
    poses: bool
    numbered: bool
    default_skeleton: str
    description: str
    encode_options: tuple[str, ...] = ()
    text: bool = False
    batched: bool = False
    #: encoder keywords fixed by this entry (bvh and bvh-legacy share one module)
    fixed: tuple[tuple[str, Any], ...] = field(default=())

    # --- facts ---------------------------------------------------------------------------

    @cached_property
    def module(self) -> ModuleType:
        """The codec module (imported on first use, then remembered)."""
        return importlib.import_module(f"{__package__}.{self.module_name}")

    @property
    def dtype(self) -> np.dtype:
        """The record dtype ``decode`` returns and ``encode`` takes."""
        if self.poses:
            from .bvh import POSE_DTYPE

            return POSE_DTYPE
        from ..record import FRAME_DTYPE

        return FRAME_DTYPE

    @property
    def options(self) -> tuple[str, ...]:
        """Every keyword ``encode`` takes (``decode`` takes ``DECODE_OPTIONS``)."""
        return (*ENCODE_OPTIONS, *self.encode_options)

    @property
    def frame_length(self) -> Callable[..., int | None]:
        """``frame_length(buf, offset=0)``: bytes of the frame at ``offset``, None while more
        bytes are needed; raises a DecodeError for an invalid frame start. Text formats have no
        length (the framer cuts them at ``||``): calling this raises TypeError."""
        if self.text:
            raise TypeError(f"{self.name} is text cut at '||': it has no frame_length")
        return self.module.frame_length

    def skeleton(self, skeleton: Any = None) -> Any:
        """``skeleton`` as a Skeleton, or this format's default when None."""
        from ..skeleton import get

        return get(self.default_skeleton if skeleton is None else skeleton)

    # --- decode --------------------------------------------------------------------------

    def _decode_kw(self, skeleton: Any, rotation_order: str, allow_nonfinite: bool) -> dict:
        return {"skeleton": self.skeleton(skeleton), "rotation_order": rotation_order,
                "allow_nonfinite": allow_nonfinite}

    def decode(self, data: Any, *, skeleton: Any = None, rotation_order: str = "YXZ",
               allow_nonfinite: bool = False) -> np.ndarray:
        """Every frame in ``data`` (whole frames back to back) as records of ``dtype``."""
        return self.decode_named(data, skeleton=skeleton, rotation_order=rotation_order,
                                 allow_nonfinite=allow_nonfinite)[0]

    def decode_named(self, data: Any, *, skeleton: Any = None, rotation_order: str = "YXZ",
                     allow_nonfinite: bool = False) -> tuple[np.ndarray, dict[int, str]]:
        """``decode`` plus the avatar names the frames carry ({avatar index: name})."""
        return self.module.decode_named(
            data, **self._decode_kw(skeleton, rotation_order, allow_nonfinite))

    def decode_into(self, data: Any, out: np.ndarray, *, recv_mono_ns: int = 0,
                    recv_wall_ns: int = 0, skeleton: Any = None, rotation_order: str = "YXZ",
                    allow_nonfinite: bool = False) -> int:
        """Decode every frame of ``data`` into ``out[:k]`` (records of ``dtype``), stamping the
        receive times; returns k. ValueError when ``out`` is too short."""
        return self.module.decode_records_into(
            data, out, recv_mono_ns=recv_mono_ns, recv_wall_ns=recv_wall_ns,
            **self._decode_kw(skeleton, rotation_order, allow_nonfinite))

    # --- encode --------------------------------------------------------------------------

    def _encode_kw(self, options: dict) -> dict:
        unknown = set(options) - set(self.options)
        if unknown:
            raise TypeError(
                f"{self.name} encode takes no {', '.join(sorted(unknown))}; it takes "
                f"{', '.join(self.options)}"
            )
        kw = dict(options)
        kw["skeleton"] = self.skeleton(kw.get("skeleton"))
        kw.setdefault("rotation_order", "YXZ")
        kw.setdefault("allow_nonfinite", False)
        kw.setdefault("avatar_name", "")
        kw.update(self.fixed)
        return kw

    def encode_batch(self, records: np.ndarray, **options: Any) -> list[bytes]:
        """One packet per record of ``dtype`` (avatar index and frame number from the record);
        ``options`` are ``options`` (see the module docstring)."""
        return self.module.encode_records(records, **self._encode_kw(options))

    def encode(self, records: np.ndarray, **options: Any) -> bytes:
        """Every record's frame, back to back (what ``decode`` reads back)."""
        return b"".join(self.encode_batch(records, **options))


#: Format name (as the command line spells it) -> its Codec.
FORMATS: dict[str, Codec] = {}


def register(codec: Codec) -> Codec:
    """Add a format. Its module must provide ``decode_named``, ``decode_records_into``,
    ``encode_records`` and, for a binary format, ``frame_length``."""
    if codec.name in FORMATS:
        raise ValueError(f"format {codec.name!r} is already registered")
    FORMATS[codec.name] = codec
    return codec


def skeleton_for(format: str, skeleton: Any = None) -> Any:
    """The skeleton a stream of ``format`` is read (or sent) with: ``skeleton`` when given, else
    the format's own (``Codec.default_skeleton``): legacy for Axis Neuron's formats (Axis
    Neuron broadcasts the legacy skeleton, Spine3 and no Neck1), Axis Studio for the others.
    The one place this default is decided (Receiver, ReplayServer and the CLI use it); reading a
    legacy stream as Axis Studio's puts the shoulders 10-12 cm off. An unknown format name
    gives Axis Studio's (the caller's own check refuses the name)."""
    if skeleton is not None:
        return get_skeleton(skeleton)
    codec = FORMATS.get(format)
    return codec.skeleton() if codec is not None else AXIS_STUDIO


def get(name: str) -> Codec:
    """The codec of ``name``; ValueError naming the known formats otherwise."""
    try:
        return FORMATS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown format {name!r}; known: {', '.join(FORMATS)}") from None


_CALC_ENCODE = ("device", "field_mask", "version", "lost_as", "n_segments", "unknown_lost")
_BVH_ENCODE = ("with_disp", "with_reference", "version")

register(Codec(
    "calc", "calc", b"\xcf\xdc", poses=False, numbered=True, default_skeleton="axis-studio",
    description="Axis Studio's Calc broadcast (sensor records, PNS / PNL)",
    encode_options=_CALC_ENCODE, batched=True,
))
register(Codec(
    "calc-legacy", "calc_legacy", b"\xff\x88", poses=False, numbered=True,
    default_skeleton="legacy", description="Axis Neuron's older Calc (0x88FF), Lost unknown",
    encode_options=("version", "n_segments"),
))
register(Codec(
    "bvh", "bvh", b"\xff\xdd", poses=True, numbered=True, default_skeleton="axis-studio",
    description="BVH binary, Axis Studio's 1.1 / 2.x header", encode_options=_BVH_ENCODE,
    fixed=(("header", "bvh"),),
))
register(Codec(
    "bvh-legacy", "bvh", b"\xff\xdd", poses=True, numbered=False, default_skeleton="legacy",
    description="BVH binary, Axis Neuron's header (no frame number)",
    encode_options=_BVH_ENCODE, fixed=(("header", "bvh-legacy"),),
))
register(Codec(
    "bvh-string", "bvh_string", b"", poses=True, numbered=False, default_skeleton="legacy",
    description="Axis Neuron's BVH text frames", encode_options=(*_BVH_ENCODE[:2], "decimals"),
    text=True,
))


__all__ = ["DECODE_OPTIONS", "ENCODE_OPTIONS", "FORMATS", "Codec", "get", "register",
           "skeleton_for"]
