"""CURVE key files: made and read in ZeroMQ's certificate format (``zmq.auth``), checked hard.

``generate_keys(dir, name)`` writes ``NAME.key`` (the public key: give it away) and
``NAME.key_secret`` (public and secret key: it never leaves its machine), the secret with mode
0600 whatever the umask. ``load_secret`` refuses a secret file that group or others may read
(``mode & 0o077``), as OpenSSH does with a private key: a secret others can read is no secret.
Every refusal is a ``KeyFileError`` naming the file and what to do.
"""

from __future__ import annotations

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

PathLike = str | os.PathLike[str]


class KeyFileError(MocapstreamError, ValueError):
    """A key file that is missing, unreadable, malformed, of the wrong kind or too open."""


def _decode(key: bytes | None, path: Path, what: str) -> bytes:
    if key is None or len(key) != 40:
        raise KeyFileError(f"{path}: the {what} is not a 40-character Z85 CURVE key")
    try:
        raw = z85.decode(key)
    except (ValueError, KeyError, TypeError):
        raise KeyFileError(f"{path}: the {what} is not valid Z85") from None
    if len(raw) != 32:
        raise KeyFileError(f"{path}: the {what} is not a 32-byte CURVE key")
    return key


def _read(path: PathLike) -> tuple[Path, bytes, bytes | None]:
    p = Path(path)
    if p.is_dir():
        raise KeyFileError(f"{p}: is a directory, not a key file")
    if not p.exists():
        raise KeyFileError(f"{p}: no such key file; make one with 'mocapstream keys generate'")
    try:
        public, secret = zmq.auth.load_certificate(p)
    except ValueError:
        raise KeyFileError(f"{p}: not a ZeroMQ certificate (no public-key line)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{p}: cannot read the key file ({exc})") from None
    return p, _decode(public, p, "public key"), secret


def check_secret_mode(path: PathLike) -> None:
    """Raise ``KeyFileError`` when group or others may read or write the secret file."""
    p = Path(path)
    try:
        mode = stat.S_IMODE(os.stat(p).st_mode)
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read the key file ({exc.strerror or exc})") from None
    if mode & SECRET_FORBIDDEN_MODE:
        raise KeyFileError(
            f"{p}: secret key file has mode {mode:04o}, readable beyond its owner; "
            f"run 'chmod 600 {p}' (or make a new key pair: it may have been copied)"
        )


def load_secret(path: PathLike) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys of a ``NAME.key_secret`` file, its mode checked."""
    p, public, secret = _read(path)
    if secret is None:
        raise KeyFileError(
            f"{p}: holds no secret key (a public key file?); give the NAME{SECRET_SUFFIX} file"
        )
    check_secret_mode(p)
    return public, _decode(secret, p, "secret key")


def load_public(path: PathLike) -> bytes:
    """The Z85 public key of a ``NAME.key`` file; a file with a secret in it is refused (it is
    not the file to hand around)."""
    p, public, secret = _read(path)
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
    ``overwrite`` (``FileExistsError``).
    """
    if not name or "/" in name or name.startswith(".") or os.sep in name:
        raise ValueError(f"key name {name!r}: give a plain file name, e.g. the host's name")
    d = Path(directory)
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
    """(usable public keys, one message per ``*.key`` file that could not be used)."""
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
