"""The structure docs/ARCHITECTURE.md draws, checked: imports point down the layers, format names
are known only to the codec registry, and the docs and code cite only what a clone has.

(That nothing outside ``capture/kinds.py`` tests a file extension is checked in
tests/test_capture_api.py.)
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from mocapstream.codecs import FORMATS

from .conftest import REPO

#: The source tree, not the installed package (an install adds the fixtures as package data).
SRC = REPO / "src" / "mocapstream"

#: Layer of each top-level module or package of mocapstream; a module may import its own
#: package and lower layers only. live, capture and zmq are siblings: none imports another.
LAYERS: dict[str, int] = {
    "errors": 0, "skeleton": 0, "quat": 0, "framenumbers": 0,
    "record": 1, "tpose": 1,
    "synth": 2,
    "codecs": 3,
    "live": 4, "capture": 4, "zmq": 4,
    "replay": 5,
    "cli": 6,
    "__main__": 7,
}
#: Imports against the layers, each with its reason.
ALLOWED_UP = {
    # skeleton.for_format is kept for callers; the registry decides (imported on call)
    ("skeleton.py", "codecs"),
}


def _modules() -> list[tuple[Path, ast.Module]]:
    return [(p, ast.parse(p.read_text(encoding="utf-8"))) for p in sorted(SRC.rglob("*.py"))]


def _imported(path: Path, node: ast.ImportFrom) -> str | None:
    """The top-level mocapstream module or package an ``import from`` names, else None."""
    rel = path.relative_to(SRC)
    if node.level:
        package = list(rel.parent.parts)
        base = package[: len(package) - (node.level - 1)]
        target = base + (node.module.split(".") if node.module else [])
        if not target:  # ``from . import x`` at the top: x itself
            target = [node.names[0].name]
    elif node.module and node.module.split(".")[0] == "mocapstream":
        target = node.module.split(".")[1:] or [node.names[0].name]
    else:
        return None
    return target[0]


def test_imports_point_down_the_layers() -> None:
    wrong = []
    for path, tree in _modules():
        rel = path.relative_to(SRC)
        if rel.name == "__init__.py" and rel.parent == Path("."):
            continue  # the package root re-exports lazily from every layer
        me = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        assert me in LAYERS, f"{rel}: a new top-level module needs its layer in LAYERS"
        for node in ast.walk(tree):
            if not isinstance(node, ast.ImportFrom):
                continue
            target = _imported(path, node)
            if target is None or target == me or target in ("__version__", "fixtures"):
                continue
            if target not in LAYERS:  # a name of the package root (mocapstream.Receiver)
                continue
            ok = LAYERS[target] < LAYERS[me] or (rel.as_posix(), target) in ALLOWED_UP
            if not ok:
                wrong.append(f"{rel}:{node.lineno} imports {target}")
    assert wrong == []


def _strings(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return [s for e in node.elts for s in _strings(e)]
    return []


def test_only_the_codecs_compare_format_names() -> None:
    """``fmt == "bvh-string"`` / ``fmt in ("calc", ...)`` outside codecs/: that knowledge
    belongs in the registry (``FORMATS[fmt].poses``, ``.numbered``, ``.text``, ...)."""
    names = set(FORMATS)
    wrong = []
    for path, tree in _modules():
        rel = path.relative_to(SRC)
        if rel.parts[0] == "codecs":
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare):
                found = {s for side in (node.left, *node.comparators) for s in _strings(side)}
                found &= names
                # capture kinds share one word with the formats: a kind named "bvh" is a file
                if found and not (found == {"bvh"} and _compares_kind(node)):
                    wrong.append(f"{rel}:{node.lineno}: {sorted(found)}")
    assert wrong == []


def _compares_kind(node: ast.Compare) -> bool:
    text = ast.unparse(node)
    return "kind" in text and "format" not in text


#: Files a user's clone does not have.
_ABSENT = re.compile(r"WIRE_FORMATS|PERFORMANCE\.md|PEERS\.md|shared/(seed|reference)|"
                     r"000_da1591a1925596cb|\bthe seed\b|\bseed's\b|\bseed document")


def test_code_and_docs_cite_only_what_a_clone_has() -> None:
    files = [*SRC.rglob("*.py"), *(REPO / "docs").glob("*.md"), REPO / "README.md",
             *(REPO / "tools").glob("*.py")]
    wrong = []
    for path in files:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _ABSENT.search(line):
                wrong.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert wrong == []


def test_every_doc_link_resolves() -> None:
    """Relative links in README and docs/ point at files the repository has."""
    wrong = []
    for doc in [REPO / "README.md", *(REPO / "docs").glob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text(encoding="utf-8")):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (doc.parent / target).exists():
                wrong.append(f"{doc.relative_to(REPO)}: {target}")
    assert wrong == []
