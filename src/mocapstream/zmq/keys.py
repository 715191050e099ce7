"""CURVE key files: made and read in ZeroMQ's certificate format (``zmq.auth``), checked hard.

``generate_keys(dir, name)`` writes ``NAME.key`` (the public key: give it away) and
``NAME.key_secret`` (public and secret key: it never leaves its machine), the secret with mode
0600 whatever the umask. ``load_secret`` refuses a secret file that group or others may read
(``mode & 0o077``), as OpenSSH does with a private key: a secret others can read is no secret.
Every refusal is a ``KeyFileError`` naming the file and what to do.
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path

import zmq.auth
from zmq.utils import z85

from ..errors import MocapstreamError

PUBLIC_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"
#: Permission bits a secret file must not have.
SECRET_FORBIDDEN_MODE = 0o077
#: Whether the mode bits mean anything: on Windows ``st_mode`` is 0o666 or 0o444 whatever the
#: file's ACL, so the check would refuse every secret; there the ACL is the user's job.
CHECK_SECRET_MODE = os.name != "nt"
#: A key file is about 300 bytes; more than this is not one (and is not read whole).
MAX_KEY_FILE_BYTES = 64 << 10

PathLike = str | os.PathLike[str]


class KeyFileError(MocapstreamError, ValueError):
    """A key file that is missing, unreadable, malformed, of the wrong kind or too open."""


def _decode(key: bytes | None, path: Path, what: str) -> bytes:
    if key is None or len(key) != 40:
        raise KeyFileError(f"{path}: the {what} is not a 40-character Z85 CURVE key")
    try:
        raw = z85.decode(key)
    except Exception:  # KeyError, TypeError, struct.error (a value over 2**32), ...: all "bad"
        raise KeyFileError(f"{path}: the {what} is not valid Z85") from None
    if len(raw) != 32:
        raise KeyFileError(f"{path}: the {what} is not a 32-byte CURVE key")
    return key


def _parse(data: bytes, path: Path) -> tuple[bytes, bytes | None]:
    """(public, secret or None) of a certificate's bytes, read as ``zmq.auth.load_certificate``
    reads them (``public-key = "..."`` / ``secret-key = "..."`` lines, ``#`` comments)."""
    public = secret = None
    for line in data.splitlines():
        line = line.strip()
        if line.startswith(b"#") or b"=" not in line:
            continue
        value = line.split(b"=", 1)[1].strip(b" \t'\"")
        if line.startswith(b"public-key") and public is None:
            public = value
        elif line.startswith(b"secret-key") and secret is None:
            secret = value
    if public is None:
        raise KeyFileError(f"{path}: not a ZeroMQ certificate (no public-key line)")
    return public, secret


def _read(path: PathLike) -> tuple[Path, bytes, bytes | None, int]:
    """(path, public, secret or None, st_mode) of a key file opened once: the mode is
    ``os.fstat`` of the descriptor read, so the mode checked is the file read (a symlink is
    followed: its target's mode counts)."""
    p = Path(path)
    try:
        # O_NONBLOCK: a FIFO (or a device) named like a key must not block the open for ever
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
        with open(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if stat.S_ISDIR(st.st_mode):
                raise IsADirectoryError
            if not stat.S_ISREG(st.st_mode):
                raise KeyFileError(f"{p}: not a regular file, not a key file")
            data = f.read(MAX_KEY_FILE_BYTES + 1)
    except IsADirectoryError:
        raise KeyFileError(f"{p}: is a directory, not a key file") from None
    except FileNotFoundError:
        raise KeyFileError(f"{p}: no such key file; make one with 'mocapstream keys generate'"
                           ) from None
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read the key file ({exc.strerror or exc})") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{p}: not a ZeroMQ certificate (over {MAX_KEY_FILE_BYTES} bytes)")
    public, secret = _parse(data, p)
    return p, _decode(public, p, "public key"), secret, st.st_mode


def _check_mode(p: Path, st_mode: int) -> None:
    if not CHECK_SECRET_MODE:
        return
    mode = stat.S_IMODE(st_mode)
    if mode & SECRET_FORBIDDEN_MODE:
        raise KeyFileError(
            f"{p}: secret key file has mode {mode:04o}, readable beyond its owner; "
            f"run 'chmod 600 {p}' (or make a new key pair: it may have been copied)"
        )


def check_secret_mode(path: PathLike) -> None:
    """Raise ``KeyFileError`` when group or others may read or write the secret file (never
    on Windows, where the mode bits say nothing of the file's ACL)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read the key file ({exc.strerror or exc})") from None
    _check_mode(p, st.st_mode)


def load_secret(path: PathLike) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys of a ``NAME.key_secret`` file, its mode checked on the
    descriptor it is read from."""
    p, public, secret, mode = _read(path)
    if secret is None:
        raise KeyFileError(
            f"{p}: holds no secret key (a public key file?); give the NAME{SECRET_SUFFIX} file"
        )
    _check_mode(p, mode)
    return public, _decode(secret, p, "secret key")


def load_public(path: PathLike) -> bytes:
    """The Z85 public key of a ``NAME.key`` file; a file with a secret in it is refused (it is
    not the file to hand around)."""
    p, public, secret, _ = _read(path)
    if secret is not None:
        raise KeyFileError(
            f"{p}: is a secret key file; give the server's public key file (NAME{PUBLIC_SUFFIX}),"
            " and keep the secret on its machine"
        )
    return public


def key_paths(directory: PathLike, name: str) -> tuple[Path, Path]:
    """(public, secret) paths of key pair ``name`` in ``directory``."""
    d = Path(directory)
    return d / f"{name}{PUBLIC_SUFFIX}", d / f"{name}{SECRET_SUFFIX}"


def generate_keys(directory: PathLike, name: str, *, overwrite: bool = False) -> tuple[Path, Path]:
    """Write a new CURVE key pair ``NAME.key`` / ``NAME.key_secret`` into ``directory`` (made,
    mode 0700, if missing); returns (public, secret) paths.

    The files are written in a private temporary directory and moved into place, so the secret
    is never readable by others, not even for a moment; existing files are kept unless
    ``overwrite`` (``FileExistsError``); a ``directory`` that is a file is
    ``NotADirectoryError``.
    """
    if not name or "/" in name or name.startswith(".") or os.sep in name:
        raise ValueError(f"key name {name!r}: give a plain file name, e.g. the host's name")
    d = Path(directory)
    if d.exists() and not d.is_dir():  # else mkdir's FileExistsError: "pass --overwrite"
        raise NotADirectoryError(errno.ENOTDIR, "not a directory", str(d))
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    public, secret = key_paths(d, name)
    if not overwrite:
        for p in (public, secret):
            if p.exists():
                raise FileExistsError(f"{p} exists; pass --overwrite to replace it")
    with tempfile.TemporaryDirectory(dir=d, prefix=".keys-") as tmp:  # mode 0700
        made_public, made_secret = zmq.auth.create_certificates(tmp, name)
        os.chmod(made_secret, 0o600)
        os.chmod(made_public, 0o644)
        os.replace(made_secret, secret)
        os.replace(made_public, public)
    return public, secret


def scan_allow_dir(directory: PathLike) -> tuple[dict[bytes, bool], list[str]]:
    """(usable public keys, one message per ``*.key`` file that could not be used: skipped,
    never an exception, so one bad file neither stops a publisher nor hides the others)."""
    d = Path(directory)
    if not d.is_dir():
        raise KeyFileError(f"{d}: not a directory of allowed public keys")
    keys: dict[bytes, bool] = {}
    bad: list[str] = []
    for p in sorted(d.glob(f"*{PUBLIC_SUFFIX}")):
        try:
            keys[load_public(p)] = True
        except KeyFileError as exc:
            bad.append(str(exc))
        except Exception as exc:  # whatever a file holds, the others still count
            bad.append(f"{p}: not a usable key file ({type(exc).__name__}: {exc})")
    return keys, bad


def dir_signature(directory: PathLike) -> tuple[tuple[str, int, int], ...]:
    """What changes when a key file is added, removed or rewritten (names, mtimes, sizes)."""
    out = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return ()
    for e in entries:
        if e.name.endswith(PUBLIC_SUFFIX):
            try:
                st = e.stat()
            except OSError:
                continue
            out.append((e.name, st.st_mtime_ns, st.st_size))
    return tuple(sorted(out))


__all__ = [
    "PUBLIC_SUFFIX",
    "SECRET_SUFFIX",
    "KeyFileError",
    "check_secret_mode",
    "dir_signature",
    "generate_keys",
    "key_paths",
    "load_public",
    "load_secret",
    "scan_allow_dir",
]
