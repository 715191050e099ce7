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
#: package and lower layers only. live, capture, zmq and lsl are siblings: none imports another.
LAYERS: dict[str, int] = {
    "errors": 0, "skeleton": 0, "quat": 0, "framenumbers": 0,
    "record": 1, "tpose": 1,
    "synth": 2,
    "codecs": 3,
    "scene": 4,
    "live": 5, "capture": 5, "zmq": 5, "lsl": 5,
    "replay": 6, "plot": 6,
    "cli": 7, "testing": 7,
    "__main__": 8,
}
#: Imports against the layers, each with its reason.
ALLOWED_UP = {
    # skeleton.for_format is kept for callers; the registry decides (imported on call)
    ("skeleton.py", "codecs"),
}


def _modules() -> list[tuple[Path, ast.Module]]:
    return [(p, ast.parse(p.read_text(encoding="utf-8"))) for p in sorted(SRC.rglob("*.py"))]


def _targets(path: Path, node: ast.AST) -> list[str]:
    """The top-level mocapstream modules or packages an import statement (either form, every
    name) or an ``importlib.import_module("mocapstream....")`` call reaches."""
    rel = path.relative_to(SRC)
    if isinstance(node, ast.Import):
        return [a.name.split(".")[1] for a in node.names
                if a.name.startswith("mocapstream.")]
    if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "import_module":
        return [c.split(".")[1] for c in _strings(node.args[0]) if c.startswith("mocapstream.")]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:
        package = list(rel.parent.parts)
        base = package[: len(package) - (node.level - 1)]
    elif node.module and node.module.split(".")[0] == "mocapstream":
        base = []
        node = ast.ImportFrom(module=".".join(node.module.split(".")[1:]) or None,
                              names=node.names, level=1)
    else:
        return []
    if node.module:
        return [(base + node.module.split("."))[0]]
    # ``from . import a, b``: in a subpackage the package itself, at the top each name
    return [base[0]] if base else [a.name for a in node.names]


def test_imports_point_down_the_layers() -> None:
    wrong = []
    for path, tree in _modules():
        rel = path.relative_to(SRC)
        if rel.name == "__init__.py" and rel.parent == Path("."):
            continue  # the package root re-exports lazily from every layer
        me = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        assert me in LAYERS, f"{rel}: a new top-level module needs its layer in LAYERS"
        for node in ast.walk(tree):
            for target in _targets(path, node):
                if target == me or target not in LAYERS:  # not ours, or a name of the root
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
            found: set[str] = set()
            if isinstance(node, ast.Compare):
                found = {s for side in (node.left, *node.comparators) for s in _strings(side)}
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") in (
                    "startswith", "endswith"):  # fmt.startswith("bvh"): a family of formats
                found = {s for arg in node.args for s in _strings(arg)}
                found = {n for n in names for f in found if f and n.startswith(f)}
            if found:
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
