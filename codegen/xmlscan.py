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




class _Node:
    __slots__ = ("tag", "line", "children", "text", "component")

    def __init__(self, tag, line, component):
        self.tag, self.line, self.children, self.text, self.component = tag, line, [], "", component


def _math_elements(text: str) -> list:
    """Every element inside <math>, as nodes with local tag, line, children, text, component."""
    import xml.parsers.expat

    parser = xml.parsers.expat.ParserCreate(namespace_separator=" ")
    stack: list = []
    nodes: list = []
    component = [""]
    depth_math = [0]

    def start(name, attrs):
        local = name.rsplit(" ", 1)[-1]
        if local == "component":
            component[0] = attrs.get("name", "")
        if local == "math":
            depth_math[0] += 1
        node = _Node(local, parser.CurrentLineNumber, component[0])
        if stack:
            stack[-1].children.append(node)
        stack.append(node)
        if depth_math[0]:
            nodes.append(node)

    def end(name):
        node = stack.pop()
        if node.tag == "math":
            depth_math[0] -= 1

    def chars(data):
        if stack:
            stack[-1].text += data

    parser.StartElementHandler, parser.EndElementHandler, parser.CharacterDataHandler = start, end, chars
    parser.Parse(text, True)
    return nodes


def locate_math_issues(issues: list, text: str) -> list:
    """Add the line and component to libcellml's MathML issues ("Math has a 'X' element ..."),
    which name the element but not where it is."""
    import re

    wanted = [i for i in issues if not i.line and re.search(r"Math has an? '(\w+)' element", i.message)]
    if not wanted:
        return issues
    try:
        nodes = _math_elements(text)
    except Exception:  # noqa: BLE001 - locating is a courtesy; the issue stands without it
        return issues
    out = []
    for issue in issues:
        m = re.search(r"Math has an? '(\w+)' element", issue.message) if issue in wanted else None
        hit = None
        if m:
            tag = m.group(1)
            arity = re.search(r"exactly (one|two) MathML sibling", issue.message)
            for node in nodes:
                if tag == "cn" and "text node" in issue.message:
                    if node.tag == "cn" and not node.children and not re.fullmatch(
                            r"\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*", node.text):
                        hit = node
                        break
                elif arity:
                    want = 1 if arity.group(1) == "one" else 2
                    if node.tag == "apply" and node.children and node.children[0].tag == tag \
                            and len(node.children) - 1 != want:
                        hit = node
                        break
                elif node.tag == tag:
                    hit = node
                    break
        if hit is not None:
            out.append(Issue(issue.level, issue.message, issue.file, issue.component or hit.component,
                             issue.variable, hit.line))
        else:
            out.append(issue)
    return out


def math_structure_issues(text: str, file: str) -> list:
    """Top-level children of <math> that are not equations (``<apply><eq/>...``).

    CellML requires every top-level MathML element of a math block to be an
    equation; libcellml's validator lets some others through and its analyser
    then crashes the process (a stray ``<ci>`` in <math> segfaults libcellml
    0.7), so this is checked first.  ``semantics`` wrappers are looked into."""
    try:
        nodes = _math_elements(text)
    except Exception:  # noqa: BLE001 - malformed XML is reported by the XML parse itself
        return []
    out = []

    def check(parent):
        for child in parent.children:
            if child.tag in ("semantics",):
                check(child)
                continue
            if child.tag in ("annotation", "annotation-xml"):
                continue
            first = child.children[0].tag if child.children else None
            if child.tag != "apply" or first != "eq":
                what = f"<{child.tag}>" + (f" starting with <{first}>" if child.tag == "apply" else "")
                out.append(Issue("error", f"a top-level element of <math> must be an equation "
                                          f"(<apply><eq/>...), found {what}", file, child.component, None,
                                 child.line))

    for node in nodes:
        if node.tag == "math":
            check(node)
    return out
