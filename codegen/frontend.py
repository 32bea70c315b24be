"""Stage 1: CellML file -> validated, analysed libcellml model.

Reads the file ourselves (size limit, XML check, CellML namespace check, a
static scan of imports), then hands the text to libcellml's non-strict parser
(CellML 1.0/1.1 and 2.0), resolves imports relative to the importing file,
flattens, validates and analyses.  Every libcellml issue becomes an
:class:`~myoforge.codegen.errors.Issue` naming file, component and variable;
errors are raised together as one :class:`CellMLError`.

We never call ``Model.hasUnresolvedImports()``: it segfaults on some real
files.  Missing imported files are found by the static scan instead.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import libcellml

from .errors import CellMLError, Issue, UnsupportedModelError
from .xmlscan import CELLML_NAMESPACES, _namespace, _read_text, _xml_root, scan_imports


@dataclass
class AnalysedModel:
    """A libcellml model after parsing, import resolution and analysis."""

    path: Path
    files: list[Path]
    cellml_version: str
    model: libcellml.Model
    analyser_model: libcellml.AnalyserModel
    externals: list[str] = field(default_factory=list)
    warnings: list[Issue] = field(default_factory=list)

    @property
    def type(self) -> str:
        return libcellml.AnalyserModel.typeAsString(self.analyser_model.type())


def _issue_from_libcellml(issue, file: str) -> Issue:
    level = {
        libcellml.Issue.Level.ERROR: "error",
        libcellml.Issue.Level.WARNING: "warning",
    }.get(issue.level(), "message")
    component = variable = ""
    try:
        item = issue.item()
        kind = item.type()
        T = libcellml.CellmlElementType
        if kind == T.VARIABLE:
            v = item.variable()
            variable = v.name()
            if v.parent() is not None:
                component = v.parent().name()
        elif kind == T.COMPONENT:
            component = item.component().name()
        elif kind in (T.MATH, T.COMPONENT_REF):
            c = item.component()
            component = c.name() if c is not None else ""
    except Exception:  # libcellml items are optional; the description still says it
        pass
    return Issue(level, issue.description(), file, component, variable)


def _collect(logger, file: str) -> list[Issue]:
    return [_issue_from_libcellml(logger.issue(i), file) for i in range(logger.issueCount())]


def parse_model(path: str | os.PathLike) -> tuple[libcellml.Model, list[Path], str, list[Issue]]:
    """Parse (and flatten, if it imports) a CellML file."""
    path = Path(path)
    text = _read_text(path)
    root = _xml_root(path, text)
    version = CELLML_NAMESPACES.get(_namespace(root.tag))
    if version is None or not root.tag.endswith("}model"):
        raise CellMLError(
            f"{path}: not a CellML model (root element is '{root.tag}'; expected "
            "<model> in a CellML 1.0, 1.1 or 2.0 namespace)"
        )
    imported = scan_imports(path)
    parser = libcellml.Parser(False)
    model = parser.parseModel(text)
    issues = [i for i in _collect(parser, str(path)) if i.level != "message"]
    errors = [i for i in issues if i.level == "error"]
    if errors or model is None:
        raise CellMLError(f"{path}: libcellml could not parse the model", errors)
    if imported:
        importer = libcellml.Importer(False)
        importer.resolveImports(model, str(path.resolve().parent) + os.sep)
        imp_issues = _collect(importer, str(path))
        if any(i.level == "error" for i in imp_issues):
            raise CellMLError(f"{path}: imports could not be resolved", imp_issues)
        model = importer.flattenModel(model)
        if model is None:
            raise CellMLError(f"{path}: flattening the imported model failed", imp_issues)
    return model, [path.resolve()] + imported, version, [i for i in issues if i.level == "warning"]


def find_variable(model: libcellml.Model, qname: str, file: str = "") -> libcellml.Variable:
    """Look up ``component/variable`` anywhere in the (flattened) model."""
    if "/" not in qname:
        raise CellMLError(f"variable name '{qname}' must be written as component/variable")
    comp_name, var_name = qname.rsplit("/", 1)

    def search(parent):
        for i in range(parent.componentCount()):
            c = parent.component(i)
            if c.name() == comp_name:
                return c
            found = search(c)
            if found is not None:
                return found
        return None

    comp = search(model)
    if comp is None:
        raise CellMLError(f"{file or '<model>'}: no component '{comp_name}' (asked for '{qname}')")
    var = comp.variable(var_name)
    if var is None:
        names = sorted(comp.variable(i).name() for i in range(comp.variableCount()))
        raise CellMLError(
            f"{file or '<model>'}: component '{comp_name}' has no variable '{var_name}'; "
            f"it has: {', '.join(names)}"
        )
    return var


def analyse_model(path: str | os.PathLike, externals: list[str] = ()) -> AnalysedModel:
    """Parse, validate and analyse; ``externals`` become analyser external variables."""
    model, files, version, warnings = parse_model(path)
    path = Path(path)
    validator = libcellml.Validator()
    validator.validateModel(model)
    v_issues = _collect(validator, str(path))
    v_errors = [i for i in v_issues if i.level == "error"]
    if v_errors:
        raise CellMLError(f"{path}: the model is not valid CellML", v_errors)
    warnings += [i for i in v_issues if i.level == "warning"]

    analyser = libcellml.Analyser()
    for qname in externals:
        var = find_variable(model, qname, str(path))
        analyser.addExternalVariable(libcellml.AnalyserExternalVariable(var))
    analyser.analyseModel(model)
    a_issues = _collect(analyser, str(path))
    a_errors = [i for i in a_issues if i.level == "error"]
    am = analyser.analyserModel()
    kind = libcellml.AnalyserModel.typeAsString(am.type())
    if a_errors:
        raise CellMLError(f"{path}: analysis failed ({kind})", a_errors)
    if am.type() not in (libcellml.AnalyserModel.Type.ODE, libcellml.AnalyserModel.Type.ALGEBRAIC):
        raise UnsupportedModelError(
            f"{path}: the analyser classifies this model as {kind.upper()}; "
            "myoforge generates kernels for ODE and ALGEBRAIC models only"
        )
    warnings += [i for i in a_issues if i.level == "warning"]
    return AnalysedModel(path, files, version, model, am, list(externals), warnings)
