"""pylsl, imported where a feature needs it, with liblsl's stderr log quieted.

liblsl writes INFO lines to stderr (its config loaded, its build, ...). It reads one config
file, the first of ``$LSLAPICFG``, ``./lsl_api.cfg``, ``~/lsl_api/lsl_api.cfg``,
``/etc/lsl_api/lsl_api.cfg``. Before liblsl reads it we hand it that same file's content (so a
lab's settings, e.g. ``[multicast] ResolveScope`` or ``[lab] KnownPeers``, still apply) plus
``[log] level = -3`` (fatal errors only: the commands report what they see themselves), unless
the file has a ``[log]`` section of its own: then it is left alone and its level holds.
"""

from __future__ import annotations

import os
import types
from pathlib import Path

from ..errors import require_extra

#: liblsl's (loguru's) verbosity while the config has no [log] section: -3 = fatal only.
LOG_LEVEL = -3

_configured = False


def config_file() -> Path | None:
    """The config file liblsl would read, in its order, or None."""
    candidates = []
    env = os.environ.get("LSLAPICFG")
    if env:
        candidates.append(Path(env))
    candidates += [Path("lsl_api.cfg"), Path.home() / "lsl_api" / "lsl_api.cfg",
                   Path("/etc/lsl_api/lsl_api.cfg")]
    for path in candidates:
        if path.is_file() and os.access(path, os.R_OK):
            return path
    return None


def config_content() -> str | None:
    """The config to hand liblsl (the user's plus the log level), or None to leave it be."""
    path = config_file()
    text = "" if path is None else path.read_text(encoding="utf-8", errors="replace")
    if any(line.strip().lower() == "[log]" for line in text.splitlines()):
        return None
    return f"{text}\n[log]\nlevel = {LOG_LEVEL}\n"


def cdll(pylsl: types.ModuleType) -> object:
    """liblsl itself (pylsl >= 1.17: ``pylsl.lib.lib``; 1.16: ``pylsl.pylsl.lib``)."""
    lib = getattr(pylsl, "lib", None)
    return getattr(lib, "lib", lib)


def load(feature: str) -> types.ModuleType:
    """pylsl (``MissingExtra`` with a one-line hint when absent), liblsl configured once."""
    global _configured
    pylsl = require_extra("pylsl", "lsl", feature)
    if not _configured:
        _configured = True
        content = config_content()
        set_content = getattr(cdll(pylsl), "lsl_set_config_content", None)  # liblsl >= 1.16
        if content is not None and set_content is not None:
            set_content(content.encode())
    return pylsl
