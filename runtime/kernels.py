"""Kernel modules: the bundled-model registry and a thin, name-aware view of a module.

A kernel module is any extension made by :mod:`myoforge.codegen` (bundled
ones live in :mod:`myoforge.models`).  This file never imports sympy or
libcellml.
"""
from __future__ import annotations

import importlib
import pkgutil
import warnings

import numpy as np

from .errors import ModelNotFoundError, ModelRoleError


def bundled_names() -> list[str]:
    import myoforge.models as models

    return sorted(m.name for m in pkgutil.iter_modules(models.__path__) if not m.name.startswith("_"))


def load_bundled(name: str):
    """Import ``myoforge.models.<name>``."""
    try:
        return importlib.import_module(f"myoforge.models.{name}")
    except ImportError:
        known = ", ".join(bundled_names()) or "none (were the extensions built?)"
        raise ModelNotFoundError(f"no bundled model '{name}'; bundled models: {known}") from None


_by_file: dict = {}


def load_module_file(path):
    """Import a compiled kernel module from its file (a cache entry's ``.so``), once per process."""
    import importlib.machinery
    import importlib.util
    from pathlib import Path

    path = Path(path).resolve()
    if path in _by_file:
        return _by_file[path]
    if not path.is_file():
        raise ModelNotFoundError(f"no compiled kernel module at {path}")
    name = path.name.split(".", 1)[0]
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    module = importlib.util.module_from_spec(spec)
    try:
        loader.exec_module(module)
    except ImportError as exc:
        raise ModelNotFoundError(f"{path}: not an importable kernel module ({exc})") from None
    _by_file[path] = module
    return module


def compile_in_child(cellml, roles=None, parameter_file=None, where: str = "", require_roles=()) -> str:
    """Compile a CellML file through the code generator's cache in a child process; returns the module file.

    The child calls :func:`myoforge.codegen.compile_model` (:func:`_compile_job`), so the runtime process
    itself never imports the code generator (nor sympy, nor libcellml), and a crash of a library in the
    child cannot take the run down. A refusal comes back as a :class:`ModelRoleError` (a required role is
    not declared: found before the C compile) or a :class:`ModelNotFoundError` with the generator's message."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    prefix = f"{where}{': ' if where else ''}"
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        try:
            kind, value = pool.submit(_compile_job, str(cellml), dict(roles or {}),
                                      None if parameter_file is None else str(parameter_file),
                                      tuple(require_roles)).result()
        except BrokenProcessPool:
            raise ModelNotFoundError(f"{prefix}compiling {cellml} failed: the compiling process died") from None
    if kind == "ok":
        return value
    import re

    missing = re.search(r"declares no '(\w+)' role", value)
    if kind == "missing_role" and missing:  # refused before the C compile: the runtime's role error
        raise ModelRoleError(f"{prefix}{cellml}", missing.group(1), notes=[value])
    raise ModelNotFoundError(f"{prefix}compiling {cellml} failed: {value}")


def _compile_job(cellml: str, roles: dict, parameter_file, require_roles) -> tuple[str, str]:
    """In the child: the code generator's API. ``("ok", module file)`` or ``(kind, message)`` (plain strings,
    so that nothing the generator raises has to be unpickled by the runtime)."""
    from myoforge.codegen import compile_model
    from myoforge.codegen.errors import CodegenError, MissingRoleError

    # the roles as the command line's --role gives them (one source), so the cache entry is the same one
    sources = [("--role", roles)] if roles else []
    try:
        module = compile_model(cellml, parameter_file=parameter_file, roles=sources, require_roles=require_roles)
    except MissingRoleError as exc:
        return "missing_role", str(exc)
    except (CodegenError, OSError, ValueError) as exc:
        return "error", str(exc)
    return "ok", module.__file__


# variable names read as a membrane potential, best first (display only: Kernel.membrane_potential_choice)
_MEMBRANE_NAMES = ("v", "vm", "v_m", "membrane_potential", "e_m", "em", "vs", "v_s", "v_sarc", "vsl", "v_sl")


class Kernel:
    """A kernel module plus name lookups, default arrays and index maps."""

    def __init__(self, module):
        if isinstance(module, str):
            module = load_module_file(module) if module.endswith((".so", ".pyd")) else load_bundled(module)
        self.module = module
        self.n_states = module.N_STATES
        self.state_names = tuple(module.STATE_NAMES)
        self.parameter_names = tuple(module.PARAMETER_NAMES)
        self.input_names = tuple(module.INPUT_NAMES)
        self.output_names = tuple(module.OUTPUT_NAMES)
        self.units = dict(zip(self.state_names, module.STATE_UNITS))
        self.units.update(zip(self.parameter_names, module.PARAMETER_UNITS))
        self.units.update(zip(self.input_names, module.INPUT_UNITS))
        self.units.update(zip(self.output_names, module.OUTPUT_UNITS))
        self.units[module.VOI_NAME] = module.VOI_UNITS
        self.voi_name = module.VOI_NAME
        self.time_breakpoints = tuple(module.TIME_BREAKPOINTS)
        for message in getattr(module, "UNRECOGNISED_TIME_SWITCHES", ()):
            warnings.warn(f"{module.MODEL_NAME}: {message}", stacklevel=2)
        self.input_has_default = tuple(module.INPUT_HAS_DEFAULT)
        self.roles = {k: dict(v) for k, v in getattr(module, "ROLES", {}).items()}
        self.role_candidates = {k: [tuple(c) for c in v] for k, v in getattr(module, "ROLE_CANDIDATES", {}).items()}
        self.role_notes = tuple(getattr(module, "ROLE_NOTES", ()))
        self.jac_indptr = np.asarray(module.JAC_INDPTR)
        self.jac_indices = np.asarray(module.JAC_INDICES)

    @property
    def name(self) -> str:
        return self.module.MODEL_NAME

    def _index(self, names, name, what):
        try:
            return names.index(name)
        except ValueError:
            close = [n for n in names if n.rsplit("/", 1)[-1] == name.rsplit("/", 1)[-1]]
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise KeyError(f"{self.name}: no {what} named '{name}'{hint}") from None

    def state_index(self, name: str) -> int:
        return self._index(self.state_names, name, "state")

    def parameter_index(self, name: str) -> int:
        try:
            return self._index(self.parameter_names, name, "parameter")
        except KeyError as exc:
            declared = ", ".join(self.parameter_names[:8]) + (" ..." if len(self.parameter_names) > 8 else "")
            raise KeyError(f"{exc.args[0]}: the kernel module was compiled with {len(self.parameter_names)} run-time "
                           f"parameter(s) ({declared or 'none'}). A constant becomes one at compile time: "
                           f"compile_model(..., parameters=['{name}']) or parameters='all' in Python, "
                           f"--parameter {name} or --all-parameters on the command line (myoforge compile, "
                           "simulate-cell)") from None

    def input_index(self, name: str) -> int:
        return self._index(self.input_names, name, "input")

    def role(self, role: str, needed_for: str = "") -> dict:
        """The generated module's entry for ``role`` (name, kind, units, runtime_units, factor, source).

        A role the module does not carry is a :class:`ModelRoleError` that lists the candidates (the
        variables whose units would convert) and how to declare it."""
        entry = self.roles.get(role)
        if entry is not None:
            return entry
        raise ModelRoleError(self.name, role, self.role_candidates.get(role), needed_for, self.role_notes)

    def membrane_potential(self) -> str | None:
        """The state to show first: the voltage role, else the only state in units of voltage, else the one
        of several whose name reads as a membrane potential (:meth:`membrane_potential_choice`), else None.

        For display only (plots, summaries); a simulation that couples to the voltage needs the role."""
        return self.membrane_potential_choice()[0]

    def membrane_potential_choice(self) -> tuple[str | None, str]:
        """(the state to show first, why it was chosen: '' for the declared role or the only candidate).

        Without a voltage role (declared, or from the file's oxmeta annotation), among the states in units
        of voltage the first whose variable is named as a membrane potential (V, Vm, V_m, membrane_potential,
        then vS / V_s for the sarcolemma of skeletal-muscle models) is preferred over the first in the file,
        e.g. Shorten's vS over the T-tubule's vT; the reason says how to choose another."""
        if "voltage" in self.roles:
            return self.roles["voltage"]["name"], ""
        states = [n for n, _ in self.role_candidates.get("voltage", []) if n in self.state_names]
        if not states:
            return None, ""
        if len(states) == 1:
            return states[0], ""

        def rank(name):
            var = name.rsplit("/", 1)[-1].lower()
            return _MEMBRANE_NAMES.index(var) if var in _MEMBRANE_NAMES else len(_MEMBRANE_NAMES)

        best = min(states, key=rank)
        how = "by its name" if rank(best) < len(_MEMBRANE_NAMES) else "the first in the file"
        others = ", ".join(n for n in states if n != best)
        return best, (f"{best} shown as the membrane potential ({how}; also in units of voltage: {others}); choose with "
                      "--role voltage=C/V or --plot-states")

    def initial_state(self, overrides: dict | None = None) -> np.ndarray:
        y = self.module.initial_state()
        for k, v in (overrides or {}).items():
            y[self.state_index(k)] = v
        return y

    def parameters(self, overrides: dict | None = None) -> np.ndarray:
        p = self.module.default_parameters()
        for k, v in (overrides or {}).items():
            p[self.parameter_index(k)] = v
        return p

    def breakpoints(self, t0: float, t1: float, parameters=None, owner: int = -1, limit: int = 1_000_000) -> list[float]:
        """The model's own switch times in ``(t0, t1)`` at ``parameters`` (default: the defaults).

        ``owner`` -1: the switches of the model's own equations (always in
        force); ``k``: those of input k's built-in equation (in force while
        the input follows it).  Finite breakpoints and every member of each
        periodic family (a stimulus written with ``floor``/``rem``).  More
        than ``limit`` of them is refused with the family named: it would cut
        the span into more segments than can be integrated."""
        p = self.module.default_parameters() if parameters is None else np.ascontiguousarray(parameters, float)
        finite, periodic = self.module.time_breakpoints(p)
        mine = np.asarray(self.module.TIME_BREAKPOINT_OWNERS, dtype=int) == owner
        out = [float(b) for b in finite[mine] if t0 < b < t1]
        mine = np.asarray(self.module.PERIODIC_BREAKPOINT_OWNERS, dtype=int) == owner
        for offset, period in periodic[mine]:
            if not (np.isfinite(offset) and np.isfinite(period)) or period <= 0:
                raise ValueError(f"{self.name}: a periodic switch in time has offset {offset:g} and period "
                                 f"{period:g}; the period must be positive and finite (check the parameters)")
            k0 = int(np.floor((t0 - offset) / period))
            k1 = int(np.ceil((t1 - offset) / period))
            if k1 - k0 > limit:
                raise ValueError(f"{self.name}: the model switches every {period:g} {self.units.get(self.voi_name, '')}"
                                 f", {k1 - k0} times in [{t0:g}, {t1:g}] (more than {limit}): shorten the span "
                                 "or change the period")
            ts = offset + period * np.arange(k0, k1 + 1)
            out.extend(float(x) for x in ts if t0 < x < t1)
        return sorted(set(out))

    def jacobian_sparse(self, values):
        """A scipy CSR matrix from Jacobian values."""
        from scipy.sparse import csr_matrix

        n = self.n_states
        return csr_matrix((values, self.jac_indices, self.jac_indptr), shape=(n, n))
