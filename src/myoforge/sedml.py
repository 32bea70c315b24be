"""SED-ML simulation experiments and COMBINE/OMEX archives, run on myoforge's kernels.

    myoforge run experiment.sedml [-o OUT]            # the SED-ML beside its CellML model(s)
    myoforge run -i archive.omex -o OUT               # BioSimulators' command-line convention

What is read (with libSED-ML and libCOMBINE, the field's libraries: ``pip install "myoforge[sedml]"``):

- models by ``source``: a CellML file beside the SED-ML or inside the archive, with ``changeAttribute``
  changes of a variable's ``initial_value`` (``/cellml:model/cellml:component[@name='C']/cellml:variable
  [@name='V']/@initial_value``). A changed constant becomes a run-time parameter of the kernel (one build
  serves every value); a changed state is its initial value. Other kinds of change are refused, naming them;
- uniform time courses (initial time, output start, output end, number of points) with KiSAO algorithms:
  CVODE (KISAO_0000019) and LSODA (KISAO_0000088), with their relative and absolute tolerances
  (KISAO_0000209, KISAO_0000211), the maximum number of steps (KISAO_0000415) and the maximum step
  (KISAO_0000467). An unknown algorithm is refused with the list of those supported;
- tasks (a model and a simulation), and repeated tasks that scan variables over uniform or vector ranges
  with ``setValue`` changes, resetting the model each iteration (a scan's data set is one column per
  iteration); other repeated tasks are not executed, and the log says why;
- data generators: math over task variables (``target`` XPath to a CellML variable, or the time symbol);
- outputs: reports (CSV, one file per report) and 2D plots (PNG).

What is written, as the BioSimulators conventions lay it out: ``OUT/<sedml file>/<report id>.csv`` and
``OUT/<sedml file>/<plot id>.png``, and ``OUT/log.yaml`` with each task's and output's status
(SUCCEEDED, FAILED or SKIPPED) and the reason. The exit status is 0 when every task and output succeeded,
1 otherwise. (The conventions' HDF5 report file needs h5py, which myoforge does not require: the CSV files
carry the same columns.)
"""
from __future__ import annotations

import ast
import math
import re
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KISAO_BACKENDS = {"KISAO:0000019": "cvode", "KISAO:0000088": "lsoda"}
KISAO_PARAMETERS = {"KISAO:0000209": "rtol", "KISAO:0000211": "atol", "KISAO:0000415": "max_steps_per_segment",
                    "KISAO:0000467": "max_step"}
TIME_SYMBOL = "urn:sedml:symbol:time"
_VARIABLE = re.compile(r"/cellml:model/cellml:component\[@name=['\"]([^'\"]+)['\"]\]"
                       r"/cellml:variable\[@name=['\"]([^'\"]+)['\"]\](/@initial_value)?$")


class SedmlError(ValueError):
    """A SED-ML file or archive that cannot be run as written; the message names the file and the element."""


def _kisao(text: str) -> str:
    return (text or "").replace("_", ":").upper()


def variable_of(target: str, where: str) -> str:
    """``component/variable`` of a CellML XPath target."""
    m = _VARIABLE.match((target or "").strip())
    if not m:
        raise SedmlError(f"{where}: target {target!r} is not a CellML variable "
                         "(/cellml:model/cellml:component[@name='C']/cellml:variable[@name='V'])")
    return f"{m.group(1)}/{m.group(2)}"


# -- the document ----------------------------------------------------------------------------------------


@dataclass
class Experiment:
    """What a SED-ML file asks for, read into plain Python."""

    path: Path
    models: dict = field(default_factory=dict)        # id -> (CellML path, {name: value})
    simulations: dict = field(default_factory=dict)   # id -> dict (t0, start, end, points, backend, options)
    tasks: dict = field(default_factory=dict)         # id -> (model id, simulation id) or None (not runnable)
    skipped: dict = field(default_factory=dict)       # element id -> reason it is not executed
    skipped_tasks: list = field(default_factory=list)
    repeated: dict = field(default_factory=dict)      # id -> {"values": [{name: value} per iteration], "subtasks"}
    generators: dict = field(default_factory=dict)    # id -> (formula, {variable id: (task, name or TIME)})
    labels: dict = field(default_factory=dict)        # data generator id -> its name (or id)
    outputs: list = field(default_factory=list)       # (kind, id, name, [(label, generator id) or (x, y)])


def read_sedml(path) -> Experiment:
    """Read a SED-ML file (models resolved beside it)."""
    try:
        import libsedml
    except ImportError:
        raise SedmlError("SED-ML needs libSED-ML: pip install \"myoforge[sedml]\" (python-libsedml)") from None
    path = Path(path)
    if not path.is_file():
        raise SedmlError(f"{path}: no such SED-ML file")
    doc = libsedml.readSedMLFromFile(str(path))
    errors = [doc.getError(i) for i in range(doc.getNumErrors())
              if doc.getError(i).getSeverity() >= libsedml.LIBSEDML_SEV_ERROR]
    if errors:
        e = errors[0]
        raise SedmlError(f"{path}, line {e.getLine()}: {e.getMessage().strip()}")
    ex = Experiment(path)
    for m in doc.getListOfModels():
        where = f"{path.name}: model {m.getId()!r}"
        lang = m.getLanguage() or ""
        if "cellml" not in lang.lower():
            ex.skipped[m.getId()] = f"language {lang!r}: myoforge runs CellML models"
            continue
        source = path.parent / m.getSource()
        if not source.is_file():
            raise SedmlError(f"{where}: the model file {m.getSource()!r} is not there ({source})")
        values = {}
        for c in m.getListOfChanges():
            kind = c.getElementName()
            if kind != "changeAttribute":
                raise SedmlError(f"{where}: a {kind} change; myoforge applies changeAttribute of initial_value only")
            if not c.getTarget().strip().endswith("/@initial_value"):
                raise SedmlError(f"{where}: change of {c.getTarget()!r}: only a variable's initial_value can change")
            try:
                values[variable_of(c.getTarget(), where)] = float(c.getNewValue())
            except ValueError:
                raise SedmlError(f"{where}: new value {c.getNewValue()!r} is not a number") from None
        ex.models[m.getId()] = (source, values)
    for s in doc.getListOfSimulations():
        where = f"{path.name}: simulation {s.getId()!r}"
        if s.getElementName() != "uniformTimeCourse":
            ex.skipped[s.getId()] = f"a {s.getElementName()}: myoforge runs uniform time courses"
            continue
        alg = s.getAlgorithm()
        kisao = _kisao(alg.getKisaoID())
        if kisao not in KISAO_BACKENDS:
            raise SedmlError(f"{where}: algorithm {alg.getKisaoID()!r} is not supported; use one of "
                             + ", ".join(f"{k.replace(':', '_')} ({v})" for k, v in KISAO_BACKENDS.items()))
        options = {}
        for par in alg.getListOfAlgorithmParameters():
            key = KISAO_PARAMETERS.get(_kisao(par.getKisaoID()))
            if key is None:
                raise SedmlError(f"{where}: algorithm parameter {par.getKisaoID()!r} is not supported; use "
                                 + ", ".join(k.replace(':', '_') for k in KISAO_PARAMETERS))
            value = float(par.getValue())
            options[key] = int(value) if key == "max_steps_per_segment" else value
        points = s.getNumberOfSteps() if s.isSetNumberOfSteps() else s.getNumberOfPoints()
        ex.simulations[s.getId()] = {"t0": s.getInitialTime(), "start": s.getOutputStartTime(),
                                     "end": s.getOutputEndTime(), "points": int(points),
                                     "backend": KISAO_BACKENDS[kisao], "options": options}
    for t in doc.getListOfTasks():
        if t.getElementName() == "repeatedTask":
            try:
                ex.repeated[t.getId()] = _repeated(t, f"{path.name}: repeated task {t.getId()!r}", libsedml)
            except SedmlError as exc:
                ex.skipped[t.getId()] = str(exc).split(": ", 2)[-1]
                ex.skipped_tasks.append(t.getId())
            continue
        if t.getElementName() != "task":
            ex.skipped[t.getId()] = f"a {t.getElementName()}: not executed by myoforge yet"
            ex.skipped_tasks.append(t.getId())
            continue
        ex.tasks[t.getId()] = (t.getModelReference(), t.getSimulationReference())
    for g in doc.getListOfDataGenerators():
        variables = {}
        for v in g.getListOfVariables():
            if v.isSetSymbol():
                if v.getSymbol() != TIME_SYMBOL:
                    raise SedmlError(f"{path.name}: data generator {g.getId()!r}: symbol {v.getSymbol()!r}")
                variables[v.getId()] = (v.getTaskReference(), None)
            else:
                variables[v.getId()] = (v.getTaskReference(),
                                        variable_of(v.getTarget(), f"{path.name}: variable {v.getId()!r}"))
        ex.generators[g.getId()] = (libsedml.formulaToL3String(g.getMath()), variables)
        ex.labels[g.getId()] = g.getName() or g.getId()
    for o in doc.getListOfOutputs():
        kind = o.getElementName()
        if kind == "report":
            ex.outputs.append(("report", o.getId(), o.getName() or o.getId(),
                               [(d.getLabel() or d.getId(), d.getDataReference()) for d in o.getListOfDataSets()]))
        elif kind == "plot2D":
            ex.outputs.append(("plot2D", o.getId(), o.getName() or o.getId(),
                               [(c.getXDataReference(), c.getYDataReference(), c.getName() or c.getId())
                                for c in o.getListOfCurves()]))
        else:
            ex.skipped[o.getId()] = f"a {kind} output: myoforge writes reports and 2D plots"
    return ex


def _range_values(r, where):
    kind = r.getElementName()
    if kind == "uniformRange":
        n = r.getNumberOfSteps() if r.isSetNumberOfSteps() else r.getNumberOfPoints()
        if r.getType() == "log":
            return list(np.geomspace(r.getStart(), r.getEnd(), int(n) + 1))
        return list(np.linspace(r.getStart(), r.getEnd(), int(n) + 1))
    if kind == "vectorRange":
        return [float(v) for v in r.getValues()]
    raise SedmlError(f"{where}: a {kind}: myoforge scans uniform and vector ranges")


def _repeated(t, where, libsedml) -> dict:
    """A parameter scan: the values of its changed variables at each iteration of its master range, and the
    plain tasks it repeats (in order). Only scans that reset the model every iteration are run."""
    if not t.getResetModel():
        raise SedmlError(f"{where}: resetModel=\"false\" (each iteration continuing from the last) is not run "
                         "by myoforge yet")
    ranges = {r.getId(): _range_values(r, where) for r in t.getListOfRanges()}
    master = ranges.get(t.getRangeId())
    if master is None:
        raise SedmlError(f"{where}: its range {t.getRangeId()!r} is not among its ranges")
    if any(len(v) != len(master) for v in ranges.values()):
        raise SedmlError(f"{where}: ranges of different lengths (functional ranges are not run yet)")
    changes = []
    for c in t.getListOfTaskChanges():
        if c.getNumVariables():
            raise SedmlError(f"{where}: a setValue that reads model variables is not run yet")
        changes.append((variable_of(c.getTarget(), where), libsedml.formulaToL3String(c.getMath())))
    values = []
    for i in range(len(master)):
        at = {rid: v[i] for rid, v in ranges.items()}
        values.append({name: float(evaluate(formula, at)) for name, formula in changes})
    subtasks = [st.getTask() for st in sorted(t.getListOfSubTasks(), key=lambda st: st.getOrder())]
    return {"values": values, "subtasks": subtasks}


# -- math over task variables -------------------------------------------------------------------------------

_FUNCTIONS = {"exp": np.exp, "ln": np.log, "log10": np.log10, "sqrt": np.sqrt, "abs": np.abs, "sin": np.sin,
              "cos": np.cos, "tan": np.tan, "floor": np.floor, "ceil": np.ceil, "pow": np.power,
              "max": np.maximum, "min": np.minimum}
_CONSTANTS = {"pi": math.pi, "exponentiale": math.e, "true": True, "false": False}


def evaluate(formula: str, values: dict) -> np.ndarray:
    """A data generator's L3 formula (``V * 2``, ``exp(x)``, ``a^2``) over arrays, with only arithmetic,
    the functions above and the variables given."""
    tree = ast.parse(formula.replace("^", "**"), mode="eval")

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name):
            if node.id in values:
                return values[node.id]
            if node.id in _CONSTANTS:
                return _CONSTANTS[node.id]
            raise SedmlError(f"data generator math: unknown name {node.id!r} in {formula!r}")
        if isinstance(node, ast.BinOp):
            a, b = ev(node.left), ev(node.right)
            ops = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide,
                   ast.Pow: np.power}
            if type(node.op) in ops:
                return ops[type(node.op)](a, b)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCTIONS:
            return _FUNCTIONS[node.func.id](*[ev(a) for a in node.args])
        raise SedmlError(f"data generator math: {ast.unparse(node)!r} in {formula!r} is not supported")

    return np.asarray(ev(tree), dtype=float)


# -- running ------------------------------------------------------------------------------------------------


@dataclass
class TaskResult:
    t: np.ndarray
    columns: dict          # "component/variable" -> values at t


def run_task(ex: Experiment, task_id: str, kernels: dict, extra: dict | None = None) -> TaskResult:
    """Simulate one task with myoforge (the model compiled once per set of changed constants); ``extra``:
    further variable values (a scan's iteration) over the model's own changes."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel, simulate

    model_id, sim_id = ex.tasks[task_id]
    if model_id not in ex.models:
        raise SedmlError(f"task {task_id!r}: model {model_id!r} is {ex.skipped.get(model_id, 'not defined')}")
    if sim_id not in ex.simulations:
        raise SedmlError(f"task {task_id!r}: simulation {sim_id!r} is {ex.skipped.get(sim_id, 'not defined')}")
    source, values = ex.models[model_id]
    values = {**values, **(extra or {})}
    sim = ex.simulations[sim_id]
    probe = kernels.get((source, ())) or Kernel(compile_model(source))
    kernels[(source, ())] = probe
    constants = tuple(sorted(n for n in values if n not in probe.state_names))
    kernel = kernels.get((source, constants))
    if kernel is None:
        kernel = kernels[(source, constants)] = Kernel(compile_model(source, parameters=list(constants)))
    params = {n: values[n] for n in constants}
    y0 = {n: v for n, v in values.items() if n not in constants}
    # numberOfPoints (numberOfSteps in L1V4) counts the intervals: points + 1 output times from the start
    t_eval = np.linspace(sim["start"], sim["end"], sim["points"] + 1)
    r = simulate(kernel, t0=sim["t0"], t_end=sim["end"], t_eval=t_eval, parameters=params or None,
                 y0=y0 or None, backend=sim["backend"], **sim["options"])
    return TaskResult(r.t, {n: r[n] for n in r.names()})


def run(path, out, archive_name: str | None = None) -> dict:
    """Run a SED-ML file; writes the reports and plots under ``out``; returns the log as a dict."""
    path, out = Path(path), Path(out)
    folder = out / (archive_name or path.name)
    folder.mkdir(parents=True, exist_ok=True)
    log = {"location": str(archive_name or path.name), "status": "SUCCEEDED", "tasks": {}, "outputs": {},
           "skipped": {}}
    t_start = time.perf_counter()
    ex = read_sedml(path)
    log["skipped"] = dict(ex.skipped)
    results, kernels = {}, {}
    for task_id in list(ex.tasks) + list(ex.repeated) + ex.skipped_tasks:
        if task_id in ex.repeated:
            t0 = time.perf_counter()
            try:
                rep = ex.repeated[task_id]
                first = rep["subtasks"][0]
                if first not in ex.tasks:
                    raise SedmlError(f"its sub-task {first!r} is not a plain task")
                runs = [run_task(ex, first, kernels, extra) for extra in rep["values"]]
                results[task_id] = runs
                log["tasks"][task_id] = {"status": "SUCCEEDED", "seconds": round(time.perf_counter() - t0, 3),
                                         "iterations": len(runs)}
            except Exception as exc:  # noqa: BLE001
                log["tasks"][task_id] = {"status": "FAILED", "reason": str(exc).splitlines()[0]}
            continue
        if task_id not in ex.tasks:
            log["tasks"][task_id] = {"status": "SKIPPED", "reason": ex.skipped[task_id]}
            continue
        t0 = time.perf_counter()
        try:
            results[task_id] = run_task(ex, task_id, kernels)
            log["tasks"][task_id] = {"status": "SUCCEEDED", "seconds": round(time.perf_counter() - t0, 3)}
        except Exception as exc:  # noqa: BLE001 - one failed task is logged; the others still run
            log["tasks"][task_id] = {"status": "FAILED", "reason": str(exc).splitlines()[0]}
    data = {}

    def generator(gid):
        if gid in data:
            return data[gid]
        if gid not in ex.generators:
            raise SedmlError(f"no data generator {gid!r}")
        formula, variables = ex.generators[gid]
        values = {}
        for vid, (task, name) in variables.items():
            if task not in results:
                raise SedmlError(f"data generator {gid!r}: task {task!r} did not run "
                                 f"({log['tasks'].get(task, {}).get('reason', 'not defined')})")
            runs = results[task] if isinstance(results[task], list) else [results[task]]
            cols = []
            for res in runs:
                if name is None:
                    cols.append(res.t)
                elif name in res.columns:
                    cols.append(res.columns[name])
                else:
                    raise SedmlError(f"data generator {gid!r}: {name} is not a state, output or input of the kernel "
                                     "(an algebraic variable must be compiled as an output)")
            values[vid] = cols[0] if not isinstance(results[task], list) else np.array(cols)
        data[gid] = evaluate(formula, values)
        return data[gid]

    for kind, oid, name, items in ex.outputs:
        try:
            if kind == "report":
                cols = []
                for label, gid in items:  # a scan's data set is one column per iteration: label[0], label[1], ...
                    v = np.asarray(generator(gid))
                    cols += [(label, v)] if v.ndim < 2 else [(f"{label}[{i}]", row) for i, row in enumerate(v)]
                n = max(len(np.atleast_1d(c)) for _, c in cols)
                table = np.column_stack([np.broadcast_to(c, (n,)) for _, c in cols])
                np.savetxt(folder / f"{oid}.csv", table, delimiter=",", header=",".join(lab for lab, _ in cols),
                           comments="", fmt="%.17g")
            else:
                import matplotlib

                matplotlib.use("Agg")
                import matplotlib.pyplot as plt

                fig, ax = plt.subplots(figsize=(7, 4))
                for x, y, label in items:
                    xs, ys = np.asarray(generator(x)), np.asarray(generator(y))
                    if ys.ndim == 2:  # a scan: one line per iteration
                        for i in range(len(ys)):
                            ax.plot(xs[i] if xs.ndim == 2 else xs, ys[i], label=f"{label} [{i}]")
                    else:
                        ax.plot(xs, ys, label=label)
                ax.set_xlabel(" / ".join(dict.fromkeys(ex.labels.get(x, x) for x, _, _ in items)))
                ax.set_ylabel(" / ".join(dict.fromkeys(ex.labels.get(y, y) for _, y, _ in items)))
                ax.set_title(name)
                ax.legend(frameon=False)
                fig.tight_layout()
                fig.savefig(folder / f"{oid}.png", dpi=110)
                plt.close(fig)
            log["outputs"][oid] = {"status": "SUCCEEDED"}
        except Exception as exc:  # noqa: BLE001
            log["outputs"][oid] = {"status": "FAILED", "reason": str(exc).splitlines()[0]}
    statuses = [v["status"] for v in (*log["tasks"].values(), *log["outputs"].values())]
    log["status"] = "FAILED" if "FAILED" in statuses else "SUCCEEDED"
    log["seconds"] = round(time.perf_counter() - t_start, 3)
    return log


def run_archive(archive, out) -> list:
    """Run every SED-ML file of a COMBINE/OMEX archive (its manifest's, or every ``*.sedml``); returns the logs."""
    archive, out = Path(archive), Path(out)
    if not archive.is_file():
        raise SedmlError(f"{archive}: no such archive")
    with tempfile.TemporaryDirectory() as d:
        try:
            with zipfile.ZipFile(archive) as z:
                z.extractall(d)
        except zipfile.BadZipFile:
            raise SedmlError(f"{archive}: not a COMBINE/OMEX archive (not a zip file)") from None
        root = Path(d)
        locations = _manifest_sedml(root) or sorted(str(p.relative_to(root)) for p in root.rglob("*.sedml"))
        if not locations:
            raise SedmlError(f"{archive}: no SED-ML file in the archive")
        return [run(root / loc, out, archive_name=loc) for loc in locations]


def _manifest_sedml(root: Path) -> list:
    manifest = root / "manifest.xml"
    if not manifest.is_file():
        return []
    try:
        import libcombine
    except ImportError:
        raise SedmlError("COMBINE archives need libCOMBINE: pip install \"myoforge[sedml]\"") from None
    m = libcombine.readOMEXFromFile(str(manifest))
    out = []
    for i in range(m.getNumContents()):
        c = m.getContent(i)
        if "sed-ml" in c.getFormat().lower() and c.getLocation() not in (".", "./"):
            out.append(c.getLocation().lstrip("./") if c.getLocation().startswith("./") else c.getLocation())
    return out


def write_log(logs: list, out) -> Path:
    """``OUT/log.yaml``: the status of every SED-ML file, task and output (BioSimulators' log, simplified)."""
    lines = ["status: " + ("FAILED" if any(g["status"] == "FAILED" for g in logs) else "SUCCEEDED"),
             "sedDocuments:"]
    for g in logs:
        lines += [f"  - location: {g['location']!r}", f"    status: {g['status']}", f"    seconds: {g['seconds']}"]
        for section in ("tasks", "outputs"):
            lines.append(f"    {section}:")
            for k, v in g[section].items():
                lines.append(f"      - id: {k!r}")
                lines.append(f"        status: {v['status']}")
                if "reason" in v:
                    lines.append(f"        reason: {v['reason']!r}")
        if g["skipped"]:
            lines.append("    notExecuted:")
            lines += [f"      - {{id: {k!r}, reason: {v!r}}}" for k, v in g["skipped"].items()]
    path = Path(out) / "log.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path
