"""Lenient repair: fix common, unambiguous defects of real CellML files before libcellml.

Every repair is a small edit of the file's text (the rest of the file stays
byte for byte as it was) and is reported as a warning naming the file and
line.  None changes the model's mathematics:

``e-notation``
    ``<cn>5.8e-5</cn>`` is not a MathML ``real``; rewritten as the equal
    ``<cn type="e-notation">5.8<sep/>-5</cn>``.
``math-metadata``
    a ``cmeta:id`` on or inside ``<math>``: libcellml parses each ``<math>``
    on its own and rejects the prefix, and the MathML DTD has no place for
    it; the attribute (an RDF anchor, not mathematics) is dropped.
``invalid-id``
    an ``id`` that is not an XML name (``id="1"``) becomes ``id_1``.
``duplicate-id``
    a repeated ``cmeta:id``/``id`` gets a ``_2``, ``_3``... suffix (ids are
    metadata only).
``time-initial-value``
    an ``initial_value`` on the variable of integration (meaningless, and
    rejected by libcellml) is dropped.
``partialdiff``
    ``partialdiff`` with a single ``bvar`` is the ordinary derivative ``diff``.
``units``
    well-known non-SI unit names the file uses but does not define (minute,
    hour, day; celsius, standard in CellML 1.0 only) get a definition.
``cdata``
    a CDATA section (``<![CDATA[a<b]]>``) is rewritten as the same character
    data, escaped (``a&lt;b``): identical XML content, and libcellml 0.7
    aborts the process on CDATA.
``plus-sign``
    a number attribute with a leading ``+`` (``exponent="+2"``, which
    libcellml's parser refuses) loses the sign: the same number.
``duplicate-connection``
    the same ``map_variables`` pair repeated inside one ``<connection>``
    (libcellml: "Connection ... is not unique"): the repeat is dropped; a
    second ``<connection>`` of the same two components: its mappings are
    merged into the first (turned round if its components are).
``encapsulation-groups``
    several encapsulation ``<group>`` elements whose trees name disjoint
    components (libcellml: "more than one encapsulation element"): one group.

"""
from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import Issue

# Units libcellml knows (CellML 2.0 standard units, with both spellings).
STANDARD_UNITS = {
    "ampere", "becquerel", "candela", "coulomb", "dimensionless", "farad", "gram", "gray", "henry",
    "hertz", "joule", "katal", "kelvin", "kilogram", "liter", "litre", "lumen", "lux", "meter", "metre",
    "mole", "newton", "ohm", "pascal", "radian", "second", "siemens", "sievert", "steradian", "tesla",
    "volt", "watt", "weber",
}
# name -> (definition body, note for the warning)
KNOWN_UNITS = {
    "minute": ('<unit units="second" multiplier="60"/>', "60 second"),
    "hour": ('<unit units="second" multiplier="3600"/>', "3600 second"),
    "day": ('<unit units="second" multiplier="86400"/>', "86400 second"),
    "celsius": ('<unit units="kelvin"/>',
                "kelvin; CellML 1.0's celsius, exact for temperatures and differences used as they are, "
                "but no 273.15 offset is applied where a celsius variable is connected to a kelvin one"),
}

_NAME_START = r"A-Za-z_\u00C0-\u02FF\u0370-\u1FFF"
_XML_NAME = re.compile(rf"^[{_NAME_START}][{_NAME_START}0-9.\-\u00B7]*$")


_APPLY_OR_BVAR = re.compile(r"<(/?)(apply|bvar)\b[^>]*?(/?)>")


@dataclass
class _Edit:
    start: int
    end: int
    text: str


def _mask_comments(text: str, cdata: bool = True) -> str:
    """The text with comments (and CDATA, unless ``cdata`` is False) blanked (same length, newlines kept)."""
    def blank(m):
        return re.sub(r"[^\n]", " ", m.group(0))
    text = re.sub(r"<!--.*?-->", blank, text, flags=re.S)
    return re.sub(r"<!\[CDATA\[.*?\]\]>", blank, text, flags=re.S) if cdata else text


def first_cdata(text: str) -> int | None:
    """The line of the first CDATA section outside comments, or None."""
    i = _mask_comments(text, cdata=False).find("<![CDATA[")
    return None if i < 0 else text.count("\n", 0, i) + 1


class _Repairer:
    def __init__(self, text: str, file: str):
        self.text = text
        self.masked = _mask_comments(text)
        self.file = file
        self.edits: list[_Edit] = []
        self.issues: list[Issue] = []

    def line(self, pos: int) -> int:
        return self.text.count("\n", 0, pos) + 1

    def edit(self, start, end, new, pos, kind, message, component="", variable="", verb="repaired"):
        self.edits.append(_Edit(start, end, new))
        self.issues.append(Issue("warning", f"{verb} ({kind}): {message}", self.file, component, variable,
                                 self.line(pos)))

    def result(self) -> str:
        out, last = [], 0
        for e in sorted(self.edits, key=lambda e: e.start):
            if e.start < last:
                continue  # overlapping edits cannot happen by construction; keep the first
            out.append(self.text[last:e.start])
            out.append(e.text)
            last = e.end
        out.append(self.text[last:])
        return "".join(out)

    # -- the repairs ------------------------------------------------------
    def cdata(self):
        for m in re.finditer(r"<!\[CDATA\[(.*?)\]\]>", _mask_comments(self.text, cdata=False), flags=re.S):
            body = self.text[m.start(1):m.end(1)]
            new = body.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            self.edit(m.start(), m.end(), new, m.start(), "cdata",
                      "CDATA section written as the same, escaped, character data")

    def e_notation(self):
        for m in re.finditer(r"<cn\b([^>]*)>\s*([-+]?(?:\d+\.?\d*|\.\d+))[eE]([-+]?\d+)\s*</cn>", self.masked):
            attrs = m.group(1)
            if re.search(r"\btype\s*=", attrs):
                continue
            new = f'<cn{attrs} type="e-notation">{m.group(2)}<sep/>{m.group(3)}</cn>'
            self.edit(m.start(), m.end(), new, m.start(), "e-notation",
                      f"number {m.group(2)}e{m.group(3)} written as MathML e-notation")

    def math_metadata(self):
        """Drop ``cmeta:*`` attributes on and inside ``<math>`` that libcellml cannot read.

        libcellml parses each ``<math>`` on its own, with only the MathML and
        CellML namespaces declared: a ``cmeta:id`` there is an undefined
        prefix, and declaring it instead fails the MathML DTD check.  The
        attribute is metadata (an RDF anchor), never mathematics.
        """
        for m in re.finditer(r"<math\b[^>]*>.*?</math\s*>", self.masked, flags=re.S):
            body = m.group(0)
            if "xmlns:cmeta=" in body:
                continue
            for a in re.finditer(r"""\s+cmeta:[\w.-]+\s*=\s*(["']).*?\1""", body):
                s, e = m.start() + a.start(), m.start() + a.end()
                tag = body.rfind("<", 0, a.start())
                element = re.match(r"<([\w:.-]+)", body[tag:]).group(1)
                self.edit(s, e, "", s, "math-metadata",
                          f"dropped {a.group(0).strip()} on <{element}> (metadata libcellml cannot read inside MathML)")

    def ids(self):
        seen: dict[str, int] = {}
        for m in re.finditer(r"""(\s)((?:[A-Za-z_][\w.-]*:)?id)\s*=\s*(["'])(.*?)\3""", self.masked):
            value = m.group(4)
            new = value
            kind = ""
            if not _XML_NAME.match(value):
                new = "id_" + re.sub(rf"[^{_NAME_START}0-9.\-]", "_", value)
                kind = "invalid-id"
            count = seen.get(new, 0)
            seen[new] = count + 1
            if count:
                while f"{new}_{count + 1}" in seen:
                    count += 1
                new = f"{new}_{count + 1}"
                seen[new] = 1
                kind = kind or "duplicate-id"
            if new != value:
                s, e = m.start(4), m.end(4)
                what = "not an XML name" if kind == "invalid-id" else "used more than once"
                self.edit(s, e, new, m.start(), kind, f"{m.group(2)} '{value}' is {what}; now '{new}'")

    def components(self):
        for m in re.finditer(r"<component\b([^>]*?)(/?)>", self.masked):
            name = re.search(r"""\bname\s*=\s*(["'])(.*?)\1""", m.group(1))
            if m.group(2):
                continue
            end = self.masked.find("</component", m.end())
            if end < 0:
                continue
            yield (name.group(2) if name else ""), m.end(), end

    def _equivalent_to_bvars(self) -> set:
        """(component, variable) pairs that are the variable of integration: a ``<bvar>`` of some component's
        math, or connected to one through the model's ``map_variables`` (time initialised in an environment
        component and used as ``<bvar>`` in the components it is mapped into)."""
        parent: dict = {}

        def find(x):
            while parent.setdefault(x, x) != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        attr = r"""\b{}\s*=\s*(["'])(.*?)\1"""
        for conn in re.finditer(r"<connection\b.*?</connection\s*>", self.masked, re.S):
            mc = re.search(r"<map_components\b[^>]*>", conn.group(0))
            if not mc:
                continue
            c1, c2 = (re.search(attr.format(a), mc.group(0)) for a in ("component_1", "component_2"))
            if not (c1 and c2):
                continue
            for mv in re.finditer(r"<map_variables\b[^>]*>", conn.group(0)):
                v1, v2 = (re.search(attr.format(a), mv.group(0)) for a in ("variable_1", "variable_2"))
                if v1 and v2:
                    parent[find((c1.group(2), v1.group(2)))] = find((c2.group(2), v2.group(2)))
        bvars = set()
        for comp, start, end in self.components():
            for name in re.findall(r"<bvar\b[^>]*>\s*<ci\b[^>]*>\s*([^<\s]+)\s*</ci>", self.masked[start:end]):
                bvars.add((comp, name))
        roots = {find(b) for b in bvars}
        return bvars | {x for x in list(parent) if find(x) in roots}

    def time_initial_values(self):
        integrated = self._equivalent_to_bvars()
        for comp, start, end in self.components():
            body = self.masked[start:end]
            for v in re.finditer(r"<variable\b[^>]*>", body):
                tag = v.group(0)
                name = re.search(r"""\bname\s*=\s*(["'])(.*?)\1""", tag)
                iv = re.search(r"""\s+initial_value\s*=\s*(["'])(.*?)\1""", tag)
                if name and iv and (comp, name.group(2)) in integrated:
                    s = start + v.start() + iv.start()
                    self.edit(s, start + v.start() + iv.end(), "", start + v.start(), "time-initial-value",
                              f"dropped initial_value=\"{iv.group(2)}\" of the variable of integration",
                              comp, name.group(2))

    def partialdiff(self):
        for m in re.finditer(r"<apply\b[^>]*>\s*(<partialdiff\s*/>)", self.masked):
            # the apply's children up to its first nested </apply> at depth 0
            depth, pos = 0, m.end()
            bvars = 0
            for t in _APPLY_OR_BVAR.finditer(self.masked, pos):
                closing, tag, selfclosing = t.group(1), t.group(2), t.group(3)
                if tag == "bvar" and not closing and depth == 0:
                    bvars += 1
                if tag == "apply":
                    if closing:
                        if depth == 0:
                            break
                        depth -= 1
                    elif not selfclosing:
                        depth += 1
            if bvars == 1:
                self.edit(m.start(1), m.end(1), "<diff/>", m.start(1), "partialdiff",
                          "partialdiff with one bvar is the derivative diff")

    def units(self):
        used = set(re.findall(r"""\bunits\s*=\s*["']([^"']+)["']""", self.masked))
        defined = set(re.findall(r"""<units\b[^>]*\bname\s*=\s*["']([^"']+)["']""", self.masked))
        missing = sorted(u for u in used if u in KNOWN_UNITS and u not in defined and u not in STANDARD_UNITS)
        if not missing:
            return
        model = re.search(r"<model\b[^>]*>", self.masked)
        if model is None:
            return
        pos = model.end()
        for u in missing:
            body, note = KNOWN_UNITS[u]
            self.edit(pos, pos, f'<units name="{u}">{body}</units>', model.start(), "units",
                      f"units '{u}' used but not defined; defined as {note}")


    def plus_sign(self):
        attr = re.compile(r"""\b(exponent|multiplier|initial_value)\s*=\s*(["'])\+([0-9.])""")
        for m in attr.finditer(self.masked):
            self.edit(m.start(3) - 1, m.start(3), "", m.start(), "plus-sign",
                      f"{m.group(1)} written with a leading '+'; the same number without it")

    def duplicate_mappings(self):
        conn = re.compile(r"<connection\b[^>]*>(.*?)</connection\s*>", re.S)
        mapping = re.compile(r"<map_variables\b([^>]*?)(?:/>|>\s*</map_variables\s*>)", re.S)
        v1 = re.compile(r"""variable_1\s*=\s*["']([^"']+)["']""")
        v2 = re.compile(r"""variable_2\s*=\s*["']([^"']+)["']""")
        for m in conn.finditer(self.masked):
            seen = set()
            for mm in mapping.finditer(self.masked, m.start(1), m.end(1)):
                a, b = v1.search(mm.group(1)), v2.search(mm.group(1))
                if a is None or b is None:
                    continue
                key = (a.group(1), b.group(1))
                if key in seen:
                    self.edit(mm.start(), mm.end(), "", mm.start(), "duplicate-connection",
                              f"the mapping of '{key[0]}' to '{key[1]}' repeated in one connection (libcellml: "
                              "'Connection ... is not unique') removed")
                seen.add(key)

    def duplicate_connections(self):
        """A second ``<connection>`` of the same pair of components (CellML 1.x allows one): its mappings go
        into the first (turned round where its components are), a mapping the first has already is
        dropped, and the second element is removed."""
        conn = re.compile(r"<connection\b[^>]*>(.*?)</connection\s*>", re.S)
        comps = re.compile(r"""<map_components\b[^>]*?component_1\s*=\s*["']([^"']+)["'][^>]*?"""
                           r"""component_2\s*=\s*["']([^"']+)["']""", re.S)
        mapping = re.compile(r"""<map_variables\b[^>]*?variable_1\s*=\s*["']([^"']+)["'][^>]*?"""
                             r"""variable_2\s*=\s*["']([^"']+)["'][^>]*?(?:/>|>\s*</map_variables\s*>)""", re.S)
        first = {}  # unordered pair -> (orientation, insertion point, mappings it holds)
        for m in conn.finditer(self.masked):
            c = comps.search(self.masked, m.start(1), m.end(1))
            if c is None:
                continue
            pair = (c.group(1), c.group(2))
            key = frozenset(pair)
            maps = [(mm.group(1), mm.group(2)) for mm in mapping.finditer(self.masked, m.start(1), m.end(1))]
            if key not in first:
                first[key] = (pair, m.end(1), set(maps))
                continue
            orientation, insert_at, held = first[key]
            turn = pair != orientation
            moved = []
            for a, b in maps:
                a, b = (b, a) if turn else (a, b)
                if (a, b) not in held:
                    held.add((a, b))
                    moved.append(f'<map_variables variable_1="{a}" variable_2="{b}"/>')
            self.edit(insert_at, insert_at, "".join(f"\n        {x}" for x in moved) + ("\n    " if moved else ""),
                      m.start(), "duplicate-connection",
                      f"a second connection of components '{pair[0]}' and '{pair[1]}' (CellML allows one; libcellml: "
                      f"'Connection ... is not unique'): its {len(maps)} mapping(s) merged into the first")
            self.edits.append(_Edit(m.start(), m.end(), ""))

    def encapsulation_groups(self):
        """Several encapsulation ``<group>`` elements (libcellml: 'more than one encapsulation element') whose
        hierarchies name disjoint components: the later trees move into the first group."""
        group = re.compile(r"<group\b[^>]*>(.*?)</group\s*>", re.S)
        enc = re.compile(r"""<relationship_ref\b[^>]*relationship\s*=\s*["']encapsulation["'][^>]*/>""")
        names = re.compile(r"""<component_ref\b[^>]*component\s*=\s*["']([^"']+)["']""")
        groups = [m for m in group.finditer(self.masked) if enc.search(m.group(1))]
        if len(groups) < 2:
            return
        seen = set(names.findall(groups[0].group(1)))
        for m in groups[1:]:
            mine = set(names.findall(m.group(1)))
            if mine & seen or any(re.search(r"<relationship_ref\b", x) for x in [enc.sub("", m.group(1))]):
                return  # overlapping (or mixed) hierarchies: not merged; libcellml reports them
            seen |= mine
        body_end = groups[0].end(1)
        for m in groups[1:]:
            tree = enc.sub("", self.text[m.start(1):m.end(1)]).strip()
            self.edit(body_end, body_end, "\n        " + tree + "\n    ", m.start(), "encapsulation-groups",
                      "a further encapsulation group (libcellml takes one) merged into the first; its components "
                      f"({', '.join(sorted(names.findall(m.group(1))))}) are in no other group")
            self.edits.append(_Edit(m.start(), m.end(), ""))


def repair(text: str, file: str) -> tuple[str, list[Issue]]:
    """Return the repaired text and one warning per repair."""
    r = _Repairer(text, file)
    r.plus_sign()
    r.duplicate_mappings()
    r.duplicate_connections()
    r.encapsulation_groups()
    r.e_notation()
    r.math_metadata()
    r.ids()
    r.time_initial_values()
    r.partialdiff()
    r.units()
    r.cdata()
    return r.result(), r.issues
