"""Reading CellML files as XML, before libcellml: size limit, well-formedness, imports.

Kept free of libcellml and sympy so that a cache hit (which only needs the
list of files to hash) imports nothing heavy.
"""
from __future__ import annotations

import re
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


# libcellml's validator takes time that grows with the square of the number of units definitions (10,000
# took 11 s, 40,000 took 87 s: a 20 MB file of them ran for over 10 minutes) and of the variables of one
# component (10,000: 1.7 s).  Real models have a few hundred units and a few thousand variables at most.
LIMITS = {"units": ("MYOFORGE_MAX_UNITS", 2000, "units definitions"),
          "variable": ("MYOFORGE_MAX_VARIABLES", 50000, "variables in one component")}


def _limit(kind: str) -> int:
    import os

    env, default, _ = LIMITS[kind]
    try:
        return int(os.environ.get(env, default))
    except ValueError:
        raise CellMLError(f"${env} must be a whole number, not {os.environ[env]!r}") from None


def _check_size(path: Path, root: ET.Element) -> None:
    """Refuse a file whose validation would take unbounded time, before libcellml sees it."""
    units = sum(1 for e in root.iter() if e.tag.rpartition("}")[2] == "units" and _namespace(e.tag) in CELLML_NAMESPACES)
    worst = max((sum(1 for v in c if v.tag.rpartition("}")[2] == "variable") for c in root.iter()
                 if c.tag.rpartition("}")[2] == "component"), default=0)
    for kind, count in (("units", units), ("variable", worst)):
        env, _, what = LIMITS[kind]
        if count > _limit(kind):
            raise CellMLError(f"{path}: {count} {what}, over the limit of {_limit(kind)}: libcellml's "
                              f"validation time grows with the square of their number (10,000 units took 11 s, "
                              f"40,000 took 87 s); set ${env} to raise the limit")


def _xml_root(path: Path, text: str) -> ET.Element:
    if "<!ENTITY" in _mask(text):
        raise CellMLError(
            f"{path}: the file declares XML entities; myoforge refuses them "
            "(entity expansion and external entities are a security risk)"
        )
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        line = exc.position[0] if exc.position else None
        raise CellMLError(
            f"{path}: not well-formed XML", [Issue("error", str(exc), str(path), line=line)]
        ) from None
    _check_size(path, root)
    return root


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


def locate_element_issues(issues: list, text: str) -> list:
    """Add the line of the named component (and variable) to issues that have none: libcellml names the
    item an issue is about but not where it is in the file."""
    import re

    def line_of(pos):
        return text.count("\n", 0, pos) + 1

    out = []
    for issue in issues:
        line = None
        if not issue.line and issue.component:
            comp = re.search(r"<(?:\w+:)?component\b[^>]*\bname\s*=\s*[\"']" + re.escape(issue.component) + r"[\"']",
                             text)
            if comp is not None:
                line = line_of(comp.start())
                if issue.variable:
                    close = re.compile(r"</(?:\w+:)?component\s*>").search(text, comp.end())
                    stop = close.start() if close else len(text)
                    var = re.compile(r"<(?:\w+:)?variable\b[^>]*\bname\s*=\s*[\"']" + re.escape(issue.variable)
                                     + r"[\"']").search(text, comp.end(), stop)
                    if var is not None:
                        line = line_of(var.start())
        out.append(Issue(issue.level, issue.message, issue.file, issue.component, issue.variable, line)
                   if line else issue)
    return out


def locate_issues(issues: list, text: str) -> list:
    """Lines for libcellml's issues: MathML elements (:func:`locate_math_issues`), then components and
    variables (:func:`locate_element_issues`).  Locating is a courtesy: an issue not found stays as it is."""
    try:
        return locate_element_issues(locate_math_issues(issues, text), text)
    except Exception:  # noqa: BLE001
        return issues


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


_COMMENT = re.compile(r"<!--.*?-->", re.S)
_CN = re.compile(r"<cn\b([^>]*)>(.*?)</cn\s*>", re.S)
_NUMBER_ATTR = re.compile(r"\b(initial_value|exponent|multiplier)\s*=\s*(\"[^\"]*\"|'[^']*')")
_COMPONENT_OPEN = re.compile(r"<(?:\w+:)?component\b[^>]*?\bname\s*=\s*[\"']([^\"']*)[\"']")
_NAME_ATTR = re.compile(r"\bname\s*=\s*[\"']([^\"']*)[\"']")
_FLOAT_TEXT = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_TINY = 2.2250738585072014e-308  # the smallest normal double: below it C's strtod reports ERANGE


def _mask(text: str) -> str:
    return _COMMENT.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)


def _out_of_range(literal: str, tiny_ok: bool = False) -> str | None:
    """Why a decimal literal is not a finite double, or None.

    Too large is always refused (it would be infinite).  Too small (rounds to
    0, or to a subnormal) is refused unless ``tiny_ok``: in MathML, where
    libcellml's analyser converts it with ``std::stod``, which throws on it;
    an initial value that small is read by other code and is just the nearest
    double (a real model has 4.7e-320)."""
    s = literal.strip()
    if not _FLOAT_TEXT.match(s):
        return None  # not a plain number (a variable name in an attribute, say): libcellml judges it
    v = float(s)
    mantissa = re.split(r"[eE]", s)[0]
    if v in (float("inf"), float("-inf")):
        return "is too large for a double (it would be infinite)"
    if not tiny_ok and ((v == 0.0 and re.search(r"[1-9]", mantissa)) or 0.0 < abs(v) < _TINY):
        return "is too small for a double (it would underflow; libcellml's analyser aborts on it)"
    return None


def number_range_issues(text: str, file: str) -> list:
    """Number literals that do not fit a double: ``<cn>1e400</cn>``, ``1e-400``, ``initial_value="1e400"``.

    libcellml 0.7 converts numbers with C++ ``std::stod``, which throws an
    uncaught ``std::out_of_range`` on these and aborts the process (and an
    infinite constant would give silently wrong results), so they are refused
    here, with the file, line, component and variable, before libcellml sees them."""
    masked = _mask(text)
    comps = [(m.start(), m.group(1)) for m in _COMPONENT_OPEN.finditer(masked)]

    def where(pos):
        comp = ""
        for start, name in comps:
            if start > pos:
                break
            comp = name
        return masked.count("\n", 0, pos) + 1, comp

    out = []
    for m in _CN.finditer(masked):
        attrs, body = m.group(1), m.group(2)
        if "e-notation" in attrs and "<sep" in body:
            mant, _, rest = body.partition("<sep")
            exp = rest.split(">", 1)[1] if ">" in rest else ""
            literal = f"{mant.strip()}e{exp.strip()}"
        elif re.search(r"type\s*=\s*[\"'](rational|complex)", attrs) or "<" in body:
            continue
        else:
            literal = body
        why = _out_of_range(literal)
        if why:
            line, comp = where(m.start())
            out.append(Issue("error", f"the number {literal.strip()} {why}", file, comp, "", line))
    for tag in re.finditer(r"<[^!?/][^>]*>", masked):
        for m in _NUMBER_ATTR.finditer(tag.group(0)):
            value = m.group(2)[1:-1]
            why = _out_of_range(value, tiny_ok=True)
            if why:
                line, comp = where(tag.start())
                name = _NAME_ATTR.search(tag.group(0))
                variable = name.group(1) if name and m.group(1) == "initial_value" else ""
                out.append(Issue("error", f"{m.group(1)} {value} {why}", file, comp, variable, line))
    return out
