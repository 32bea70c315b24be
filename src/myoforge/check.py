"""``myoforge check DIR...``: the whole pipeline on every CellML file of a corpus.

Each file runs in its own process (so a crash or a hang in any library is
contained and reported, never fatal to the run) through parse, repair,
analyse, generate, compile and a short simulation, with a per-model
timeout.  The report is one JSON object per file (JSON lines) and a summary
table: counts per outcome and the most common error messages.

Outcomes, in pipeline order:

``missing_values``
    under-constrained only because values are missing (states without an
    initial value, constants without a value): the row's ``missing`` lists
    them; a parameter file or ``--missing-values zero`` makes it run.
``rejected``
    the model is not usable as it stands (not XML, invalid CellML, under- or
    over-constrained otherwise, missing imports); the message names file,
    component and variable.
``unsupported``
    valid, but of a kind the generator does not handle.
``compile_error``
    generated code failed to compile: always a myoforge bug.
``simulation_failed``
    kernels built, but the short simulation failed (the message says when
    and in which equation).
``simulated``
    everything worked.
``timeout`` / ``crash``
    the model took longer than the timeout / the process died or raised an
    exception that is not one of the project's own: ``crash`` is a bug.
"""
from __future__ import annotations

import collections
import json
import multiprocessing as mp
import os
import re
import time
import traceback
from pathlib import Path

OUTCOMES = ("simulated", "simulation_failed", "missing_values", "rejected", "unsupported", "compile_error", "timeout",
            "crash")


def find_models(paths) -> list[Path]:
    """Every ``*.cellml`` file under the given folders (or the files themselves), sorted."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(q for q in p.rglob("*.cellml") if q.is_file()))
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"no such file or folder: {p}")
    return out


def check_one(path, duration: float = 1.0, strict: bool = False, parameter_file=None,
              missing_values: str = "refuse") -> dict:
    """Run the pipeline on one file in this process; returns the report row."""
    from myoforge.codegen import compile_model
    from myoforge.codegen.errors import CellMLError, CompileError, UnsupportedModelError
    from myoforge.runtime import Kernel, simulate
    from myoforge.runtime.errors import IntegrationError

    row = {"file": str(path), "outcome": None, "stage": None, "message": "", "warnings": []}
    t0 = time.perf_counter()
    stage = "generate"
    try:
        from myoforge.codegen.pipeline import repairs_of

        row["warnings"] = [str(w) for w in repairs_of(path, strict=strict, parameter_file=parameter_file)]
        module = compile_model(path, strict=strict, parameter_file=parameter_file, missing_values=missing_values)
        stage = "simulate"
        kernel = Kernel(module)
        row["states"] = kernel.n_states
        row["type"] = getattr(module, "MODEL_TYPE", "")
        r = simulate(kernel, duration, dt_out=duration / 100.0, rtol=1e-6, atol=1e-8)
        row["outcome"] = "simulated"
        row["solver"] = {k: r.stats[k] for k in ("backend", "steps", "rhs_evaluations")}
    except UnsupportedModelError as exc:
        row["outcome"], row["message"] = "unsupported", str(exc)
    except CompileError as exc:
        row["outcome"], row["message"] = "compile_error", str(exc)[:4000]
    except CellMLError as exc:
        from myoforge.codegen.frontend import missing_value_names

        missing = missing_value_names(exc) if "analysis failed (underconstrained)" in exc.summary else []
        if missing:  # its own category: --missing-values zero or a parameter file makes it run
            row["outcome"], row["message"], row["missing"] = "missing_values", str(exc), missing
        else:
            row["outcome"], row["message"] = "rejected", str(exc)
    except IntegrationError as exc:
        row["outcome"], row["message"] = "simulation_failed", str(exc)
    except Exception:  # noqa: BLE001 - the point of check is to report what is not our own error
        row["outcome"], row["message"] = "crash", traceback.format_exc(limit=6)
    row["stage"] = stage
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def _die_with(parent: int) -> None:
    """End this worker when ``check`` dies, even by kill -9 (Linux: PR_SET_PDEATHSIG); its compilers
    then go with it (codegen/build.py's guard), rather than running on for a model nobody waits for."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, 9)
    except Exception:  # noqa: BLE001 - not Linux/glibc: the parent's own cleanup still applies
        return
    if os.getppid() != parent:  # check died before the death signal was armed
        os._exit(1)


def _worker(path, duration, strict, parameter_file, conn, parent=None, missing_values="refuse"):
    if parent is not None:
        _die_with(parent)
    try:
        row = check_one(path, duration, strict, parameter_file, missing_values)
    except BaseException:  # noqa: BLE001
        row = {"file": str(path), "outcome": "crash", "message": traceback.format_exc(limit=6)}
    conn.send(row)
    conn.close()


def run_check(paths, jobs: int | None = None, timeout: float = 300.0, duration: float = 1.0,
              strict: bool = False, parameter_file=None, report=None, progress=None,
              missing_values: str = "refuse") -> list[dict]:
    """Check every model under ``paths`` with ``jobs`` processes; write JSON lines to ``report``."""
    files = find_models(paths)
    jobs = max(1, jobs or os.cpu_count() or 1)
    ctx = mp.get_context("spawn")
    # the largest files first (the size is a fair guess at the build time): the longest build does not start
    # last and leave the other workers idle while it runs (devset: Heijman 2011, 568 kB, 75 s of 290 s)
    pending = collections.deque(sorted(files, key=lambda p: -p.stat().st_size))
    running = {}
    rows = []
    out = open(report, "w") if report else None
    try:
        while pending or running:
            while pending and len(running) < jobs:
                path = pending.popleft()
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_worker, args=(str(path), duration, strict, parameter_file, send,
                                                         os.getpid(), missing_values), daemon=True)
                proc.start()
                send.close()
                running[proc] = (path, recv, time.monotonic())
            done = []
            for proc, (path, recv, started) in running.items():
                row = None
                if recv.poll():
                    try:
                        row = recv.recv()
                    except EOFError:
                        row = None
                    proc.join(5)
                    if row is None:
                        row = _died(path, proc)
                elif not proc.is_alive():
                    row = _died(path, proc)
                elif time.monotonic() - started > timeout:
                    proc.kill()
                    proc.join()
                    row = {"file": str(path), "outcome": "timeout",
                           "message": f"{path}: no result after {timeout:g} s"}
                if row is not None:
                    done.append(proc)
                    rows.append(row)
                    if out:
                        out.write(json.dumps(row) + "\n")
                        out.flush()
                    if progress:
                        progress(row)
            for proc in done:
                running.pop(proc)[1].close()
            if not done:
                time.sleep(0.02)
    finally:
        for proc in running:
            proc.kill()
        if out:
            out.close()
    rows.sort(key=lambda r: r["file"])
    return rows


def _died(path, proc) -> dict:
    code = proc.exitcode
    what = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
    return {"file": str(path), "outcome": "crash", "message": f"{path}: the checking process died ({what})"}


def _headline(message: str) -> str:
    """The gist of an error message, without file names and numbers, for counting."""
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    if not lines:
        return ""
    detail = next((ln for ln in lines[1:] if ln.startswith("error:")), lines[0])
    detail = re.sub(r"\S*\.cellml(:\d+)?", "<file>", detail)
    detail = re.sub(r"'[^']*'", "'…'", detail)
    detail = re.sub(r"\b\d+(\.\d+)?(e[-+]?\d+)?\b", "N", detail)
    return detail[:160]


def summary(rows) -> str:
    """The summary table: counts per outcome, then the most common errors."""
    counts = collections.Counter(r["outcome"] for r in rows)
    lines = [f"{len(rows)} models"]
    for outcome in OUTCOMES:
        if counts.get(outcome):
            lines.append(f"  {outcome:18s} {counts[outcome]:5d}")
    repaired = sum(1 for r in rows if r.get("warnings"))
    lines.append(f"  ({repaired} needed repairs or had warnings)")
    errors = collections.Counter(_headline(r["message"]) for r in rows if r["outcome"] != "simulated")
    if errors:
        lines.append("most common errors:")
        for text, n in errors.most_common(10):
            lines.append(f"  {n:4d}  {text}")
    return "\n".join(lines)
