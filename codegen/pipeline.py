"""The code generator's driver: CellML file(s) -> compiled kernel module.

Stages, each a function from one representation to the next, each timed:

1. ``frontend.analyse_model``: read and check the file, resolve imports,
   validate and analyse with libcellml (:mod:`.frontend`).
2. ``lift.lift_model``: analysed equations -> sympy IR with roles
   (state, parameter, input, output) (:mod:`.lift`).
3. ``passes.run_passes``: fold constants, fix removable singularities, find
   time breakpoints, build the chain-rule Jacobian and its sparsity, one joint
   CSE, C rewrites (:mod:`.passes`).
4. printers: C kernels + header and the Cython wrapper (:mod:`.printers`).
5. ``build``: compile and cache by content hash (:mod:`.build`).
"""
from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import build
from .errors import CellMLError
from .pass_order import DEFAULT_PASSES

# The heavy stages (libcellml, sympy) are imported inside generate(), so a
# cache hit in compile_model imports neither.

log = logging.getLogger("myoforge.codegen")


@dataclass
class GeneratedSources:
    """The printed kernel sources of one model, with the IR they came from."""

    module_name: str
    prefix: str
    kernel_c: str
    kernel_h: str
    wrapper_pyx: str
    ir: object
    timings: dict = field(default_factory=dict)
    warnings: tuple = ()  # the front end's (repairs, libcellml's, values set from a parameter file), as text

    def write(self, folder) -> tuple[str, str]:
        """Write ``<module>_kernel.c/.h`` and ``<module>.pyx`` into ``folder``; return the .c and .pyx names."""
        kernel_c = self.write_kernels(folder)
        _write(Path(folder) / f"{self.module_name}.pyx", self.wrapper_pyx)
        return kernel_c, f"{self.module_name}.pyx"

    def write_kernels(self, folder) -> str:
        """Write ``<module>_kernel.c/.h`` into ``folder``; return the .c name."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        _write(folder / f"{self.module_name}_kernel.h", self.kernel_h)
        _write(folder / f"{self.module_name}_kernel.c", self.kernel_c)
        return f"{self.module_name}_kernel.c"


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def module_name_for(name: str) -> str:
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name.encode("ascii", "replace").decode())
    ident = re.sub(r"_+", "_", ident).strip("_") or "model"
    if ident[0].isdigit():
        ident = "m_" + ident
    return ident[:48]


def _as_list(x):
    if x is None:
        return []
    if isinstance(x, str):
        return [x]  # parameters="all" -> ["all"]: every constant (lift.ALL_PARAMETERS)
    return list(x)


def load_parameter_file(parameter_file) -> dict:
    """Values by ``component/variable`` from a TOML parameter file.

    Either top-level entries or a ``[values]`` table::

        [values]
        "membrane/V" = -60.0     # initial value of a state that has none

    Raises :class:`CellMLError` naming the file and the bad entry.
    """
    if parameter_file is None:
        return {}
    path = Path(parameter_file)
    data = _parameter_toml(path)
    table = data.get("values", data) if isinstance(data.get("values"), dict) else data
    out = {}
    for key, value in table.items():
        if key in ("roles", "values") and isinstance(value, dict):
            continue  # the [roles] table (load_parameter_roles)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CellMLError(f"{path}: '{key}' must be a number, got {value!r}")
        if value != value or value in (float("inf"), float("-inf")):
            raise CellMLError(f"{path}: '{key}' must be a finite number, got {value!r}")
        out[str(key)] = float(value)
    return out


def _parameter_toml(path: Path) -> dict:
    from myoforge._toml import tomllib

    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise CellMLError(f"cannot read the parameter file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CellMLError(f"{path}: not valid TOML: {exc}") from None


def load_parameter_roles(parameter_file) -> dict:
    """The ``[roles]`` table of a TOML parameter file (``voltage = "membrane/V"``, see :mod:`.roles`)."""
    if parameter_file is None:
        return {}
    data = _parameter_toml(Path(parameter_file))
    roles = data.get("roles", {})
    if not isinstance(roles, dict):
        raise CellMLError(f"{parameter_file}: [roles] must be a table of role = \"component/variable\"")
    return roles


def role_sources(roles=None, parameter_file=None) -> list:
    """[(source, {role: name})] in precedence order: the caller's, then the parameter file's [roles]."""
    from .roles import normalise_sources

    out = normalise_sources(roles)
    file_roles = load_parameter_roles(parameter_file)
    if file_roles:
        out += normalise_sources([(f"{parameter_file} [roles]", file_roles)])
    return out


def repairs_of(path, strict: bool = False, parameter_file=None) -> list:
    """The lenient repairs that would be applied to ``path``, as Issues."""
    from .frontend import read_model_text

    load_parameter_file(parameter_file)  # its own errors first
    return read_model_text(path, strict)[1]


def values_for(path, strict: bool = False, parameter_file=None, missing_values: str = "refuse"):
    """(values by component/variable, where they come from): the parameter file's, and with
    ``missing_values="zero"`` a 0 for every value the model lacks (the file's values win)."""
    from .frontend import MISSING_VALUES, zero_missing_values

    if missing_values not in MISSING_VALUES:
        raise ValueError(f"missing_values must be one of {MISSING_VALUES}, got {missing_values!r}")
    values = load_parameter_file(parameter_file)
    source = str(parameter_file or "")
    if missing_values == "zero":
        zeros = zero_missing_values(path, strict, values, source)
        if zeros:
            values = {**zeros, **values}
            source = f"{source} and --missing-values zero" if source else "--missing-values zero"
    return values, source


def lift_file(path, inputs=(), parameters=(), outputs=(), strict: bool = False, values=None, values_source: str = "",
              roles=None):
    """Stages 1 and 2 for a file: :func:`.frontend.front_end`, then :func:`.lift.lift_model` (the IR)."""
    from .frontend import front_end
    from .lift import lift_model

    inputs = _as_list(inputs)
    return lift_model(front_end(path, inputs, strict, values, values_source), inputs, _as_list(parameters),
                      _as_list(outputs), roles=roles)


def generate(path, inputs=(), parameters=(), outputs=(), module_name: str | None = None,
             passes=DEFAULT_PASSES, strict: bool = False, parameter_file=None,
             missing_values: str = "refuse", roles=None, require_roles=()) -> GeneratedSources:
    """Run stages 1-4 on ``path`` and return the printed sources.

    ``strict`` turns the lenient repairs off (:mod:`.repair`); ``parameter_file``
    (TOML) supplies values for variables the model leaves without one;
    ``parameters="all"`` keeps every literal constant a run-time parameter (nothing
    folded: slower kernels, see ``benchmarks/all_parameters.py``);
    ``missing_values="zero"`` sets every value still missing to 0, with a warning
    per variable (Myokit's behaviour; the default refuses such a model); ``roles``
    ({role: "component/variable"} or [(source, {...})]) name the variables the
    fibre and the muscle couple to (:mod:`.roles`), before the parameter file's
    ``[roles]`` table and the file's oxmeta annotations."""
    from .frontend import front_end
    from .lift import lift_model
    from .passes import run_passes
    from .printers import KernelSource, metadata_json

    # the chain: file -> front end (libcellml) -> lift (sympy IR) -> passes -> printers; each stage takes
    # the one before's output and reports its seconds
    timings: dict = {}
    t0 = time.perf_counter()
    values, source = values_for(path, strict, parameter_file, missing_values)
    if missing_values != "refuse":
        timings["missing values"] = time.perf_counter() - t0
    inputs = _as_list(inputs)
    analysed = front_end(path, inputs, strict, values, source)
    timings.update({f"front end: {k}": v for k, v in analysed.timings.items()})
    t0 = time.perf_counter()
    ir = lift_model(analysed, inputs, _as_list(parameters), _as_list(outputs),
                    roles=role_sources(roles, parameter_file))
    timings["lift"] = time.perf_counter() - t0
    check_required_roles(path, ir.roles, ir.role_candidates, require_roles)  # before the passes and the C
    ir = run_passes(ir, tuple(passes), timings)
    mod = module_name or module_name_for(Path(path).stem)
    prefix = "mf_" + mod
    t0 = time.perf_counter()
    banner = f"Generated by myoforge.codegen {build.GENERATOR_VERSION} from {Path(path).name} (model {ir.name}); do not edit."
    ks = KernelSource(ir, prefix)
    header = f"{mod}_kernel.h"
    src = GeneratedSources(
        module_name=mod,
        prefix=prefix,
        kernel_c=ks.source(banner, header, metadata_json(ir, f"myoforge.codegen {build.GENERATOR_VERSION}")),
        kernel_h=ks.header(banner),
        wrapper_pyx=wrapper_for(mod, Path(path).name),
        ir=ir,
        timings=timings,
    )
    timings["print"] = time.perf_counter() - t0
    for stage, seconds in timings.items():
        log.debug("%s: %.3f s", stage, seconds)
    return src


def check_required_roles(path, roles: dict, candidates: dict, required) -> None:
    """Raise :class:`MissingRoleError` for the first of ``required`` that ``roles`` lacks, with its candidates."""
    from .errors import MissingRoleError

    for role in required:
        if role in roles:
            continue
        found = candidates.get(role) or []
        shown = ", ".join(f"{c[0]} [{c[1]}]" for c in found[:12]) + (f" and {len(found) - 12} more" if len(found) > 12 else "")
        raise MissingRoleError(
            f"{path}: the model declares no '{role}' role, which the run needs; declare it with --role "
            f"{role}=component/variable (roles={{'{role}': ...}} in compile_model, a [roles] table in the parameter "
            f"file, or [murf] fast_roles/slow_roles in a muscle configuration)"
            + (f"; candidates (units that convert): {shown}" if shown else "; no variable has units that convert"))


def wrapper_for(module_name: str, file_name: str) -> str:
    """The Cython wrapper of kernel module ``module_name``: it needs nothing of the model but its name."""
    from .printers.cython import wrapper_source

    return wrapper_source("mf_" + module_name, f"{module_name}_kernel.h",
                          f"Generated by myoforge.codegen {build.GENERATOR_VERSION} from {file_name}; do not edit.")


def generate_in_child(run) -> GeneratedSources | None:
    """``run()`` (a :func:`generate`) in a forked child, which sends back the printed sources; None
    where it failed, crashed or cannot fork.

    The crash guard (:func:`.frontend.run_guarded`) runs libcellml's stages
    twice, in a child and then in the caller: half of a cold build's front
    end.  A build needs only the printed text, so the whole generation runs
    in the child instead (with no guard of its own) and the caller never
    touches libcellml.  If the child dies or raises, the caller runs
    ``run()`` itself, guarded, and gets the ordinary result or error message
    (so a failure costs the front end twice, as before)."""
    import pickle

    if os.environ.get("MYOFORGE_NO_CRASH_GUARD") == "1" or not hasattr(os, "fork"):
        return None
    prctl = build._prctl()
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: no return from here
        code = 1
        try:
            if prctl is not None:
                prctl(1, 9)  # PR_SET_PDEATHSIG: SIGKILL when the caller dies, never an orphan at work
            os.close(r)
            os.environ["MYOFORGE_NO_CRASH_GUARD"] = "1"
            src = run()
            data = pickle.dumps((src.module_name, src.prefix, src.kernel_c, src.kernel_h, src.wrapper_pyx,
                                 src.timings, tuple(getattr(src.ir, "warnings", ()))))
            with os.fdopen(w, "wb") as pipe:
                pipe.write(data)
            code = 0
        except BaseException:  # noqa: BLE001 - the caller reruns and reports it properly
            pass
        os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as pipe:
        data = pipe.read()
    _, status = os.waitpid(pid, 0)
    if not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and data):
        return None
    module_name, prefix, kernel_c, kernel_h, wrapper_pyx, timings, warnings = pickle.loads(data)
    return GeneratedSources(module_name, prefix, kernel_c, kernel_h, wrapper_pyx, ir=None, timings=timings,
                            warnings=warnings)


def options_of(inputs, parameters, outputs, passes, strict=False, parameter_file=None,
               missing_values: str = "refuse", roles=None) -> dict:
    out = {"inputs": _as_list(inputs), "parameters": _as_list(parameters),
           "outputs": _as_list(outputs), "passes": list(passes), "strict": bool(strict),
           "values": sorted(load_parameter_file(parameter_file).items())}
    sources = role_sources(roles, parameter_file)
    if sources:
        out["roles"] = [[src, sorted(table.items())] for src, table in sources]
    if missing_values != "refuse":
        out["missing_values"] = missing_values
    return out


def model_files(path) -> list[Path]:
    """The model file and every file it imports (for the cache key)."""
    from .xmlscan import scan_imports

    return [Path(path).resolve()] + scan_imports(Path(path))


def compile_model(path, inputs=(), parameters=(), outputs=(), passes=DEFAULT_PASSES, strict: bool = False,
                  parameter_file=None, missing_values: str = "refuse", roles=None, require_roles=()):
    """Generate, compile (through the cache) and import the kernels of a CellML model.

    Returns the imported extension module (see :mod:`.printers.cython` for its
    API).  A cache hit costs a hash of the files and an import.  ``require_roles``: roles the caller
    needs (e.g. ``("voltage", "stimulus")`` for a fibre); one that is not declared raises
    :class:`.errors.MissingRoleError` as soon as the model is lifted, before the passes and the C compile.
    """
    path = Path(path)
    if not path.exists():
        raise CellMLError(f"CellML file not found: {path}")
    files = model_files(path)
    stem = module_name_for(path.stem)
    # the name is part of the key: equal files under two names are two entries, not one rebuilt on every call
    key = build.cache_key(files, {**options_of(inputs, parameters, outputs, passes, strict, parameter_file,
                                               missing_values, roles), "module": stem})
    module_name = f"{stem}_{key[:12]}"

    def write_kernels(folder):
        def run():
            return generate(path, inputs, parameters, outputs, module_name, passes, strict, parameter_file,
                            missing_values, roles, require_roles)

        src = generate_in_child(run)
        if src is None:  # the child could not: here, with the crash guard, for the ordinary result or error
            src = run()
        name = src.write_kernels(folder)
        (Path(folder) / build.TIMINGS).write_text(json.dumps({"generate": src.timings}, indent=1) + "\n")
        replaced = [w for w in (src.warnings or getattr(src.ir, "warnings", ()))
                    if "(parameter-file)" in w and "replaced by" in w]
        (Path(folder) / REPLACED_VALUES).write_text(json.dumps(replaced) + "\n")
        return name

    # the wrapper is cythonized while the kernels are generated
    module = build.build_cached(key, module_name, write_kernels, lambda: wrapper_for(module_name, path.name))
    _warn_replaced_values(module)
    check_required_roles(path, getattr(module, "ROLES", {}), getattr(module, "ROLE_CANDIDATES", {}), require_roles)
    return module


REPLACED_VALUES = "replaced_values.json"  # in a cache entry: the model's own values a parameter file replaced


def _warn_replaced_values(module) -> None:
    """A parameter file's [values] fill what a model leaves out; one that replaces a value the model has is
    said on every load of the module (cache hits too), one warning per value."""
    import warnings

    path = Path(getattr(module, "__file__", "") or ".").parent / REPLACED_VALUES
    try:
        replaced = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    for text in replaced:
        warnings.warn(f"{text} (the file's own value is overridden: to change a value for one run, use --set "
                      "C/V=VALUE or parameters=)", stacklevel=3)


def describe(path, strict: bool = False, parameter_file=None, roles=None) -> dict:
    """What ``myoforge info`` prints: type, states, constants, candidate inputs, issues."""
    from .frontend import analyse_model
    from .lift import _lift_equations, role_pools

    analysed = analyse_model(path, [], strict, load_parameter_file(parameter_file), str(parameter_file or ""))
    voi, states, constants, assignments, _, meta = _lift_equations(analysed)
    t = voi.symbol
    state_syms = {s.symbol for s in states}
    time_only = []
    amap = dict(assignments)
    # a candidate input (to externalise, e.g. a stimulus): its definition, followed back, touches t but no state
    reach: dict = {}
    for sym, expr in assignments:
        fs = set(expr.free_symbols)
        for s in list(fs):
            fs |= reach.get(s, set())
        reach[sym] = fs
        if t in fs and not (fs & state_syms):
            time_only.append(meta[sym].qname)
    from .roles import candidates, resolve

    found, notes = resolve(analysed, role_sources(roles, parameter_file), analysed.text)
    pools = role_pools(states, (), (), constants, assignments, meta)  # the IR's own test (lift.role_pools)
    roles = {}
    for role in ("voltage", "stimulus", "capacitance", "crossbridge_a1", "crossbridge_a2"):
        if role in found:
            r = found[role]
            roles[role] = {"name": r.name, "units": r.units, "source": r.source}
        elif role in pools:
            roles[role] = {"candidates": candidates(analysed, role, pools[role])}
    return {
        "name": analysed.model.name(),
        "roles": roles,
        "role_notes": notes,
        "file": str(analysed.path),
        "cellml_version": analysed.cellml_version,
        "type": analysed.type,
        "voi": f"{voi.qname} [{voi.units}]",
        "states": [(s.qname, s.units, s.value) for s in states],
        "constants": [(meta[s].qname, meta[s].units, v) for s, v in constants.items()],
        "algebraic": [meta[s].qname for s in amap],
        "candidate_inputs": time_only,
        "issues": [str(i) for i in analysed.warnings],
    }
