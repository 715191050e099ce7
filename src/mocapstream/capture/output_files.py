"""Output paths: checked before any work starts, and files that appear only when complete.

Two rules for every command that writes a capture:

- **Errors about the output name the output**, before anything is read or received:
  ``check_output`` refuses a missing directory, a path that is a directory, an existing file
  (unless ``overwrite``) and a directory it cannot create files in (tried for real, so it also
  holds for root and read-only file systems).
- **Nothing half-written under the final name** (``convert``): ``StagedOutputs`` writes each file
  under a hidden name in the target's directory (``.<stem>.<random>.partial<ext>``: same file
  system, same extension) and renames it into place only when every file is complete. On any
  failure or interruption ``abort`` removes them: no output is left, and an existing file that
  ``overwrite`` would replace stays untouched until the new one is complete. Only a SIGKILL can
  leave a ``.partial`` file behind (never under the final name).

A recording is the opposite case: it must be readable under its final name while it runs (a
SIGKILL keeps every flushed frame), so ``record`` checks the output first and opens it only once
its source is receiving.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

from ..errors import MocapstreamError
from .kinds import split_name


class OutputError(MocapstreamError):
    """The output cannot be written; the message starts with the output path."""


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def check_output(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Refuse an output that cannot be written, with the path in the message (``OutputError``;
    ``FileExistsError`` for an existing file without ``overwrite``)."""
    out = Path(path)
    if out.is_dir():
        raise OutputError(f"{out}: is a directory (give a file name to write)")
    parent = out.parent
    if not parent.exists():
        raise OutputError(f"{out}: directory {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{out}: {parent} is not a directory")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    stem, ext = split_name(out)
    try:  # the only check that tells: root passes os.access() on a read-only file system
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{stem}.", suffix=f".probe{ext}")
    except OSError as exc:
        raise OutputError(f"{out}: cannot create files in {parent} ({_why(exc)})") from exc
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return out


def _mode_for(out: Path) -> int:
    """The permission bits ``out`` keeps (when it exists) or would get from ``open`` now."""
    try:
        return stat.S_IMODE(out.stat().st_mode)
    except OSError:
        umask = os.umask(0o022)
        os.umask(umask)
        return 0o666 & ~umask


class StagedOutputs:
    """Hidden working files renamed to their final paths by ``commit``, removed by ``abort``."""

    def __init__(self, *, overwrite: bool = False) -> None:
        self.overwrite = overwrite
        self._staged: dict[Path, Path] = {}  # final -> working file

    def stage(self, final: str | os.PathLike[str]) -> Path:
        """A new empty working file for ``final`` (checked with ``check_output`` first)."""
        out = check_output(final, overwrite=self.overwrite)
        if out in self._staged:
            raise ValueError(f"{out}: staged twice")
        stem, ext = split_name(out)
        try:
            fd, work = tempfile.mkstemp(dir=out.parent, prefix=f".{stem}.", suffix=f".partial{ext}")
        except OSError as exc:
            raise OutputError(f"{out}: cannot create files in {out.parent} ({_why(exc)})") from exc
        try:  # mkstemp makes it owner-only: give it the mode the file would have had
            os.fchmod(fd, _mode_for(out))
        finally:
            os.close(fd)
        self._staged[out] = Path(work)
        return Path(work)

    @property
    def finals(self) -> list[Path]:
        return list(self._staged)

    def commit(self) -> None:
        """Move every working file to its final path (all were written and closed).

        Without ``overwrite`` a file that appeared meanwhile is never replaced (a hard link
        refuses an existing name atomically). Several files are moved one by one: a failure
        part-way leaves the ones already moved in place and removes the rest."""
        for out, work in list(self._staged.items()):
            try:
                if self.overwrite:
                    os.replace(work, out)
                else:
                    os.link(work, out)
                    os.unlink(work)
            except FileExistsError:  # appeared while we worked: not ours to replace
                self.abort()
                raise FileExistsError(f"{out} exists (pass --overwrite to replace it)") from None
            except OSError as exc:
                self.abort()
                raise OutputError(f"{out}: cannot move the finished file in ({_why(exc)})") from exc
            del self._staged[out]

    def abort(self) -> None:
        """Remove every working file not yet committed."""
        for work in self._staged.values():
            with contextlib.suppress(OSError):
                os.unlink(work)
        self._staged.clear()


__all__ = ["OutputError", "StagedOutputs", "check_output", "split_name"]
