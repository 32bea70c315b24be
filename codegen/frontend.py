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
import signal
import sys
import time
import re
from dataclasses import dataclass, field
from pathlib import Path

import libcellml

from .errors import CellMLError, Issue, UnsupportedModelError
from .xmlscan import (CELLML_NAMESPACES, _namespace, _read_text, _xml_root, locate_issues, math_structure_issues,
                      number_range_issues, scan_imports)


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
    text: str = ""                                  # the model file's text as parsed (after the repairs)
    timings: dict = field(default_factory=dict)     # seconds per front-end stage (parse, validate, analyse)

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
    text = issue.description()
    if len(text) > 400:  # the W3C DTD messages list every allowed element
        text = text[:400] + " ..."
    return Issue(level, text, file, component, variable)


def _collect(logger, file: str) -> list[Issue]:
    return [_issue_from_libcellml(logger.issue(i), file) for i in range(logger.issueCount())]


def read_model_text(path, strict: bool = False) -> tuple[str, list[Issue]]:
    """The file's text after the lenient repairs (none if ``strict``), with a
    warning per repair (see :mod:`.repair`)."""
    from .repair import repair

    path = Path(path)
    text = _read_text(path)
    _xml_root(path, text)  # well-formed, no entities: checked before any edit
    notes: list[Issue] = []
    if not strict:
        text, notes = repair(text, str(path))
    return text, notes


def _equivalence_set(var) -> list:
    """``var`` first, then every variable connected to it (directly or through others)."""
    def key(v):
        return (v.parent().name() if v.parent() is not None else "", v.name())

    seen, todo, found = {key(var)}, [var], [var]
    while todo:
        v = todo.pop()
        for i in range(v.equivalentVariableCount()):
            e = v.equivalentVariable(i)
            if key(e) not in seen:
                seen.add(key(e))
                todo.append(e)
                found.append(e)
    return found


def apply_values(model, values: dict, file: str, source: str) -> list[Issue]:
    """Set initial values by ``component/variable`` (a parameter file), through libcellml.

    The value goes on the named variable; any other initial value in its
    connected set is removed (one value per set), and each change is
    reported.  Unknown names raise one error listing them all.
    """
    notes, errors = [], []
    for qname, value in values.items():
        try:
            var = find_variable(model, qname, file)
        except CellMLError as exc:
            errors.append(Issue("error", f"parameter file {source}: {exc.summary.split(': ', 1)[-1]}", file,
                                *qname.rsplit("/", 1) if "/" in qname else ("", qname)))
            continue
        comp, name = qname.rsplit("/", 1)
        for other in _equivalence_set(var)[1:]:
            if other.initialValue() != "":
                where = f"{other.parent().name()}/{other.name()}" if other.parent() is not None else other.name()
                notes.append(Issue("warning", f"set (parameter-file): initial value {other.initialValue()} of the "
                                   f"connected {where} removed, the value is taken from {source}", file, comp, name))
                other.removeInitialValue()
        old = var.initialValue()
        var.setInitialValue(repr(float(value)))
        what = f"initial value {old} replaced by {value!r}" if old != "" else f"initial value {value!r}"
        notes.append(Issue("warning", f"set (parameter-file): {what} from {source}", file, comp, name))
    if errors:
        raise CellMLError(f"{file}: the parameter file {source} does not fit the model", errors)
    return notes


def parse_model(path: str | os.PathLike, strict: bool = False, values=None,
                values_source: str = "") -> tuple[libcellml.Model, list[Path], str, list[Issue], str]:
    """Parse (and flatten, if it imports) a CellML file, after the lenient repairs unless ``strict``;
    returns (model, files, CellML version, warnings, the text that was parsed)."""
    path = Path(path)
    text, notes = read_model_text(path, strict)
    root = _xml_root(path, text)
    version = CELLML_NAMESPACES.get(_namespace(root.tag))
    if version is None or not root.tag.endswith("}model"):
        raise CellMLError(
            f"{path}: not a CellML model (root element is '{root.tag}'; expected "
            "<model> in a CellML 1.0, 1.1 or 2.0 namespace)"
        )
    imported = scan_imports(path)
    from .repair import first_cdata

    line = first_cdata(text)
    if line is not None:
        raise CellMLError(f"{path}:{line}: a CDATA section: libcellml 0.7 aborts on CDATA, so myoforge does not "
                          "pass it on; without --strict it is rewritten as the same, escaped, character data")
    bad_math = math_structure_issues(text, str(path))
    for imp in imported:
        bad_math += math_structure_issues(_read_text(imp), str(imp))
    if bad_math:
        raise CellMLError(f"{path}: malformed MathML", bad_math)
    bad_numbers = number_range_issues(text, str(path))
    for imp in imported:
        bad_numbers += number_range_issues(_read_text(imp), str(imp))
    if bad_numbers:
        raise CellMLError(f"{path}: a number does not fit a double", bad_numbers)
    parser = libcellml.Parser(False)
    model = parser.parseModel(text)
    issues = [i for i in _collect(parser, str(path)) if i.level != "message"]
    errors = [i for i in issues if i.level == "error"]
    if errors or model is None:
        raise CellMLError(f"{path}: libcellml could not parse the model", locate_issues(errors, text))
    if imported:
        importer = libcellml.Importer(False)
        importer.resolveImports(model, str(path.resolve().parent) + os.sep)
        imp_issues = _collect(importer, str(path))
        if any(i.level == "error" for i in imp_issues):
            raise CellMLError(f"{path}: imports could not be resolved", imp_issues)
        model = importer.flattenModel(model)
        if model is None:
            raise CellMLError(f"{path}: flattening the imported model failed", imp_issues)
    one_math_per_component(model)
    if values:
        notes += apply_values(model, values, str(path), values_source)
    return model, [path.resolve()] + imported, version, notes + [i for i in issues if i.level == "warning"], text


def _components(parent):
    for i in range(parent.componentCount()):
        c = parent.component(i)
        yield c
        yield from _components(c)


def merged_math(math: str) -> str:
    """A component's MathML as one ``<math>`` element holding every equation of its ``<math>`` elements,
    in their order; ``math`` itself where there is at most one, or where merging is not plainly the same
    (two elements bind one namespace prefix to different URIs, or the text is not well-formed XML)."""
    if math.count("<math") < 2:
        return math
    from xml.dom import minidom
    from xml.parsers.expat import ExpatError

    try:
        doc = minidom.parseString("<m>" + math + "</m>")
    except ExpatError:
        return math
    roots = [n for n in doc.documentElement.childNodes if n.nodeType == n.ELEMENT_NODE]
    if len(roots) < 2 or any(r.tagName != roots[0].tagName for r in roots):
        return math
    first = roots[0]
    for root in roots[1:]:
        for name, value in root.attributes.items():  # the namespace declarations (math has no other attributes)
            if not first.hasAttribute(name):
                first.setAttribute(name, value)
            elif first.getAttribute(name) != value:
                return math
        for child in list(root.childNodes):
            first.appendChild(child)
    return first.toxml()


def one_math_per_component(model: libcellml.Model) -> None:
    """Merge each component's ``<math>`` elements into one, in place.

    CellML gives a component the union of its math elements' equations, so
    this changes nothing the validator or the analyser sees but their cost:
    libcellml 0.7 parses the MathML DTD once per math element it validates
    (and the analyser validates first), about 20 ms each on our machine.
    Shorten, 133 math elements in 14 components: validation 4.3 -> 0.5 s,
    analysis 4.3 -> 0.6 s, libcellml's own generated code the same to the
    byte."""
    for comp in _components(model):
        math = comp.math()
        merged = merged_math(math)
        if merged is not math:
            comp.setMath(merged)


def find_variable(model: libcellml.Model, qname: str, file: str = "") -> libcellml.Variable:
    """Look up ``component/variable`` anywhere in the (flattened) model."""
    if "/" not in qname:
        raise CellMLError(f"variable name '{qname}' must be written as component/variable")
    comp_name, var_name = qname.rsplit("/", 1)

    comp = next((c for c in _components(model) if c.name() == comp_name), None)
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


def _with_hint(model, issue: Issue) -> Issue:
    """Add what to do to an under-constraint issue, where the variable tells us."""
    if not issue.component or not issue.variable:
        return issue
    try:
        var = find_variable(model, f"{issue.component}/{issue.variable}")
    except CellMLError:
        return issue
    hint = ""
    if var.equivalentVariableCount() == 0 and var.interfaceType() != "":
        hint = ("it is an interface variable connected to nothing: is this file a fragment meant to be "
                "imported by another model?")
    elif "not initialised" in issue.message:
        hint = "give it an initial value (parameter file)"
    elif "unknown" in issue.message:
        hint = ("libcellml cannot place it: it has no equation or value, or the equations around it do "
                "not determine it")
    if not hint:
        return issue
    return Issue(issue.level, f"{issue.message} ({hint})", issue.file, issue.component, issue.variable, issue.line)


_UNITS_MISMATCH = re.compile(r"Variable '([^']+)' in component '([^']+)' has units of '([^']+)' and an equivalent "
                            r"variable '([^']+)' in component '([^']+)' with non-matching units of '([^']+)'")


def _pass_unconverted(model, issues, validator, file):
    """Lenient: connected variables whose units cannot be converted (invalid CellML).

    The first variable takes the second's units, so the value passes between
    the components unconverted, as a tool without units checking would pass
    it; each case is reported as a warning naming both variables and units.
    The analyser then checks the equations' units again and warns where they
    no longer agree.  ``strict`` keeps these as errors.
    """
    notes = []
    for i in issues:
        m = _UNITS_MISMATCH.search(i.message) if i.level == "error" else None
        if not m:
            continue
        var_a, comp_a, units_a, var_b, comp_b, units_b = m.groups()
        try:
            a = find_variable(model, f"{comp_a}/{var_a}", file)
            b = find_variable(model, f"{comp_b}/{var_b}", file)
        except CellMLError:
            continue
        a.setUnits(b.units())
        notes.append(Issue("warning", f"repaired (units-mismatch): {comp_a}/{var_a} in '{units_a}' is connected to "
                           f"{comp_b}/{var_b} in '{units_b}', which cannot be converted; the value is passed "
                           "unconverted (--strict makes this an error)", file, comp_a, var_a))
    if not notes:
        return issues
    validator.validateModel(model)
    return notes + _collect(validator, file)


def _signal_name(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def run_guarded(work, path, what: str = "libcellml") -> None:
    """Run ``work(stage)`` in a forked child first, so that a crash inside libcellml cannot take the caller down.

    libcellml 0.7 aborts (uncaught C++ exceptions) or segfaults on some
    malformed files that pass its parser.  The child runs the same libcellml
    stages; ``stage(name)`` reports how far it got.  If the child dies by a
    signal, this raises a :class:`CellMLError` naming the file, the stage and
    the signal (and libcellml's last words on stderr); if the child finishes
    or raises a Python error, the caller then runs the stages itself and gets
    the ordinary result or error.  ``MYOFORGE_NO_CRASH_GUARD=1`` switches the
    guard off (half the libcellml time, no protection); so does a platform
    without ``fork``."""
    if os.environ.get("MYOFORGE_NO_CRASH_GUARD") == "1" or not hasattr(os, "fork"):
        return
    import tempfile

    from .build import _prctl

    prctl = _prctl()
    r, w = os.pipe()
    with tempfile.TemporaryFile() as err:
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: no return from here
            try:
                if prctl is not None:
                    prctl(1, 9)  # PR_SET_PDEATHSIG: killed with the caller (a timeout or kill left it running)
                import faulthandler

                faulthandler.disable()  # its dump would bury libcellml's own last words
                os.close(r)
                os.dup2(err.fileno(), 2)
                work(lambda name: os.write(w, (name + "\n").encode()))
            except BaseException:  # noqa: BLE001 - the parent reruns and reports it properly
                pass
            os._exit(0)
        os.close(w)
        with os.fdopen(r, "rb") as pipe:
            stages = pipe.read().decode(errors="replace").split()
        _, status = os.waitpid(pid, 0)
        if not os.WIFSIGNALED(status):
            return
        err.seek(0)
        said = [ln.strip() for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
    stage = stages[-1] if stages else "parse"
    last = f"; it said: {' / '.join(said[-2:])[:300]}" if said else ""
    raise CellMLError(
        f"{path}: {what} crashed (it died by {_signal_name(os.WTERMSIG(status))}) in its {stage} stage{last}. "
        "myoforge ran that stage in a child process, so only the child died. The file is malformed in a way "
        "libcellml does not check; check the equations of that stage (--strict shows the file as it stands), "
        "and please report the file to libcellml")


MISSING_VALUES = ("refuse", "zero")


def missing_value_names(exc: CellMLError) -> list[str]:
    """``component/variable`` of every variable an under-constrained analysis says has no value."""
    out = []
    for i in exc.issues:
        if "connected to nothing" in i.message:  # an import fragment's interface: not a value left out
            continue
        if i.component and i.variable and ("not initialised" in i.message or "is unknown" in i.message):
            q = f"{i.component}/{i.variable}"
            if q not in out:
                out.append(q)
    return out


def zero_missing_values(path, strict: bool = False, values=None, values_source: str = "",
                        rounds: int = 10) -> dict:
    """Myokit's way with an under-constrained model, on request (``--missing-values zero``): every state
    without an initial value and every constant without a value gets 0.  Returns the values to add
    (``{component/variable: 0.0}``; empty if the model is complete); each one is then reported as a
    warning by the parameter-file mechanism."""
    found: dict = {}
    for _ in range(rounds):
        try:
            analyse_model(path, [], strict, {**found, **(values or {})}, values_source)
            return found
        except CellMLError as exc:
            names = [q for q in missing_value_names(exc) if q not in found and q not in (values or {})]
            if not names:
                return found  # another problem: the caller's own analysis reports it
            found.update({q: 0.0 for q in names})
    return found


def analyse_model(path: str | os.PathLike, externals: list[str] = (), strict: bool = False, values=None,
                  values_source: str = "") -> AnalysedModel:
    """Parse, validate and analyse; ``externals`` become analyser external variables.

    ``strict`` turns the lenient repairs off; ``values`` (``{component/variable:
    number}``, e.g. from a parameter file) sets initial values before analysis.
    The libcellml stages run in a child process first (:func:`run_guarded`)."""
    run_guarded(lambda stage: _analyse_model(path, externals, strict, values, values_source, stage), path)
    timings: dict = {}
    clock = {"stage": None, "t": time.perf_counter()}

    def stage(name):
        now = time.perf_counter()
        if clock["stage"] is not None:
            timings[clock["stage"]] = timings.get(clock["stage"], 0.0) + now - clock["t"]
        clock["stage"], clock["t"] = name, now

    try:
        analysed = _analyse_model(path, externals, strict, values, values_source, stage)
    finally:
        stage(None)
    analysed.timings = timings
    return analysed


def front_end(path: str | os.PathLike, inputs=(), strict: bool = False, values=None,
              values_source: str = "") -> AnalysedModel:
    """Stage 1 of the chain: the file as libcellml analyses it, for a model with these ``inputs``.

    The model is analysed as it is; only if that fails (say an input has no
    equation, which leaves the model under-constrained) is it analysed again
    with the inputs declared as libcellml external variables.  The result's
    ``timings`` hold the seconds of each libcellml stage, summed over both
    tries (the guard's child excluded)."""
    t0 = time.perf_counter()
    try:
        return analyse_model(path, [], strict, values, values_source)
    except CellMLError:
        if not inputs:
            raise
        first = time.perf_counter() - t0
    analysed = analyse_model(path, list(inputs), strict, values, values_source)
    analysed.timings["first try"] = first
    return analysed


def _analyse(model, externals, path):
    analyser = libcellml.Analyser()
    for qname in externals:
        var = find_variable(model, qname, str(path))
        analyser.addExternalVariable(libcellml.AnalyserExternalVariable(var))
    analyser.analyseModel(model)
    return analyser


def _analyse_model(path, externals=(), strict=False, values=None, values_source="", stage=lambda name: None):
    stage("parse")
    model, files, version, warnings, text = parse_model(path, strict, values, values_source)
    path = Path(path)
    # libcellml's analyser validates the model itself first (as long as the validator alone) and, if the
    # validator finds any issue, returns INVALID with the validator's issues.  So a valid model is analysed
    # straight away, and only a model the analyser calls INVALID is validated here, for our own reading of
    # the validator's issues (their lines, the lenient units repair) and then analysed again.
    stage("analyse")
    analyser = _analyse(model, externals, path)
    if analyser.analyserModel().type() == libcellml.AnalyserModel.Type.INVALID:
        stage("validate")
        validator = libcellml.Validator()
        validator.validateModel(model)
        v_issues = _collect(validator, str(path))
        if any(i.level == "error" for i in v_issues):
            v_issues = locate_issues(v_issues, text)
        if not strict and any(i.level == "error" and "non-matching units" in i.message for i in v_issues):
            v_issues = _pass_unconverted(model, v_issues, validator, str(path))
        v_errors = [i for i in v_issues if i.level == "error"]
        if v_errors:
            raise CellMLError(f"{path}: the model is not valid CellML", v_errors)
        warnings += [i for i in v_issues if i.level == "warning"]
        if v_issues:  # the analyser's INVALID was the validator's: analyse the (repaired) model again
            stage("analyse")
            analyser = _analyse(model, externals, path)
    a_issues = _collect(analyser, str(path))
    a_errors = [i for i in a_issues if i.level == "error"]
    am = analyser.analyserModel()
    kind = libcellml.AnalyserModel.typeAsString(am.type())
    if a_errors:
        summary = f"{path}: analysis failed ({kind})"
        if am.type() == libcellml.AnalyserModel.Type.UNDERCONSTRAINED:
            a_errors = [_with_hint(model, i) for i in a_errors]
            summary += ("; supply the missing values without editing the file with a parameter file "
                        "(--parameter-file values.toml, entries \"component/variable\" = value)")
        raise CellMLError(summary, a_errors)
    T = libcellml.AnalyserModel.Type
    if am.type() not in (T.ODE, T.ALGEBRAIC, T.DAE, T.NLA):
        raise UnsupportedModelError(
            f"{path}: the analyser classifies this model as {kind.upper()}; "
            "myoforge generates kernels for ODE, ALGEBRAIC, DAE and NLA models"
        )
    warnings += [i for i in a_issues if i.level == "warning"]
    return AnalysedModel(path, files, version, model, am, list(externals), warnings, text)
