"""Reading CellML files as XML, before libcellml: size limit, well-formedness, imports.

Kept free of libcellml and sympy so that a cache hit (which only needs the
list of files to hash) imports nothing heavy.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from .errors import CellMLError, Issue

MAX_FILE_BYTES = 64 * 1024 * 1024
CELLML_NAMESPACES = {
    "http://www.cellml.org/cellml/1.0#": "1.0",
    "http://www.cellml.org/cellml/1.1#": "1.1",
    "http://www.cellml.org/cellml/2.0#": "2.0",
}
XLINK = "{http://www.w3.org/1999/xlink}href"


def _read_text(path: Path) -> str:
    if not path.exists():
        raise CellMLError(f"CellML file not found: {path}")
    if not path.is_file():
        raise CellMLError(f"not a file: {path}")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise CellMLError(f"{path}: file is {size} bytes, over the {MAX_FILE_BYTES}-byte limit")
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CellMLError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _xml_root(path: Path, text: str) -> ET.Element:
    if "<!ENTITY" in text:
        raise CellMLError(
            f"{path}: the file declares XML entities; myoforge refuses them "
            "(entity expansion and external entities are a security risk)"
        )
    try:
        return ET.fromstring(text)
    except ET.ParseError as exc:
        line = exc.position[0] if exc.position else None
        raise CellMLError(
            f"{path}: not well-formed XML", [Issue("error", str(exc), str(path), line=line)]
        ) from None


def _namespace(tag: str) -> str:
    return tag[1:].split("}")[0] if tag.startswith("{") else ""


def scan_imports(path: Path, seen: tuple[Path, ...] = ()) -> list[Path]:
    """Return every file that ``path`` imports, recursively, checking existence.

    Raises CellMLError naming the importing file and the missing href, or the
    cycle, instead of letting libcellml analyse a model with pieces missing.
    """
    path = path.resolve()
    if path in seen:
        chain = " -> ".join(str(p) for p in seen + (path,))
        raise CellMLError(f"import cycle: {chain}")
    text = _read_text(path)
    root = _xml_root(path, text)
    files: list[Path] = []
    issues: list[Issue] = []
    for elem in root.iter():
        if not isinstance(elem.tag, str) or not elem.tag.endswith("}import"):
            continue
        href = elem.get(XLINK)
        if not href:
            issues.append(Issue("error", "import element without xlink:href", str(path)))
            continue
        if "://" in href:
            issues.append(Issue("error", f"import of remote file '{href}' is not allowed (no network access)", str(path)))
            continue
        target = (path.parent / href).resolve()
        if not target.exists():
            what = [c.get("name") for c in elem if isinstance(c.tag, str)]
            issues.append(Issue(
                "error",
                f"imported file '{href}' not found (looked for {target}); "
                f"it should provide {', '.join(n for n in what if n) or 'imported items'}",
                str(path),
            ))
            continue
        files.append(target)
        files.extend(scan_imports(target, seen + (path,)))
    if issues:
        raise CellMLError(f"{path}: unresolvable imports", issues)
    return files


