"""The corpus census: myoforge against libCellML alone and Myokit on the Physiome corpus.

    python3 benchmarks/corpus.py [--archive ../shared/corpus/physiome_corpus.tar.xz | --corpus DIR]
                                 [--jobs 2] [--timeout 120] [--out runs/corpus] [--only myoforge,libcellml,myokit]
                                 [--limit N] [--report-only]

Unpacks the archive into a temporary folder (outside the tree) unless ``--corpus`` names an unpacked one,
then, on every ``*.cellml`` file, each in its own process with a timeout:

- **myoforge**: ``myoforge check`` (parse, repair, analyse, generate, compile, 1 time unit of simulation),
  and again with ``--missing-values zero`` on the files refused for missing values (the second column:
  what Myokit does by default);
- **libCellML** 0.7 alone: parse, resolve imports, validate, analyse, generate C, and compile the generated
  ``model.c`` with its own ``model.h`` (``gcc -c``);
- **Myokit** (``pip install myokit``; a benchmark tool, not a dependency): ``myokit.formats.cellml`` import,
  ``model.validate()`` and a 1-time-unit ``myokit.Simulation`` run.

Rows go to ``OUT/<tool>.jsonl`` as they finish (a rerun skips the files already there), and the script prints
one table: accepted by each, by the union of libCellML and Myokit, by myoforge but neither, by either but not
myoforge, and the reason category of each loss with 1-2 file names. ``--report-only`` prints the table from
the rows already written.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARCHIVE = HERE.parent.parent / "shared" / "corpus" / "physiome_corpus.tar.xz"
TOOLS = ("myoforge", "libcellml", "myokit")
CATEGORIES = ("missing values", "import unresolved", "parser error", "units", "invalid model", "analyser type",
              "compile error", "integration failure", "timeout", "crash")


# -- one file, one tool, in a child process ------------------------------------------------------------


def _libcellml(path: Path) -> dict:
    import libcellml

    def errors(logger):
        return [logger.issue(i).description() for i in range(logger.issueCount())
                if logger.issue(i).level() == libcellml.Issue.Level.ERROR]

    parser = libcellml.Parser(False)
    model = parser.parseModel(path.read_text(errors="replace"))
    if errors(parser) or model is None:
        return {"ok": False, "stage": "parse", "message": (errors(parser) or ["no model"])[0]}
    if model.hasUnresolvedImports():
        importer = libcellml.Importer(False)
        importer.resolveImports(model, str(path.parent) + os.sep)
        if errors(importer) or model.hasUnresolvedImports():
            return {"ok": False, "stage": "import", "message": (errors(importer) or ["unresolved imports"])[0]}
        model = importer.flattenModel(model)
    validator = libcellml.Validator()
    validator.validateModel(model)
    if errors(validator):
        return {"ok": False, "stage": "validate", "message": errors(validator)[0]}
    analyser = libcellml.Analyser()
    analyser.analyseModel(model)
    am = analyser.analyserModel()
    kind = am.typeAsString(am.type())
    if errors(analyser) or kind not in ("ode", "algebraic", "dae", "nla"):
        return {"ok": False, "stage": "analyse", "type": kind, "message": (errors(analyser) or [kind])[0]}
    gen = libcellml.Generator()
    profile = libcellml.GeneratorProfile(libcellml.GeneratorProfile.Profile.C)
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "model.h").write_text(gen.interfaceCode(am, profile))
        (Path(d) / "model.c").write_text(gen.implementationCode(am, profile))
        cc = subprocess.run(["gcc", "-c", "-O1", "-w", "model.c", "-o", "model.o"], cwd=d, capture_output=True,
                            text=True)
    if cc.returncode != 0:
        return {"ok": False, "stage": "compile", "type": kind, "message": (cc.stderr.strip().splitlines() or ["gcc"])[-1]}
    return {"ok": True, "stage": "done", "type": kind, "states": am.stateCount()}


def _myokit(path: Path) -> dict:
    import warnings

    import myokit
    import myokit.formats

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            importer = myokit.formats.importer("cellml")
            model = importer.model(str(path))
        except Exception as exc:  # noqa: BLE001 - the census records what each tool refuses
            return {"ok": False, "stage": "import", "message": f"{type(exc).__name__}: {exc}"[:500]}
        logged = " ".join(str(w.message) for w in caught)
    try:
        model.validate()
    except Exception as exc:  # noqa: BLE001
        return {"ok": False, "stage": "validate", "message": f"{type(exc).__name__}: {exc}"[:500]}
    # Myokit warns "... does not have a value" and goes on with 0 (the census' "--missing-values zero" column)
    zeroed = bool(re.search(r"(does not|doesn't) have a value|no (initial )?value|set to 0", logged, re.I))
    try:
        sim = myokit.Simulation(model)
        sim.run(1.0, log=myokit.LOG_STATE)
    except Exception as exc:  # noqa: BLE001
        return {"ok": False, "stage": "simulate", "message": f"{type(exc).__name__}: {exc}"[:500], "zeroed": zeroed}
    return {"ok": True, "stage": "done", "states": model.count_states(), "zeroed": zeroed}


# the span each reference trace covers, by the model's time unit (a documented default, not tuned per model)
TRACE_SPANS = {"millisecond": 1000.0, "ms": 1000.0, "second": 10.0, "s": 10.0, "sec": 10.0, "minute": 100.0,
               "min": 100.0, "hour": 10.0, "hr": 10.0, "day": 10.0}
TRACE_SPAN_OTHER = 1000.0


def _traces(path: Path) -> dict:
    """myoforge's trace against the independent reference (myoforge reference: libCellML's Python + SciPy
    Radau), over the default span of the model's time unit, on both backends."""
    from myoforge.runtime import Kernel
    from myoforge.codegen import compile_model
    from myoforge.verify import make_reference, verify

    k = Kernel(compile_model(path))
    unit = k.units.get(k.voi_name, "")
    span = TRACE_SPANS.get(unit.lower(), TRACE_SPAN_OTHER)
    row = {"unit": unit, "span": span, "states": k.n_states}
    try:
        ref = make_reference(path, span, points=201)
    except Exception as exc:  # noqa: BLE001 - the reference can fail too; recorded, not fatal
        return {**row, "ok": False, "stage": "reference", "message": f"{type(exc).__name__}: {exc}"[:400]}
    for backend in ("cvode", "lsoda"):
        try:
            c = verify(path, ref, backend=backend)
            row[backend] = float(c.relative.max())
            row[f"{backend}_worst"] = c.worst(1)[0][0]
        except Exception as exc:  # noqa: BLE001
            row[backend] = None
            row[f"{backend}_error"] = f"{type(exc).__name__}: {exc}"[:300]
    good = [b for b in ("cvode", "lsoda") if row.get(b) is not None and row[b] <= 1e-4]
    return {**row, "ok": bool(good), "stage": "done", "within_1e-4": good}


def worker(tool: str, path: str) -> None:
    t0 = time.perf_counter()
    try:
        row = {"libcellml": _libcellml, "myokit": _myokit, "traces": _traces}[tool](Path(path))
    except Exception as exc:  # noqa: BLE001
        row = {"ok": False, "stage": "crash", "message": f"{type(exc).__name__}: {exc}"[:500]}
    row.update(file=path, seconds=round(time.perf_counter() - t0, 3))
    print("\nROW " + json.dumps(row), flush=True)


def run_one(tool: str, path: Path, timeout: float) -> dict:
    cmd = [sys.executable, __file__, "--worker", tool, str(path)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"file": str(path), "ok": False, "stage": "timeout", "message": f"over {timeout:g} s"}
    rows = [ln[4:] for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
    if not rows:
        how = f"killed by signal {-p.returncode}" if p.returncode < 0 else f"exit status {p.returncode}"
        return {"file": str(path), "ok": False, "stage": "crash", "message": f"the process died ({how})"}
    return json.loads(rows[-1])


# -- the runs ----------------------------------------------------------------------------------------------


def read_rows(path: Path) -> dict:
    rows = {}
    if path.exists():
        for ln in path.read_text().splitlines():
            try:
                r = json.loads(ln)
            except ValueError:
                continue  # blank, or the last line of a run still being written
            rows[r["file"]] = r
    return rows


def run_tool(tool, files, corpus: Path, out: Path, jobs: int, timeout: float) -> dict:
    """libCellML or Myokit on every file, ``jobs`` at a time; rows appended to OUT/<tool>.jsonl as they end."""
    path = out / f"{tool}.jsonl"
    done = read_rows(path)
    have = {_relative(f, corpus) for f in done}  # rows of another unpacking of the same corpus count too
    todo = [f for f in files if _relative(str(f), corpus) not in have]
    t0, n = time.perf_counter(), 0
    print(f"{tool}: {len(done)} files done before, {len(todo)} to run", flush=True)
    with open(path, "a") as log, ThreadPoolExecutor(jobs) as pool:
        for row in pool.map(lambda f: run_one(tool, f, timeout), todo):
            log.write(json.dumps(row) + "\n")
            log.flush()
            done[row["file"]] = row
            n += 1
            if n % 25 == 0 or n == len(todo):
                el = time.perf_counter() - t0
                print(f"{tool}: {n}/{len(todo)}, {el:.0f} s, ETA {el / n * (len(todo) - n):.0f} s", flush=True)
    return done


def run_myoforge(files, corpus: Path, out: Path, jobs: int, timeout: float) -> tuple[dict, dict]:
    """``myoforge check`` on the corpus, then ``--missing-values zero`` on the files refused for missing values."""
    first, second = out / "myoforge.jsonl", out / "myoforge_zero.jsonl"
    base = [sys.executable, "-m", "myoforge", "check", "--jobs", str(jobs), "--timeout", str(timeout), "--quiet"]
    part = out / "myoforge.part.jsonl"
    if part.exists():  # an interrupted check: its finished rows count (check writes each as it ends)
        with open(first, "a") as f:
            f.write("".join(ln + "\n" for ln in part.read_text().splitlines() if ln.strip().endswith("}")))
        part.unlink()
    rows = read_rows(first)
    have = {_relative(f, corpus) for f in rows}
    todo = [str(f) for f in files if _relative(str(f), corpus) not in have]
    if todo:
        t0 = time.perf_counter()
        print(f"myoforge check: {len(todo)} files", flush=True)
        subprocess.run([*base, *todo, "--report", str(part)], check=False)
        with open(first, "a") as f:
            f.write(part.read_text())
        part.unlink()
        print(f"myoforge check: {time.perf_counter() - t0:.0f} s wall", flush=True)
        (out / "myoforge_wall.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")
        rows = read_rows(first)
    zero = read_rows(second)
    zeroed = {_relative(f, corpus) for f in zero}
    current = {_relative(str(f), corpus): str(f) for f in files}
    missing = [current[_relative(f, corpus)] for f, r in rows.items() if r["outcome"] == "missing_values"
               and _relative(f, corpus) in current and _relative(f, corpus) not in zeroed]
    if missing:
        part = out / "myoforge_zero.part.jsonl"
        subprocess.run([*base, "--missing-values", "zero", *missing, "--report", str(part)], check=False)
        with open(second, "a") as f:
            f.write(part.read_text())
        part.unlink()
        zero = read_rows(second)
    return rows, zero


# -- categories and the table ------------------------------------------------------------------------------


def _category(tool: str, r: dict) -> str | None:
    """None when accepted, else one of CATEGORIES."""
    if tool == "myoforge":
        o, m = r["outcome"], r.get("message", "")
        if o == "simulated":
            return None
        if o == "missing_values":
            return "missing values"
        if o == "timeout":
            return "timeout"
        if o == "crash":
            return "crash"
        if o == "compile_error":
            return "compile error"
        if o == "simulation_failed":
            return "integration failure"
        if o == "unsupported":
            return "analyser type"
        if re.search(r"unresolvable imports|imported file .* not found|imports could not be resolved", m):
            return "import unresolved"
        if re.search(r"could not parse|not well-formed|not a CellML|malformed|XML", m):
            return "parser error"
        if re.search(r"unit", m, re.I) and not re.search(r"constrained", m):
            return "units"
        if re.search(r"constrained|analysis failed|analyser", m, re.I):
            return "analyser type"
        return "invalid model"
    if r["ok"]:
        return None
    stage, m = r["stage"], r.get("message", "")
    if stage in ("timeout", "crash"):
        return stage
    if tool == "myokit" and stage == "import":  # Myokit 1.41's CellML importer reads no imports at all
        if re.search(r"Imports are not supported", m):
            return "import unresolved"
        return "units" if re.search(r"\bunits?\b", m, re.I) else "parser error"
    if stage == "import":
        return "import unresolved"
    if stage in ("parse", "import"):
        return "units" if re.search(r"\bunit", m, re.I) else "parser error"
    if stage == "validate":
        return "units" if re.search(r"\bunit", m, re.I) else "invalid model"
    if stage == "analyse":
        return "missing values" if re.search(r"not initialised|is not computed|uninitialised", m) else "analyser type"
    if stage == "compile":
        return "compile error"
    if stage == "simulate":
        return "integration failure" if tool == "myokit" and not re.search(r"compil", m, re.I) else "compile error"
    return "crash"


def table(files, results: dict, zero: dict) -> str:
    names = [str(f) for f in files]
    acc = {t: {f for f in names if f in results[t] and _category(t, results[t][f]) is None} for t in results}
    have = {t: {f for f in names if f in results[t]} for t in results}
    lines = [f"{len(names)} CellML files"]
    for t in results:
        lines.append(f"  accepted by {t:10s} {len(acc[t]):4d}  (of {len(have[t])} run)")
    if "myoforge" in acc and zero:
        z = {f for f, r in zero.items() if r["outcome"] == "simulated"}
        lines.append(f"  myoforge, --missing-values zero on the missing-values files: {len(acc['myoforge'] | z):4d} "
                     f"(+{len(z)})")
    if {"libcellml", "myokit"} <= set(acc):
        common = set.intersection(*have.values())
        if len(common) < len(names):
            lines.append(f"  (a partial census: the comparisons below are on the {len(common)} files every tool has run)")
        union = (acc["libcellml"] | acc["myokit"]) & common
        lines.append(f"  accepted by libCellML or Myokit (union)  {len(union):4d}")
        if "myoforge" in acc:
            mine = acc["myoforge"] & common
            lines.append(f"  accepted by myoforge                     {len(mine):4d}")
            lines.append(f"  by myoforge but neither                  {len(mine - union):4d}")
            lines.append(f"  by either but not myoforge               {len(union - mine):4d}")
            lost = collections.defaultdict(list)
            for f in sorted(union - mine):
                lost[_category("myoforge", results["myoforge"][f]) if f in results["myoforge"] else "not run"].append(f)
            if lost:
                lines.append("")
                lines.append("  lost by myoforge (accepted by libCellML or Myokit), by myoforge's reason:")
                for cat, fs in sorted(lost.items(), key=lambda kv: -len(kv[1])):
                    eg = ", ".join(Path(f).name for f in fs[:2])
                    zeroed = sum(1 for f in fs if zero.get(f, {}).get("outcome") == "simulated")
                    extra = f"; {zeroed} run with --missing-values zero" if zeroed else ""
                    lines.append(f"    {cat:22s} {len(fs):4d}  e.g. {eg}{extra}")
    built = [r for r in results.get("myoforge", {}).values() if r.get("outcome") in ("simulated", "simulation_failed")]
    if built:
        import numpy as np

        sec = np.array([r["seconds"] for r in built])
        lines.append("")
        lines.append(f"  myoforge, cold build + 1 time unit per model built ({len(built)}, under the census' load): "
                     f"median {np.median(sec):.1f} s, 95th percentile {np.percentile(sec, 95):.1f} s")
        for r in sorted(built, key=lambda r: -r["seconds"])[:5]:
            lines.append(f"    {r['seconds']:7.1f} s  {r.get('states', '?'):>4} states  {Path(r['file']).name}")
        small = [r for r in built if r.get("states", 0) < 100 and r["seconds"] > 15]
        lines.append(f"    under 100 states and over 15 s: {len(small)}"
                     + (f" ({', '.join(Path(r['file']).name for r in small[:5])})" if small else ""))
    for t in results:
        cats = collections.Counter(_category(t, results[t][f]) for f in have[t])
        cats.pop(None, None)
        lines.append("")
        lines.append(f"  {t}: refusals by category")
        for cat in CATEGORIES:
            if cats.get(cat):
                eg = [Path(f).name for f in sorted(have[t]) if _category(t, results[t][f]) == cat][:2]
                lines.append(f"    {cat:22s} {cats[cat]:4d}  e.g. {', '.join(eg)}")
    return "\n".join(lines)


def traces_table(rows: dict) -> str:
    if not rows:
        return ""
    done = [r for r in rows.values() if r.get("stage") == "done"]
    lines = ["", f"  traces against the independent reference: {len(rows)} models (a sample of myoforge's simulated)",
             f"    reference failed or timed out: {len(rows) - len(done)}"]
    for b in ("cvode", "lsoda"):
        lines.append(f"    within 1e-4 of range on {b}: {sum(1 for r in done if r.get(b) is not None and r[b] <= 1e-4)}"
                     f" of {len(done)}")
    either = sum(1 for r in done if r.get("within_1e-4"))
    lines.append(f"    within 1e-4 on at least one backend: {either} of {len(done)}")
    for r in sorted(done, key=lambda r: -min(x for x in (r.get("cvode"), r.get("lsoda"), 1e300) if x is not None)):
        if not r.get("within_1e-4"):
            lines.append(f"      {Path(r['file']).name}: cvode {r.get('cvode')}, lsoda {r.get('lsoda')} "
                         f"(worst {r.get('cvode_worst') or r.get('lsoda_worst')}; {r['span']:g} {r['unit']})")
    for r in rows.values():
        if r.get("stage") != "done":
            lines.append(f"      {Path(r['file']).name}: {r.get('stage')}: {r.get('message', '')[:150]}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", type=Path, default=ARCHIVE)
    ap.add_argument("--corpus", type=Path, default=None, help="an unpacked corpus (default: unpack the archive)")
    ap.add_argument("--out", type=Path, default=Path("runs/corpus"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--only", default=",".join(TOOLS),
                    help="tools to run, comma-separated ('traces' with --traces N: the reference comparison alone)")
    ap.add_argument("--limit", type=int, default=None, help="the first N files only (a quick look)")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--reverse", action="store_true",
                    help="take the files last to first (a second runner on the same --out meets the first halfway)")
    ap.add_argument("--traces", type=int, default=0, metavar="N",
                    help="also compare N of myoforge's simulated models (a fixed-seed sample; -1: all) with the "
                         "independent reference over a default span per time unit")
    ap.add_argument("--worker", nargs=2, metavar=("TOOL", "FILE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(*args.worker)
        return 0
    tmp = None
    corpus = args.corpus
    if corpus is None:
        tmp = tempfile.TemporaryDirectory(prefix="physiome_corpus_")
        print(f"unpacking {args.archive} into {tmp.name}", flush=True)
        with tarfile.open(args.archive) as tar:
            tar.extractall(tmp.name, filter="data")
        corpus = Path(tmp.name)
    files = sorted(corpus.rglob("*.cellml"))[:args.limit]
    if args.reverse:
        files = files[::-1]
    args.out.mkdir(parents=True, exist_ok=True)
    results, zero, walls = {}, {}, {}
    for tool in [t for t in TOOLS if t in args.only.split(",")]:
        t0 = time.perf_counter()
        if tool == "myoforge":
            results[tool] = {**read_rows(args.out / "myoforge.jsonl"), **read_rows(args.out / "myoforge.part.jsonl")} \
                if args.report_only else None
            if not args.report_only:
                results[tool], zero = run_myoforge(files, corpus, args.out, args.jobs, args.timeout)
            else:
                zero = read_rows(args.out / "myoforge_zero.jsonl")
        else:
            results[tool] = read_rows(args.out / f"{tool}.jsonl") if args.report_only else \
                run_tool(tool, files, corpus, args.out, args.jobs, args.timeout)
        walls[tool] = time.perf_counter() - t0
    if args.traces:  # myoforge's rows from this run, or from the file (--only traces: the traces alone)
        mine = results.get("myoforge") or {**read_rows(args.out / "myoforge.jsonl"),
                                           **read_rows(args.out / "myoforge.part.jsonl")}
        ok = sorted(f for f, r in mine.items() if r["outcome"] == "simulated")
        current = {_relative(str(f), corpus): f for f in files}
        pool = [current[_relative(f, corpus)] for f in ok if _relative(f, corpus) in current]
        import random

        sample = pool if args.traces < 0 else sorted(random.Random(1).sample(pool, min(args.traces, len(pool))))
        if not args.report_only:
            run_tool("traces", sample, corpus, args.out, args.jobs, 4 * args.timeout)
        results_traces = read_rows(args.out / "traces.jsonl")
    else:
        results_traces = read_rows(args.out / "traces.jsonl")
    # rows keyed by the file's path relative to the corpus, so that a report reads another unpacking's rows
    rel = {t: {_relative(f, corpus): r for f, r in rows.items()} for t, rows in results.items()}
    zero = {_relative(f, corpus): r for f, r in zero.items()}
    keys = [str(f.relative_to(corpus)) for f in files]
    text = table(keys, rel, zero) + traces_table(results_traces)
    if not args.report_only:
        text += "\n\n  wall time on this machine (s): " + ", ".join(f"{t} {w:.0f}" for t, w in walls.items())
    print(text)
    (args.out / "table.txt").write_text(text + "\n")
    return 0


def _relative(f: str, corpus: Path) -> str:
    try:
        return str(Path(f).relative_to(corpus))
    except ValueError:  # rows of another unpacking: from the model's folder on
        parts = Path(f).parts
        i = next((i for i, p in enumerate(parts) if p.startswith("physiology-cellml-")), 0)
        return str(Path(*parts[i:]))


if __name__ == "__main__":
    sys.exit(main())
