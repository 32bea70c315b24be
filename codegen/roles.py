"""Model roles: which variables of a cell model the tissue runtimes couple to, with unit conversions.

A role names one variable of the model and says what part it plays for the
fibre and the muscle:

========================  ==========  =====================================================
role                      kind        runtime units (what the factor converts to)
========================  ==========  =====================================================
``voltage``               state       mV (membrane potential)
``stimulus``              input       uA/cm^2 (current density) or A/F (current per capacitance)
``capacitance``           parameter   uF/cm^2 (specific membrane capacitance)
``time``                  voi         ms
``crossbridge_a1``        state       micromolar (thesis' A_1, drives the fibre stress)
``crossbridge_a2``        state       micromolar (thesis' A_2)
========================  ==========  =====================================================

Each resolved role carries the model's units and a conversion ``factor``
computed by libcellml from the unit definitions: ``runtime value = factor *
model value`` (a voltage in volts has factor 1000).  So a membrane potential
in volts, or a stimulus in uA/mm^2, works and is converted.

Sources, first found wins: the caller's explicit roles (API ``roles=``, CLI
``--role``), a ``[roles]`` table in the parameter file, the bundled
``models.toml`` (passed by the build as explicit roles), and the file's own
oxmeta annotations (``membrane_voltage``, ``membrane_stimulus_current``,
``membrane_capacitance``, ``time``, as Chaste's code generator reads them).
Nothing is guessed from names.  A role that is not found is left out; the
generated module then lists the candidates (variables with compatible
units) so that the runtime's error can name them.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

from .errors import CellMLError

OXMETA = "https://chaste.comlab.ox.ac.uk/cellml/ns/oxford-metadata#"
RDF = "{http://www.w3.org/1999/02/22-rdf-syntax-ns#}"
BQBIOL_IS = "{http://biomodels.net/biology-qualifiers/}is"


def _units(name, *parts):
    """A libcellml Units from (base, prefix, exponent) parts."""
    import libcellml  # here, not at the top: a cache hit reads this module (role sources) without libcellml

    u = libcellml.Units(name)
    for base, prefix, exponent in parts:
        u.addUnit(base, prefix, float(exponent))
    return u


def _runtime_units():
    return {
        "mV": _units("mV", ("volt", "milli", 1)),
        "ms": _units("ms", ("second", "milli", 1)),
        "uA/cm^2": _units("uA_per_cm2", ("ampere", "micro", 1), ("metre", "centi", -2)),
        "A/F": _units("A_per_F", ("ampere", "", 1), ("farad", "", -1)),
        "uF/cm^2": _units("uF_per_cm2", ("farad", "micro", 1), ("metre", "centi", -2)),
        "uM": _units("uM", ("mole", "micro", 1), ("litre", "", -1)),
    }


@dataclass(frozen=True)
class RoleKind:
    kind: str            # state, input, parameter, voi
    units: tuple         # runtime units it may be converted to, in order of preference
    oxmeta: str | None   # the oxmeta term that names it in a file's annotations
    required_units: bool = True  # False: units are reported but need not convert (crossbridges)


ROLE_KINDS = {
    "voltage": RoleKind("state", ("mV",), "membrane_voltage"),
    "stimulus": RoleKind("input", ("uA/cm^2", "A/F"), "membrane_stimulus_current"),
    "capacitance": RoleKind("parameter", ("uF/cm^2",), "membrane_capacitance"),
    "time": RoleKind("voi", ("ms",), "time"),
    "crossbridge_a1": RoleKind("state", ("uM",), None, required_units=False),
    "crossbridge_a2": RoleKind("state", ("uM",), None, required_units=False),
}
ROLE_NAMES = tuple(ROLE_KINDS)


def parse_role_assignments(items, where: str = "--role") -> dict:
    """``["voltage=membrane/V", ...]`` -> ``{"voltage": "membrane/V"}``, with one-line errors."""
    out = {}
    for item in items or ():
        role, sep, name = str(item).partition("=")
        role, name = role.strip(), name.strip()
        if not sep or not role or not name:
            raise CellMLError(f"{where}: expected ROLE=component/variable, got {item!r}")
        check_role_name(role, where)
        out[role] = name
    return out


def check_role_name(role: str, where: str):
    if role not in ROLE_KINDS:
        raise CellMLError(f"{where}: unknown role '{role}'; roles are {', '.join(ROLE_NAMES)}")


def normalise_sources(roles) -> list:
    """Roles as ``[(source, {role: name}), ...]`` in precedence order, from a dict or such a list."""
    if not roles:
        return []
    if isinstance(roles, dict):
        roles = [("roles=", roles)]
    out = []
    for source, table in roles:
        if not isinstance(table, dict):
            raise CellMLError(f"{source}: roles must be a table of role = \"component/variable\"")
        for role, name in table.items():
            check_role_name(role, source)
            if not isinstance(name, str) or "/" not in name:
                raise CellMLError(f"{source}: role '{role}' must name a variable as \"component/variable\", "
                                  f"got {name!r}")
        out.append((str(source), dict(table)))
    return out


def oxmeta_annotations(text: str) -> dict:
    """{oxmeta term: cmeta id} from the file's RDF (``bqbiol:is`` an oxmeta term)."""
    if OXMETA not in text:
        return {}
    try:
        root = ET.fromstring(text)
    except ET.ParseError:
        return {}
    out = {}
    for desc in root.iter(f"{RDF}Description"):
        about = desc.get(f"{RDF}about", "")
        if not about.startswith("#"):
            continue
        for ref in desc.iter(BQBIOL_IS):
            resource = ref.get(f"{RDF}resource", "")
            if resource.startswith(OXMETA):
                out.setdefault(resource[len(OXMETA):], about[1:])
    return out


def _variables(model):
    def walk(parent):
        for i in range(parent.componentCount()):
            c = parent.component(i)
            for j in range(c.variableCount()):
                yield c, c.variable(j)
            yield from walk(c)

    yield from walk(model)


def _variable_by_id(model, ident: str):
    for comp, var in _variables(model):
        if var.id() == ident:
            return f"{comp.name()}/{var.name()}"
    return None


def _units_of(model, var):
    """The variable's libcellml Units, resolved against the model's definitions."""
    units = var.units()
    if units is None:
        return None
    if model.hasUnits(units.name()):
        return model.units(units.name())
    return units


def conversion(model, var, role: str):
    """(runtime units, factor) for ``var`` in ``role``, or (None, None) if no runtime units convert."""
    import libcellml

    rt = _runtime_units()
    mine = _units_of(model, var)
    if mine is None:
        return None, None
    for name in ROLE_KINDS[role].units:
        target = rt[name]
        if libcellml.Units.compatible(target, mine):
            # libcellml: scalingFactor(u1, u2) is the factor taking a value in u2 to u1
            factor = libcellml.Units.scalingFactor(target, mine)
            if factor and factor == factor:
                return name, float(factor)
    return None, None


@dataclass(frozen=True)
class ResolvedRole:
    role: str
    name: str          # component/variable as given (resolved to the IR's name by lift)
    source: str
    units: str         # the model's units name
    runtime_units: str | None
    factor: float | None


def resolve(analysed, sources, file_text: str) -> tuple[dict, list]:
    """({role: ResolvedRole}, notes) from the sources in order, then the file's oxmeta annotations.

    A given role that names no variable, or one whose units do not convert, is a
    :class:`CellMLError`; an oxmeta annotation that does not fit is left out, with a note."""
    model, file = analysed.model, str(analysed.path)
    chosen: dict = {}
    for source, table in normalise_sources(sources):
        for role, name in table.items():
            chosen.setdefault(role, (name, source))
    ox = oxmeta_annotations(file_text)
    for role, kind in ROLE_KINDS.items():
        if role in chosen or kind.oxmeta is None or kind.oxmeta not in ox:
            continue
        name = _variable_by_id(model, ox[kind.oxmeta])
        if name is not None:
            chosen[role] = (name, f"oxmeta:{kind.oxmeta}")
    from .frontend import find_variable

    out, notes = {}, []
    for role, (name, source) in chosen.items():
        try:
            var = find_variable(model, name, file)
        except CellMLError as exc:
            raise CellMLError(f"role {role} (from {source}): {exc}") from None
        units_name = var.units().name() if var.units() is not None else ""
        rt, factor = conversion(model, var, role)
        if rt is None and ROLE_KINDS[role].required_units:
            want = " or ".join(ROLE_KINDS[role].units)
            message = f"role {role} (from {source}) is {name} in '{units_name}', which does not convert to {want}"
            if source.startswith("oxmeta:"):
                notes.append(message + "; the annotation is ignored")
                continue
            raise CellMLError(f"{file}: {message}; name a variable in such units")
        out[role] = ResolvedRole(role, name, source, units_name, rt, factor)
    return out, notes


def candidates(analysed, role: str, names: list) -> list:
    """(name, units) of the variables among ``names`` whose units convert for ``role``."""
    from .frontend import find_variable

    out = []
    for q in names:
        try:
            var = find_variable(analysed.model, q)
        except CellMLError:
            continue
        rt, _ = conversion(analysed.model, var, role)
        if rt is not None:
            out.append((q, var.units().name()))
    return out

