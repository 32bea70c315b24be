"""Reference traces made without myoforge's code generator, and checks of a model's kernels against them.

A model author who keeps CellML files in a repository wants CI to fail when a change alters a trace::

    myoforge reference model.cellml --duration 1000 --out ref.npz    # once, and after an intended change
    myoforge verify model.cellml --reference ref.npz                  # in CI: exit 0 within tolerance, 1 not

**The reference** (:func:`make_reference`) shares nothing with myoforge's generator: libCellML's own
``Generator`` prints the model as Python (its Python profile), and SciPy's ``solve_ivp`` (Radau by default,
rtol 1e-10, atol 1e-12) integrates that code.  What it takes from myoforge, and says so in the file:

- the file is parsed by libCellML as it is; only a file that libCellML cannot parse as it is goes through
  myoforge's lenient repairs first (``codegen/repair.py``: e-notation, ids, ...; none changes the mathematics);
- the integration is cut at the model's own switch times in time (a stimulus written with ``floor``/``rem`` or
  a piecewise in t), which myoforge's kernel lists (:meth:`Kernel.breakpoints`), and the time a segment's
  right-hand side is evaluated at is kept 1e-9 of the span inside the segment, so that the integrator
  neither steps over a pulse nor sees a switch at its own edge.

**The comparison** (:func:`verify`) regenerates the kernels, runs them at the reference's settings and output
times, and checks every state: ``|mine - reference| <= rtol * scale + atol`` at every output time, where a
state's ``scale`` is its range over the reference trace (or 1e-6 of its largest magnitude, for a state that
barely moves).  The error reported is ``max |mine - reference| / scale``.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "myoforge-reference-1"
REFERENCE_RTOL, REFERENCE_ATOL = 1e-10, 1e-12
"""The reference integrator's tolerances (SciPy Radau)."""
POINTS = 401
EDGE = 1e-9
"""A segment's right-hand side is evaluated this fraction of the span inside the segment at its ends."""


class VerifyError(ValueError):
    """The reference could not be made, read, or compared (the message names the file and the reason)."""


# -- libCellML's generated Python ------------------------------------------------------------------------


def _nla_solve(objective, u, n, data):
    """libCellML's generated code imports ``nla_solve`` from a module ``nlasolver`` the user supplies: here
    MINPACK's hybrid method (scipy.optimize.root) to 1e-14, from the generated guess (0 where it is NaN)."""
    from scipy.optimize import root

    x0 = [0.0 if math.isnan(v) else v for v in u]

    def residual(x):
        f = [0.0] * n
        objective(list(x), f, data)
        return f

    return list(root(residual, x0, method="hybr", tol=1e-14).x)


def _install_nlasolver() -> None:
    if "nlasolver" not in sys.modules:
        mod = types.ModuleType("nlasolver")
        mod.nla_solve = _nla_solve
        sys.modules["nlasolver"] = mod


def _libcellml_model(path: Path, repaired: bool = False):
    """A flattened libCellML model of ``path``, and how it was read ("as it is" or "after myoforge's repairs";
    ``repaired``: go through the repairs whether or not libCellML can parse the file as it is)."""
    import libcellml

    def parse(text):
        parser = libcellml.Parser(False)
        model = parser.parseModel(text)
        errors = [parser.issue(i).description() for i in range(parser.issueCount())
                  if parser.issue(i).level() == libcellml.Issue.Level.ERROR]
        return model, errors

    text = path.read_text(errors="replace")
    model, errors = (None, ["repairs asked for"]) if repaired else parse(text)
    how = "parsed by libCellML as it is"
    if errors or model is None:
        from myoforge.codegen.errors import CodegenError
        from myoforge.codegen.frontend import read_model_text

        try:
            repaired, _notes = read_model_text(path)
        except CodegenError as exc:
            raise VerifyError(f"{path}: libCellML cannot parse the file ({errors[0] if errors else 'no model'}) "
                                 f"and myoforge's repairs do not help: {exc}") from None
        model, errors2 = parse(repaired)
        if errors2 or model is None:
            raise VerifyError(f"{path}: libCellML cannot parse the file: {(errors2 or errors or ['no model'])[0]}")
        how = "parsed by libCellML after myoforge's lenient repairs"
    if model.hasUnresolvedImports():
        importer = libcellml.Importer(False)
        importer.resolveImports(model, str(path.resolve().parent) + os.sep)
        problems = [importer.issue(i).description() for i in range(importer.issueCount())
                    if importer.issue(i).level() == libcellml.Issue.Level.ERROR]
        if problems or model.hasUnresolvedImports():
            raise VerifyError(f"{path}: libCellML could not resolve its imports: "
                                 f"{problems[0] if problems else 'unresolved'}")
        model = importer.flattenModel(model)
    return model, how


class LibcellmlPython:
    """A model as libCellML's generated Python: ``rates(t, y)``, ``y0``, ``state_names`` and the constants.

    ``model``: a CellML file, or a ``libcellml.Model`` already parsed (and flattened)."""

    def __init__(self, model, name: str = ""):
        import libcellml

        def analyse(m):
            analyser = libcellml.Analyser()
            analyser.analyseModel(m)
            errs = [analyser.issue(i).description() for i in range(analyser.issueCount())
                    if analyser.issue(i).level() == libcellml.Issue.Level.ERROR]
            return analyser.analyserModel(), errs

        if isinstance(model, (str, os.PathLike)):
            path = Path(model)
            self.name = name or path.name
            model, self.how_read = _libcellml_model(path)
            am, errors = analyse(model)
            if (errors or not am.isValid()) and self.how_read.endswith("as it is"):
                # a defect the analyser refuses and myoforge's repairs fix (e.g. an initial value on the time
                # variable): the repaired text, said so in the reference's how-string
                try:
                    model2, how2 = _libcellml_model(path, repaired=True)
                    am2, errors2 = analyse(model2)
                except VerifyError:
                    am2, errors2 = am, errors
                if not errors2 and am2.isValid():
                    model, self.how_read, am, errors = model2, how2, am2, errors2
        else:
            self.name, self.how_read = name or model.name(), "given as a libCellML model"
            am, errors = analyse(model)
        if errors or not am.isValid():
            raise VerifyError(f"{self.name}: libCellML's analyser refuses the model: "
                                 f"{errors[0] if errors else am.typeAsString(am.type())}")
        self.analyser_model = am
        profile = libcellml.GeneratorProfile(libcellml.GeneratorProfile.Profile.PYTHON)
        self.code = libcellml.Generator().implementationCode(am, profile)
        _install_nlasolver()
        ns: dict = {"__name__": "libcellml_generated"}
        exec(compile(self.code, f"<libcellml:{self.name}>", "exec"), ns)
        self.ns = ns
        self.n = am.stateCount()

        def qualified(v):
            return f"{v.parent().name()}/{v.name()}"

        self.state_names = [qualified(am.state(i).variable()) for i in range(self.n)]
        self.constant_names = [qualified(am.constant(i).variable()) for i in range(am.constantCount())]
        self.states = ns["create_states_array"]()
        self.rates_arr = ns["create_states_array"]()
        self.constants = ns["create_constants_array"]()
        self.computed = ns["create_computed_constants_array"]()
        self.algebraic = ns["create_algebraic_variables_array"]()
        ns["initialise_arrays"](self.states, self.rates_arr, self.constants, self.computed, self.algebraic)
        ns["compute_computed_constants"](*self._args(0.0))
        self.y0 = np.array(self.states, dtype=float)
        self.clip = None  # (a, b): evaluate the right-hand side at t clipped into [a, b]

    def _args(self, t):
        return (t, self.states, self.rates_arr, self.constants, self.computed, self.algebraic)

    def set_values(self, values: dict) -> None:
        """Constants by ``component/variable`` (the computed constants follow) and initial states."""
        for name, value in values.items():
            if name in self.constant_names:
                self.constants[self.constant_names.index(name)] = float(value)
            elif name in self.state_names:
                self.y0[self.state_names.index(name)] = float(value)
            else:
                raise VerifyError(f"{self.name}: --set {name}: not a constant or a state of the model "
                                     f"(as libCellML's analyser sees it)")
        self.ns["compute_computed_constants"](*self._args(0.0))

    def rates(self, t, y):
        if self.clip is not None:
            t = min(max(t, self.clip[0]), self.clip[1])
        self.states[:] = list(y)
        self.ns["compute_rates"](*self._args(t))
        return np.array(self.rates_arr, dtype=float)

    def variables(self, t, y):
        self.states[:] = list(y)
        self.ns["compute_rates"](*self._args(t))
        self.ns["compute_variables"](*self._args(t))
        return np.array(self.algebraic, dtype=float)

    def reads_rates_before_setting_them(self) -> bool:
        """Whether the generated ``compute_rates`` reads a rate it has not yet set (libCellML 0.7 does in some
        models): the result then depends on the previous call's rates, and the reference would be wrong."""
        out = []
        for fill in (0.0, 1.0):
            self.rates_arr[:] = [fill] * self.n
            self.states[:] = list(self.y0)
            self.ns["compute_rates"](*self._args(0.0))
            out.append(np.array(self.rates_arr, dtype=float))
        return not np.array_equal(out[0], out[1], equal_nan=True)


# -- the reference trace ----------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _kernel(model: Path, names):
    """myoforge's kernel of ``model``, with the ``--set`` constants as run-time parameters."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel

    return Kernel(compile_model(model, parameters=sorted(names)))


@dataclass
class Reference:
    """A reference trace: ``states[i, j]`` of ``state_names[j]`` at ``t[i]``, and how it was made."""

    t: np.ndarray
    states: np.ndarray
    state_names: list
    settings: dict = field(default_factory=dict)
    how: str = ""

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def save(self, path) -> Path:
        """Write the ``.npz`` atomically (a reader never sees half a file); the same reference gives the same bytes."""
        from myoforge.runtime.io import atomic_write

        path = Path(path)
        buf = io.BytesIO()
        np.savez_compressed(buf, t=self.t, states=self.states, state_names=np.array(self.state_names),
                            settings=np.array(json.dumps(self.settings, sort_keys=True)), how=np.array(self.how),
                            format=np.array(FORMAT))
        data = _fixed_zip_dates(buf.getvalue())
        atomic_write(path, lambda f: f.write(data))
        return path

    @classmethod
    def load(cls, path) -> "Reference":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                t, states, names = z["t"], z["states"], [str(s) for s in z["state_names"]]
                settings = json.loads(str(z["settings"])) if "settings" in z.files else {}
                how = str(z["how"]) if "how" in z.files else ""
        except FileNotFoundError:
            raise VerifyError(f"reference {path}: no such file") from None
        except (OSError, ValueError, KeyError) as exc:
            raise VerifyError(f"reference {path}: not a reference trace ({exc})") from None
        if states.shape != (len(t), len(names)):
            raise VerifyError(f"reference {path}: states are {states.shape}, expected ({len(t)}, {len(names)})")
        return cls(t, states, names, settings, how)


def _fixed_zip_dates(data: bytes) -> bytes:
    """The ``.npz`` with every member dated 1980-01-01, so that the same arrays give the same file."""
    import zipfile

    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            fixed = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
            fixed.compress_type = zipfile.ZIP_DEFLATED
            dst.writestr(fixed, src.read(info))
    return out.getvalue()


def make_reference(model, duration: float, points: int = POINTS, values: dict | None = None,
                   method: str = "Radau", rtol: float = REFERENCE_RTOL, atol: float = REFERENCE_ATOL,
                   fallback: bool = True) -> Reference:
    """The reference trace of ``model`` over ``[0, duration]`` (its own time units) at ``points`` equally spaced
    times, with ``values`` ({"component/variable": value}: constants, or initial states) changed.

    ``fallback``: a segment on which ``method`` fails is integrated with SciPy's other stiff methods (LSODA,
    then BDF) at the same tolerances; the settings and the how-string name every segment that needed it."""
    import libcellml
    import scipy
    from scipy.integrate import solve_ivp

    model = Path(model)
    if not model.is_file():
        raise VerifyError(f"{model}: no such CellML file")
    if not (duration > 0 and math.isfinite(duration)):
        raise VerifyError(f"--duration must be positive and finite, got {duration}")
    if int(points) != points or points < 2:
        raise VerifyError(f"--points must be an integer >= 2, got {points}")
    if method not in ("Radau", "BDF", "LSODA"):
        raise VerifyError(f"method {method!r}: one of Radau, BDF, LSODA (SciPy's stiff integrators)")
    values = dict(values or {})
    m = LibcellmlPython(model)
    m.set_values(values)
    if m.reads_rates_before_setting_them():
        raise VerifyError(f"{model}: libCellML's generated Python reads a rate before it sets it (the result "
                             "depends on the previous call), so it cannot be the reference for this model")
    constants = {n: float(v) for n, v in values.items() if n in m.constant_names}
    initial = {n: float(v) for n, v in values.items() if n not in constants}
    kernel = _kernel(model, constants)
    p = kernel.parameters(constants)
    edges = [0.0, *kernel.breakpoints(0.0, float(duration), p), float(duration)]
    t = np.linspace(0.0, float(duration), int(points))
    states = np.empty((len(t), m.n))
    y = m.y0.copy()
    states[0] = y
    eps = EDGE * max(float(duration), 1.0)
    fallbacks = []
    for a, b in zip(edges[:-1], edges[1:]):
        inside = t[(t > a) & (t <= b)]
        ask = inside if len(inside) and inside[-1] == b else np.append(inside, b)
        m.clip = (a + min(eps, (b - a) / 4), b - min(eps, (b - a) / 4))
        tried = []
        for how_ in [method] + ([x for x in ("LSODA", "BDF") if x != method] if fallback else []):
            try:
                sol = solve_ivp(m.rates, (a, b), y, method=how_, rtol=rtol, atol=atol, t_eval=ask)
            except (ValueError, ArithmeticError) as exc:  # the generated Python's math: sqrt/log of a negative
                tried.append(f"{how_}: {type(exc).__name__}: {exc}")
                continue
            if sol.status == 0 and np.all(np.isfinite(sol.y)):
                break
            tried.append(f"{how_}: {sol.message}")
        else:
            raise VerifyError(f"{model}: SciPy failed on libCellML's generated code in [{a:g}, {b:g}] "
                              f"({'; '.join(tried)})")
        if tried:
            fallbacks.append([float(a), float(b), how_])
        if len(inside):
            i0 = int(np.searchsorted(t, inside[0]))
            states[i0:i0 + len(inside)] = sol.y[:, :len(inside)].T
        y = sol.y[:, -1].copy()
    m.clip = None
    settings = {"format": FORMAT, "model": model.name, "sha256": _sha256(model), "duration": float(duration),
                "points": int(points), "constants": constants, "initial": initial, "method": method, "rtol": rtol, "atol": atol,
                "breakpoints": len(edges) - 2, "libcellml": libcellml.versionString(), "scipy": scipy.__version__}
    if fallbacks:
        settings["fallbacks"] = fallbacks
    how = (f"libCellML {libcellml.versionString()} generated Python ({m.how_read}), SciPy {scipy.__version__} "
           f"{method} rtol {rtol:g} atol {atol:g}, t in [0, {float(duration):g}] at {int(points)} points, cut at "
           f"{len(edges) - 2} switch time(s) of the model"
           + (f"; {method} failed on {len(fallbacks)} segment(s), integrated with "
              f"{', '.join(sorted({f[2] for f in fallbacks}))} instead" if fallbacks else ""))
    return Reference(t, states, m.state_names, settings, how)



# -- the comparison ---------------------------------------------------------------------------------------


@dataclass
class Comparison:
    """How a model's kernels compare with a reference, state by state."""

    model: str
    reference: str
    state_names: list
    max_error: np.ndarray          # max |mine - reference| over the output times
    scale: np.ndarray              # each state's range (or 1e-6 of its magnitude)
    rtol: float
    atol: float
    backend: str
    time_units: str = ""
    t: np.ndarray = field(repr=False, default=None)
    mine: np.ndarray = field(repr=False, default=None)
    expected: np.ndarray = field(repr=False, default=None)

    @property
    def relative(self) -> np.ndarray:
        """max |mine - reference| / scale per state."""
        return self.max_error / self.scale

    @property
    def failed(self) -> list:
        """Names of the states outside ``rtol * scale + atol``."""
        bad = self.max_error > self.rtol * self.scale + self.atol
        return [self.state_names[i] for i in np.flatnonzero(bad)]

    @property
    def passed(self) -> bool:
        return not self.failed

    def worst(self, n: int = 5) -> list:
        """``(state, relative error, max |error|, scale, within)`` of the ``n`` worst states."""
        order = np.argsort(-self.relative, kind="stable")[:n]
        tol = self.rtol * self.scale + self.atol
        return [(self.state_names[i], float(self.relative[i]), float(self.max_error[i]), float(self.scale[i]),
                 bool(self.max_error[i] <= tol[i])) for i in order]

    def table(self, n: int = 5) -> str:
        rows = [f"{'state':40s} {'error/range':>12s} {'max |error|':>12s} {'range':>12s}"]
        for name, rel, err, scale, ok in self.worst(n):
            rows.append(f"{name:40s} {rel:12.3g} {err:12.3g} {scale:12.3g}{'' if ok else '  FAIL'}")
        return "\n".join(rows)

    def summary(self) -> str:
        worst = self.worst(1)[0]
        verdict = "ok" if self.passed else f"FAILED ({len(self.failed)} of {len(self.state_names)} states)"
        return (f"{self.model}: {verdict}: worst {worst[0]} at {worst[1]:.3g} of its range "
                f"(tolerance {self.rtol:g} of range + {self.atol:g}; {self.backend})")

    def plot(self, path) -> Path:
        """The worst state against the reference, and their difference."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        i = int(np.argmax(self.relative))
        fig, (ax, ad) = plt.subplots(2, 1, sharex=True, figsize=(7, 5), height_ratios=(2, 1))
        ax.plot(self.t, self.expected[:, i], "k-", lw=2.5, alpha=0.4, label="reference")
        ax.plot(self.t, self.mine[:, i], "C0-", lw=1, label=f"myoforge ({self.backend})")
        ax.set_ylabel(self.state_names[i])
        ax.legend(loc="best", frameon=False)
        ax.set_title(f"{self.model}: worst state, {self.relative[i]:.3g} of its range")
        ad.plot(self.t, self.mine[:, i] - self.expected[:, i], "C3-", lw=1)
        ad.set_ylabel("difference")
        ad.set_xlabel(f"time ({self.time_units or 'model units'})")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return Path(path)


def compare(t, names, mine, reference: Reference, rtol: float = 1e-4, atol: float = 1e-10, model: str = "",
            source: str = "", backend: str = "", time_units: str = "") -> Comparison:
    """Compare ``mine[i, j]`` (state ``names[j]`` at ``t[i]``, the reference's times) with ``reference``."""
    if len(t) != len(reference.t) or not np.allclose(t, reference.t, rtol=0, atol=1e-12 * max(1.0, reference.duration)):
        raise VerifyError(f"{model}: compared at other times than the reference's")
    missing = [n for n in reference.state_names if n not in names]
    extra = [n for n in names if n not in reference.state_names]
    if missing or extra:
        raise VerifyError(f"{model}: the model's states differ from the reference's "
                             f"({'missing ' + ', '.join(missing[:3]) if missing else ''}"
                             f"{'; new ' + ', '.join(extra[:3]) if extra else ''})")
    order = [list(names).index(n) for n in reference.state_names]
    mine = np.asarray(mine)[:, order]
    ref = reference.states
    span = np.ptp(ref, axis=0)
    scale = np.maximum(span, 1e-6 * np.max(np.abs(ref), axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    err = np.max(np.abs(mine - ref), axis=0)
    err = np.where(np.isnan(err), np.inf, err)
    return Comparison(model, source, list(reference.state_names), err, scale, rtol, atol, backend, time_units,
                      reference.t, mine, ref)


def verify(model, reference, rtol: float = 1e-4, atol: float = 1e-10, backend: str = "auto") -> Comparison:
    """Regenerate ``model``'s kernels, run them at ``reference``'s settings (a :class:`Reference` or its file)
    and compare every state (see the module's docstring for the criterion)."""
    from myoforge.runtime import simulate

    model = Path(model)
    source = str(reference) if not isinstance(reference, Reference) else "(given)"
    ref = reference if isinstance(reference, Reference) else Reference.load(reference)
    if not model.is_file():
        raise VerifyError(f"{model}: no such CellML file")
    s = ref.settings
    params, y0 = s.get("constants", {}), s.get("initial", {})
    kernel = _kernel(model, params)
    unknown = [n for n in y0 if n not in kernel.state_names]
    if unknown:
        raise VerifyError(f"{model}: the reference sets the initial value of {unknown[0]}, not a state of the model")
    r = simulate(kernel, t_end=ref.duration, t_eval=ref.t, rtol=float(s.get("rtol", REFERENCE_RTOL)),
                 atol=float(s.get("atol", REFERENCE_ATOL)), backend=backend, parameters=params or None,
                 y0=y0 or None)
    return compare(r.t, list(kernel.state_names), r.states, ref, rtol, atol, model.name, source,
                   r.stats.get("backend", backend), kernel.units.get(kernel.voi_name, ""))


def pair_files(models, references, suffix: str = ".npz") -> list:
    """``(model file, reference file)`` for every ``*.cellml`` under the folder ``models``: the reference is
    the same relative path under ``references`` with ``suffix`` for ``.cellml``."""
    models, references = Path(models), Path(references)
    pairs = []
    for f in sorted(models.rglob("*.cellml")):
        rel = f.relative_to(models).with_suffix(suffix)
        pairs.append((f, references / rel))
    if not pairs:
        raise VerifyError(f"{models}: no *.cellml file under the folder")
    return pairs
