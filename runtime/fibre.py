"""One skeletal-muscle fibre: the 1D bidomain on linear finite elements, with operator splitting.

Model (thesis 3.1.2, eqs. 3.14 and 3.20, in 1D along the fibre, sealed ends)::

    d/dx(sigma_i dV/dx) + d/dx(sigma_i dphi_e/dx) = Am (Cm dV/dt + I_ion) - i_s       (intracellular)
    d/dx((sigma_i + sigma_e) dphi_e/dx) = -d/dx(sigma_i dV/dx) + i_e                 (current conservation)

with V the transmembrane and phi_e the extracellular potential, ``i_s`` an
intracellular stimulus (per volume) and ``i_e`` the thesis' I_s1 of eq. 3.19.

Discretisation (derived here; the thesis' eqs. 3.90, 3.91, 3.97 and 3.98
carry sign errors in the extracted text).  With hat functions phi_M on a
uniform grid of spacing h, no-flux ends, and

    M = int Am Cm phi_M phi_N,   K = int sigma_i phi_M' phi_N',   L = int (sigma_i + sigma_e) phi_M' phi_N'

(K and L positive semi-definite), Galerkin gives

    M dV/dt + K V = -K phi_e - (M/Cm)(I_ion - I_s)          (I_s = i_s/Am, per membrane area)
    L phi_e = -K V - M i_e/(Am Cm)

Each time step of size dt then has three parts (thesis 3.2.3):

1. reaction: every node's cell model over dt (stimulus included),
   V_hat = V^n + int -(I_ion - I_s)/Cm dt;
2. diffusion (theta = 1 implicit Euler, 1/2 Crank-Nicolson):
   (M + theta dt K) V^{n+1} = (M - (1 - theta) dt K) V_hat - dt K phi_e^n;
3. extracellular: L phi_e^{n+1} = -K V^{n+1} - M i_e/(Am Cm), gauged to zero mean.

``coupling="lagged"`` is the thesis' scheme above (phi_e from the previous
step in step 2).  In 1D with constant conductivities and sealed ends, step 3
gives exactly phi_e = -sigma_i/(sigma_i + sigma_e) V + const, so the bidomain
reduces to a monodomain with sigma_i sigma_e/(sigma_i + sigma_e);
``coupling="implicit"`` uses that in step 2 (the coupled system solved
exactly), which removes the splitting error of the lag.

Splitting: ``"godunov"`` (reaction dt, diffusion dt; first order, as the
thesis) or ``"strang"`` (reaction dt/2, diffusion dt, reaction dt/2; second
order with Crank-Nicolson; consecutive half reactions are merged into one
call between output times, so Strang costs what Godunov costs).  With
Crank-Nicolson, the diffusion steps during a stimulus pulse and the two after
it are implicit Euler (Rannacher's start-up), because Crank-Nicolson rings on
the stimulated node's spike.

Stimulus: ``stimulus_step="diffusion"`` (the default) gives the pulse to
step 2, as the source dt (I_s/Cm) M e_s on its right-hand side, and the
reaction sees no stimulus.  ``"reaction"`` (the thesis) gives the same
charge to step 1 instead, as the cell model's stimulus input.  Both are
consistent splittings of the same equations; they differ at the stimulated
node.  With the thesis' split the reaction step drives V up there by
dt I_s/Cm (160 mV at dt = 0.01 ms), and the implicit diffusion takes most
of it away again, so that node's ion channels see an overshoot that shrinks
only with dt: its peak V is 56/65/70 mV at dt = 0.01/0.005/0.0025 ms against
73-74 mV with the pulse in the diffusion step, where it converges in dt
(docs/fibre.md).  Everywhere else the two agree to the splitting error.

Units, in one place.  Cell models: V [mV], t [ms], currents [uA/cm^2],
C_m [uF/cm^2].  Tissue: x [mm], sigma [mS/mm], Am [1/mm], Cm [uF/mm^2],
stimulus [uA/mm^3].  Then mS/mm * mV/mm^2 = uA/mm^3 = (1/mm)(uF/mm^2)(mV/ms),
so the tissue equation is consistent in these units, and the two conversions
are :data:`UA_PER_CM2_PER_UA_PER_MM2` (I [uA/cm^2] = 100 * I [uA/mm^2]) and
Cm [uF/mm^2] = C_m [uF/cm^2] / 100.  The stimulus reaches the cell model as
its current input I_s = 100 * i_s / Am [uA/cm^2].  The cell model's C_m and
the tissue's Cm are the same number (it is taken from the model, so they
cannot disagree): the thesis' 0.01 uF/mm^2 (fast) and 0.0058 uF/mm^2 (slow)
are the models' 1 and 0.58 uF/cm^2.
"""
from __future__ import annotations

import bisect
import inspect
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack, solve_banded

from .errors import IntegrationError
from .kernels import Kernel
from .progress import Progress

UA_PER_CM2_PER_UA_PER_MM2 = 100.0
UF_PER_CM2_PER_UF_PER_MM2 = 100.0

SPLITTINGS = ("godunov", "strang")
COUPLINGS = ("lagged", "implicit")
REACTIONS = ("sdirk2", "backward_euler", "heun", "lsoda")
STIMULUS_STEPS = ("reaction", "diffusion")
SOLVERS = ("lapack", "banded")

@dataclass
class CellRoles:
    """Which variables of a cell model the fibre couples to, and how their units convert.

    Made from the roles the generated module declares (:meth:`for_kernel`; see
    :mod:`myoforge.codegen.roles`): each ``*_factor`` takes a model value to
    the fibre's units (runtime = factor * model): mV, ms, uA/cm^2 (or A/F for a
    stimulus per capacitance), uF/cm^2.  Built by hand, the names are checked
    against the module's roles and take their factors from there; names the
    module does not declare are refused unless ``check_units=False`` (then they
    are taken as already in the fibre's units)."""

    voltage: str            # state: membrane potential
    stimulus: str           # input: stimulus current (density, or per capacitance)
    capacitance: str | None = None  # parameter: specific membrane capacitance
    recorded: tuple = ()    # states recorded every ``dt_murf`` (A_1, A_2: the crossbridge roles)
    capacitance_value: float | None = None  # uF/cm^2, where the model gives no per-area capacitance
    voltage_factor: float = 1.0
    stimulus_factor: float = 1.0
    stimulus_per_capacitance: bool = False  # the stimulus is in A/F (current per capacitance)
    capacitance_factor: float = 1.0
    time_factor: float = 1.0
    sources: dict = field(default_factory=dict)  # role -> where it was declared

    @classmethod
    def for_kernel(cls, kernel: Kernel, capacitance_value: float | None = None) -> "CellRoles":
        """The fibre's roles from the module's ROLES (a :class:`ModelRoleError` lists candidates if absent)."""
        v = kernel.role("voltage", "the fibre")
        s = kernel.role("stimulus", "the fibre")
        t = kernel.role("time", "the fibre")
        c = kernel.roles.get("capacitance")
        recorded = tuple(kernel.roles[r]["name"] for r in ("crossbridge_a1", "crossbridge_a2") if r in kernel.roles)
        return cls(voltage=v["name"], stimulus=s["name"], capacitance=c["name"] if c else None, recorded=recorded,
                   capacitance_value=capacitance_value, voltage_factor=v["factor"], stimulus_factor=s["factor"],
                   stimulus_per_capacitance=s["runtime_units"] == "A/F",
                   capacitance_factor=c["factor"] if c else 1.0, time_factor=t["factor"],
                   sources={r: kernel.roles[r]["source"] for r in kernel.roles})

    def check(self, kernel: Kernel, units: bool = True) -> "CellRoles":
        """Check the names against the kernel; returns the roles with the module's conversion factors."""
        import dataclasses

        kernel.state_index(self.voltage)
        kernel.input_index(self.stimulus)
        if self.capacitance is not None:
            kernel.parameter_index(self.capacitance)
        for n in self.recorded:
            kernel.state_index(n)
        if not units:
            return self
        changes, unknown = {}, []
        for role, name, factor_field in (("voltage", self.voltage, "voltage_factor"),
                                         ("stimulus", self.stimulus, "stimulus_factor"),
                                         ("capacitance", self.capacitance, "capacitance_factor"),
                                         ("time", kernel.voi_name, "time_factor")):
            if name is None:
                continue
            entry = kernel.roles.get(role)
            if entry is None or entry["name"] != name:
                unknown.append(f"{name} is in {kernel.units.get(name)!r}")
                continue
            changes[factor_field] = entry["factor"]
            if role == "stimulus":
                changes["stimulus_per_capacitance"] = entry["runtime_units"] == "A/F"
        if unknown:
            raise ValueError(
                f"{kernel.name}: the module declares no role for " + "; ".join(unknown) + ", so the fibre cannot "
                "convert its units (mV, ms, uA/cm^2, uF/cm^2); declare the roles when generating (--role, roles=) "
                "or pass check_units=False to take them as already in these units")
        return dataclasses.replace(self, **changes)


def stimulus_gain(kernel: Kernel, roles: CellRoles, p, y=None) -> float:
    """d(dV/dt)/d(stimulus) of the cell model at state ``y`` (default: the initial state), in model units.

    Measured from the compiled right-hand side (the stimulus enters dV/dt linearly in every
    membrane model); its sign says whether a positive stimulus depolarises, its size is 1/C_m."""
    y = kernel.initial_state() if y is None else np.asarray(y, float)
    iv, iu = kernel.state_index(roles.voltage), kernel.input_index(roles.stimulus)
    u = np.zeros(kernel.module.N_INPUTS)
    f0 = kernel.module.rhs(0.0, y, p, u)[iv]
    u[iu] = 1.0
    f1 = kernel.module.rhs(0.0, y, p, u)[iv]
    u[iu] = 2.0
    f2 = kernel.module.rhs(0.0, y, p, u)[iv]
    g = f1 - f0
    if not (np.isfinite(g) and g != 0.0):
        raise ValueError(f"{kernel.name}: the stimulus {roles.stimulus} does not change d{roles.voltage}/dt "
                         "(check the voltage and stimulus roles)")
    if abs((f2 - f0) - 2 * g) > 1e-6 * abs(g) + 1e-12 * abs(f0):
        raise ValueError(f"{kernel.name}: d{roles.voltage}/dt is not linear in the stimulus {roles.stimulus}; "
                         "the fibre injects the stimulus as a membrane current")
    return float(g)


MAX_FIBRE_STEPS = 10**8  # splitting steps of one run: 1e3 s of the thesis' 0.01 ms steps, days of CPU


def check_step_count(duration: float, dt: float, nodes: int, option: str = "dt (--dt)") -> None:
    """Refuse, before starting, a run of more than :data:`MAX_FIBRE_STEPS` steps, with its estimate."""
    steps = duration / dt
    if steps > MAX_FIBRE_STEPS:
        hours = steps * nodes * 0.4e-6 / 3600.0  # about 0.4 us per node and step (the SDIRK2 batch kernels)
        raise ValueError(f"dt = {dt:g} ms over {duration:g} ms is {steps:.3g} splitting steps of {nodes} nodes (about "
                         f"{hours:.3g} CPU hours), more than {MAX_FIBRE_STEPS:.0e}: increase {option}")


@dataclass
class FibreParameters:
    """Tissue parameters (thesis 3.2.3), in mm, ms, mS, uA, uF."""

    length: float = 32.0           # mm
    dx: float = 0.0625             # mm, grid spacing
    Am: float = 50.0               # 1/mm, surface-to-volume ratio
    sigma_i: float = 0.893         # mS/mm
    sigma_e: float = 0.67          # mS/mm
    stimulus_current: float = 8000.0  # uA/mm^3, at the stimulated node
    stimulus_duration: float = 0.1    # ms (the thesis does not state it)
    stimulus_node: str | int = "end"  # "end" (node 0), "centre" (the neuromuscular junction) or an index

    def n_nodes(self) -> int:
        for name in ("length", "dx", "Am", "sigma_i", "sigma_e", "stimulus_duration"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"the fibre's {name} must be positive and finite, got {v!r}")
        if not np.isfinite(self.stimulus_current):
            raise ValueError(f"the fibre's stimulus_current must be finite, got {self.stimulus_current!r}")
        if self.length / self.dx > 10_000_000:
            raise ValueError(f"length / dx = {self.length / self.dx:.3g} nodes (more than 10^7): increase dx (--dx) or "
                             "shorten the fibre (--length)")
        n = self.length / self.dx
        if abs(n - round(n)) > 1e-9 * max(n, 1.0):
            raise ValueError(f"the grid spacing {self.dx} mm does not divide the length {self.length} mm")
        return int(round(n)) + 1

    def stimulus_index(self) -> int:
        n = self.n_nodes()
        if self.stimulus_node == "end":
            return 0
        if self.stimulus_node in ("centre", "center"):
            return (n - 1) // 2
        i = int(self.stimulus_node)
        if not 0 <= i < n:
            raise ValueError(f"stimulus node {i} is outside the grid of {n} nodes")
        return i


def tridiagonal_matrices(n: int, h: float, coefficient: float, kind: str, lumped: bool = False):
    """(diagonal, off-diagonal) of the 1D linear-element matrix: ``kind`` "mass" int c phi phi or "stiffness" int c phi' phi'."""
    d = np.empty(n)
    if kind == "mass":
        if lumped:
            d[:] = coefficient * h
            d[0] = d[-1] = coefficient * h / 2
            return d, np.zeros(n - 1)
        d[:] = coefficient * 2 * h / 3
        d[0] = d[-1] = coefficient * h / 3
        return d, np.full(n - 1, coefficient * h / 6)
    if kind == "stiffness":
        d[:] = 2 * coefficient / h
        d[0] = d[-1] = coefficient / h
        return d, np.full(n - 1, -coefficient / h)
    raise ValueError(kind)


def tridiag_matvec(d, e, x, out=None):
    """y = A x for the symmetric tridiagonal A = (d, e)."""
    y = np.multiply(d, x, out=out)
    y[:-1] += e * x[1:]
    y[1:] += e * x[:-1]
    return y


class _SPDTridiagonal:
    """A factorised symmetric positive definite tridiagonal matrix (LAPACK pttrf/pttrs, or solve_banded)."""

    def __init__(self, d, e, solver="lapack"):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        if solver == "lapack":
            self.df, self.ef, info = lapack.dpttrf(d, e)
            if info != 0:
                raise np.linalg.LinAlgError(f"tridiagonal matrix is not positive definite (pttrf info {info})")
        else:
            ab = np.zeros((3, len(d)))
            ab[0, 1:] = e
            ab[1] = d
            ab[2, :-1] = e
            self.ab = ab

    def solve(self, b):
        if self.solver == "lapack":
            x, info = lapack.dpttrs(self.df, self.ef, b)
            if info != 0:
                raise np.linalg.LinAlgError(f"pttrs info {info}")
            return x
        return solve_banded((1, 1), self.ab, b)


@dataclass
class FibreResult:
    """Everything a fibre run records.  Times in ms, positions in mm, potentials in mV."""

    model: str
    x: np.ndarray                  # node positions
    t: np.ndarray                  # record times
    V: np.ndarray                  # (len(t), nodes)
    phi_e: np.ndarray              # (len(t), nodes)
    t_murf: np.ndarray             # times of the MURF record (every dt_murf)
    murf: dict                     # state name -> (len(t_murf), nodes), e.g. A_1, A_2
    activation_time: np.ndarray    # per node: time of max dV/dt in its first AP (NaN if none)
    peak_V: np.ndarray             # per node: max V over the run
    probes: dict                   # node index -> (t_step, V) at every step
    stimulus_node: int
    stimulus_times: np.ndarray
    settings: dict
    stats: dict = field(default_factory=dict)
    y_final: np.ndarray | None = None  # (states, nodes) at the end: to continue the fibre from here

    def propagated_peak(self, exclude_mm: float = 2.0) -> float:
        """Median over nodes farther than ``exclude_mm`` from the stimulus of each node's peak V (the stimulated node itself overshoots)."""
        far = np.abs(self.x - self.x[self.stimulus_node]) > exclude_mm
        return float(np.median(self.peak_V[far])) if far.any() else float("nan")

    def node(self, position_mm: float) -> int:
        return int(np.argmin(np.abs(self.x - position_mm)))

    def cv_window(self) -> tuple[float, float]:
        """The default CV positions [mm]: 1/4 and 3/4 of the way from the stimulus to the farther end (the
        node positions).  A centre-stimulated fibre's window is half as far from the stimulus as an end-
        stimulated one's, and the wave is still speeding up there (docs/fibre.md: CV by window)."""
        s = self.x[self.stimulus_node]
        far = self.x[-1] if self.x[-1] - s >= s - self.x[0] else self.x[0]
        return (float(self.x[self.node(s + 0.25 * (far - s))]), float(self.x[self.node(s + 0.75 * (far - s))]))

    def conduction_velocity(self, x1: float | None = None, x2: float | None = None) -> float:
        """CV [m/s = mm/ms] from the activation times at two positions (default: :meth:`cv_window`)."""
        w1, w2 = self.cv_window()
        x1 = w1 if x1 is None else x1
        x2 = w2 if x2 is None else x2
        i, j = self.node(x1), self.node(x2)
        dt = self.activation_time[j] - self.activation_time[i]
        if not np.isfinite(dt) or dt == 0:
            raise ValueError(f"no propagated activation between x = {self.x[i]} and {self.x[j]} mm")
        return abs(self.x[j] - self.x[i]) / abs(dt)

    def conduction_velocity_thesis(self, distance: float = 25.0) -> float:
        """Thesis eq. 4.3: distance from the stimulus over the time of maximum rise there (measured from the first stimulus)."""
        i = self.node(self.x[self.stimulus_node] + distance)
        t = self.activation_time[i] - (self.stimulus_times[0] if len(self.stimulus_times) else 0.0)
        return abs(self.x[i] - self.x[self.stimulus_node]) / t

    def save(self, path):
        """NPZ with every array (murf states as ``murf:<name>``) and the settings as JSON, written
        atomically (an interrupted write keeps the previous file); returns the path."""
        import json

        arrays = {"x": self.x, "t": self.t, "V": self.V, "phi_e": self.phi_e, "t_murf": self.t_murf,
                  "activation_time": self.activation_time, "peak_V": self.peak_V,
                  "stimulus_times": self.stimulus_times}
        for name, a in self.murf.items():
            arrays[f"murf:{name}"] = a
        for i, (tp, vp) in self.probes.items():
            arrays[f"probe:{i}:t"] = tp
            arrays[f"probe:{i}:V"] = vp
        meta = {"model": self.model, "stimulus_node": self.stimulus_node, "settings": self.settings,
                "stats": self.stats}
        from .io import atomic_write, checked_target

        return atomic_write(checked_target(path, (".npz",)),
                            lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta, default=float)), **arrays))


# -- the adaptive run's block schedule, in NumPy: the reference of _fibre_step's BlockSchedule (and of the
# block_caps, grow_level and schedule_blocks it is made of); Fibre.run uses these where the compiled step is not
# built, and tests/test_fibre.py compares


def grow_step(m, at, levels):
    """The next longer step after ``m`` (in dt, from the sorted array ``levels``; an array or a number) that
    starts aligned at tick ``at``: the longest level up to the one after ``m`` that divides ``at``."""
    aligned_upto = np.maximum.accumulate(np.where(at % levels == 0, levels, 1))
    return aligned_upto[np.minimum(np.searchsorted(levels, m) + 1, len(levels) - 1)]


def block_caps_reference(rate, starts, levels, dv_max, dt):
    """Each block's longest step (blocks from ``starts``): the longest level L with L dt max|rate| <= dv_max."""
    fastest = np.maximum(np.maximum.reduceat(np.abs(rate), starts), 1e-300)
    return levels[np.maximum(np.searchsorted(levels, dv_max / (dt * fastest), side="right") - 1, 0)]


def due_blocks(end, flush, level, pend, cap):
    """Indices of the blocks that react at tick ``end``: all if ``flush``, else those whose step ends there
    or whose wait since ``pend`` outgrew their cap."""
    return np.flatnonzero(np.ones(len(level), bool) if flush else (end % level == 0) | (end - pend > cap))


def next_levels(level, cap, end, levels):
    """The due blocks' next step: one level longer where the tick allows, at most ``cap``; dt where cap is 1."""
    return np.where(cap > 1, np.minimum(grow_step(level, end, levels), cap), 1)


class Fibre:
    """A fibre of ``kernel`` cells (bundled name, module or :class:`Kernel`) on a uniform 1D grid.

    ``reaction`` is how each node's cell ODEs are advanced over a splitting step:
    ``"sdirk2"`` (default; batched 2-stage L-stable SDIRK with Newton on the
    generated sparse LU of I - gamma h J, all nodes in one C call),
    ``"backward_euler"`` (the same machinery, first order), ``"heun"``
    (explicit, ``reaction_substeps`` per step) or ``"lsoda"`` (SciPy's
    LSODA per node on the compiled kernels, as the thesis; slow, for
    reference).  ``reaction_substeps`` splits each reaction step further.
    ``stimulus_step`` is the splitting step that gets the pulse, ``"diffusion"``
    (default; the stimulated node converges in dt) or ``"reaction"`` (the
    thesis; see the module docstring)."""

    def __init__(self, kernel, params: FibreParameters | None = None, *, dt: float = 0.01,
                 splitting: str = "godunov", theta: float = 1.0, coupling: str = "lagged",
                 reaction: str = "sdirk2", reaction_substeps: int = 1, lumped_mass: bool = False,
                 solver: str = "lapack", roles: CellRoles | None = None, cell_parameters=None,
                 newton_rtol: float = 1e-5, lsoda_tol: tuple = (1e-8, 1e-10), block: int = 16,
                 max_jac_age: int = 5, check_units: bool = True, stimulus_step: str = "diffusion"):
        self.kernel = kernel if isinstance(kernel, Kernel) else Kernel(kernel)
        self.params = params or FibreParameters()
        if splitting not in SPLITTINGS:
            raise ValueError(f"splitting must be one of {SPLITTINGS}, got {splitting!r}")
        if coupling not in COUPLINGS:
            raise ValueError(f"coupling must be one of {COUPLINGS}, got {coupling!r}")
        if reaction not in REACTIONS:
            raise ValueError(f"reaction must be one of {REACTIONS}, got {reaction!r}")
        if stimulus_step not in STIMULUS_STEPS:
            raise ValueError(f"stimulus_step must be one of {STIMULUS_STEPS}, got {stimulus_step!r}")
        if not 0.5 <= theta <= 1.0:
            raise ValueError(f"theta must be in [0.5, 1] (1: implicit Euler, 0.5: Crank-Nicolson), got {theta}")
        if dt <= 0 or reaction_substeps < 1:
            raise ValueError("dt must be positive and reaction_substeps >= 1")
        self.dt, self.splitting, self.theta, self.coupling = dt, splitting, theta, coupling
        self.reaction, self.reaction_substeps, self.solver = reaction, reaction_substeps, solver
        self.stimulus_step = stimulus_step
        self.roles = (roles or CellRoles.for_kernel(self.kernel)).check(self.kernel, check_units)
        k = self.kernel
        self.n = self.params.n_nodes()
        self.x = np.linspace(0.0, self.params.length, self.n)
        p = k.parameters(cell_parameters) if not isinstance(cell_parameters, np.ndarray) else cell_parameters.copy()
        self.cell_parameters = p
        C_m, self._stim_scale = self._coupling(p)
        self.Cm = C_m / UF_PER_CM2_PER_UF_PER_MM2  # uF/mm^2
        pr = self.params
        h = pr.dx
        self.M = tridiagonal_matrices(self.n, h, pr.Am * self.Cm, "mass", lumped_mass)
        self.K = tridiagonal_matrices(self.n, h, pr.sigma_i, "stiffness")
        self.L = tridiagonal_matrices(self.n, h, pr.sigma_i + pr.sigma_e, "stiffness")
        self.M0 = tridiagonal_matrices(self.n, h, 1.0, "mass", lumped_mass)  # int phi phi
        sig_eff = pr.sigma_i * pr.sigma_e / (pr.sigma_i + pr.sigma_e)
        self.K_diff = self.K if coupling == "lagged" else tridiagonal_matrices(self.n, h, sig_eff, "stiffness")
        self._newton_rtol = newton_rtol
        self._lsoda_tol = lsoda_tol
        self._block = block
        self._max_jac_age = max_jac_age
        self._factorise()
        self.iv = k.state_index(self.roles.voltage)
        self.iu = k.input_index(self.roles.stimulus)
        self.stim_node = pr.stimulus_index()

    def _coupling(self, p) -> tuple[float, float]:
        """(C_m [uF/cm^2], model stimulus per uA/cm^2 injected) from the roles and the model's own dV/dt.

        A stimulus current density I enters dV/dt as g I with g = 1/C_m (in model units): so C_m is
        the model's own, whatever the capacitance role says, and a capacitance role that disagrees is an
        error.  A stimulus per capacitance (A/F) must enter with gain 1; C_m then comes from the
        capacitance role or ``capacitance_value``.  A negative g (dV/dt = -(I_ion + I_stim)/C_m) flips
        the stimulus sign, so a positive fibre stimulus always depolarises."""
        r, k = self.roles, self.kernel
        g = stimulus_gain(k, r, p)
        fV, ft, fs = r.voltage_factor, r.time_factor, r.stimulus_factor
        C_role = None
        if r.capacitance is not None:
            C_role = r.capacitance_factor * float(p[k.parameter_index(r.capacitance)])
        if not r.stimulus_per_capacitance:
            C_m = fs * ft / (fV * abs(g))
            if C_role is not None and abs(C_role - C_m) > 1e-6 * C_m:
                raise ValueError(
                    f"{k.name}: the stimulus {r.stimulus} enters d{r.voltage}/dt as over a capacitance of "
                    f"{C_m:.6g} uF/cm^2, but the capacitance role {r.capacitance} is {C_role:.6g} uF/cm^2 "
                    "(check the roles and their units)")
            return C_m, np.sign(g) / fs
        gain = fV * abs(g) / (ft * fs)  # mV/ms per A/F: 1 if the stimulus is a current per capacitance
        if abs(gain - 1.0) > 1e-6:
            raise ValueError(f"{k.name}: the stimulus {r.stimulus} (a current per capacitance) changes "
                             f"d{r.voltage}/dt by {gain:.6g} mV/ms per A/F, not 1 (check the roles)")
        C_m = C_role if C_role is not None else r.capacitance_value
        if C_m is None:
            raise ValueError(f"{k.name}: the stimulus {r.stimulus} is a current per capacitance and the model "
                             "declares no specific capacitance: give it in uF/cm^2, with --capacitance 1.0 on the command "
                             "line (myoforge simulate-fibre), CellRoles.for_kernel(kernel, capacitance_value=1.0) in "
                             "Python, or declare the model's own as the capacitance role (--role capacitance=C/V)")
        return C_m, np.sign(g) / (C_m * fs)

    # -- linear algebra -----------------------------------------------------
    def _factorise(self):
        th, dt = self.theta, self.dt
        (md, me), (kd, ke) = self.M, self.K_diff
        self._A = _SPDTridiagonal(md + th * dt * kd, me + th * dt * ke, self.solver)
        # Rannacher start-up: Crank-Nicolson rings on the stimulus spike (its amplification tends to -1 for
        # the grid's highest modes), so steps during a pulse and the two after it use implicit Euler
        self._A_ie = _SPDTridiagonal(md + dt * kd, me + dt * ke, self.solver) if th < 1.0 else self._A
        self._A_long = {}  # multiple of dt -> implicit-Euler matrix (adaptive runs)
        (ld, le) = self.L
        # phi_e gauge: pin node 0, then shift to zero mean (L is singular with no-flux ends)
        self._Lr = _SPDTridiagonal(ld[1:].copy(), le[1:].copy(), self.solver)
        w = tridiag_matvec(*self.M0, np.ones(self.n))  # int phi_M: the mean is w . phi / length
        self._mean_weights = w / w.sum()
        # the same two solves in one compiled call per step (LAPACK factors only); the NumPy code is the reference
        self._linalg = None
        if self.solver == "lapack" and self.n >= 3:
            from ._fibre_step import FibreLinearAlgebra

            self._linalg = FibreLinearAlgebra(self.M, self.K_diff, self.K, (self._Lr.df, self._Lr.ef),
                                              self._mean_weights)

    def _diffusion_matrix(self, implicit_euler: bool = False, multiple: int = 1):
        """(theta, step, factorised M + theta step K_diff) of a diffusion step (see :meth:`diffusion_step`)."""
        th, dt = (1.0 if implicit_euler or multiple > 1 else self.theta), self.dt * multiple
        if multiple > 1:
            A = self._A_long.get(multiple)
            if A is None:
                (md, me), (kd, ke) = self.M, self.K_diff
                A = self._A_long[multiple] = _SPDTridiagonal(md + dt * kd, me + dt * ke, self.solver)
            return th, dt, A
        return th, dt, (self._A_ie if th == 1.0 else self._A)

    def diffusion_step(self, V_hat, phi_e, implicit_euler: bool = False, multiple: int = 1, source: float = 0.0):
        """Step 2: V^{n+1} from the reaction's V_hat and phi_e^n (``implicit_euler``: theta = 1 for this step;
        ``multiple``: a step of ``multiple`` dt, implicit Euler, for the adaptive run; ``source`` [mV/ms]: the
        stimulus at the stimulated node, when it is given to this step, ``stimulus_step="diffusion"``)."""
        th, dt, A = self._diffusion_matrix(implicit_euler, multiple)
        (md, me), (kd, ke) = self.M, self.K_diff
        b = tridiag_matvec(md, me, V_hat)
        if th < 1.0:
            b -= (1.0 - th) * dt * tridiag_matvec(kd, ke, V_hat)
        if self.coupling == "lagged":
            b -= dt * tridiag_matvec(*self.K, phi_e)
        if source != 0.0:  # dt source M e_s: the pulse's charge, spread as the mass matrix spreads V
            s, cs = self.stim_node, dt * source
            b[s] += cs * md[s]
            if s > 0:
                b[s - 1] += cs * me[s - 1]
            if s < self.n - 1:
                b[s + 1] += cs * me[s]
        return A.solve(b)

    def extracellular_solve(self, V, i_e=None):
        """Step 3: phi_e from V (and nodal values of i_e [uA/mm^3], the I_s1 of eq. 3.19), zero mean."""
        b = -tridiag_matvec(*self.K, V)
        if i_e is not None:
            b -= tridiag_matvec(*self.M0, i_e)
        phi = np.zeros(self.n)
        phi[1:] = self._Lr.solve(b[1:])
        return phi - np.dot(self._mean_weights, phi)

    # -- reaction -----------------------------------------------------------
    def _make_stepper(self):
        if self.reaction == "lsoda":
            return None
        from ._batch import BatchStepper

        y_init = self.kernel.initial_state()
        atol = self._newton_rtol * np.maximum(np.abs(y_init), 1e-6)
        method = "heun" if self.reaction == "heun" else self.reaction
        return BatchStepper(self.kernel.module, method, block=self._block, rtol=self._newton_rtol, atol=atol,
                            max_jac_age=self._max_jac_age)

    def _react(self, stepper, t, h, Y, P, U):
        if self.reaction == "lsoda":
            return self._react_lsoda(t, h, Y, P, U)
        fail = stepper.advance(t, h, Y, P, U, nsub=self.reaction_substeps)
        if fail is not None:
            t_fail, cell = fail
            raise self._node_failure(t_fail, cell, Y, P, U, "try a smaller dt or more reaction_substeps")

    def _node_failure(self, t_model, cell, Y, P, U, advice):
        """The IntegrationError of a failed batch step at column ``cell`` of (Y, P, U), naming the node, the
        state that went wrong and the intermediate behind it (the model re-evaluated at the node's state)."""
        from .checks import culprit

        t_ms = t_model * self.roles.time_factor
        node = cell
        where = f"node {node} (x = {self.x[node]:.4g} mm)" if 0 <= node < self.n else f"node {node}"
        if not 0 <= cell < Y.shape[1]:
            return IntegrationError(f"{self.kernel.name}: the {self.reaction} reaction step failed at t = "
                                    f"{t_ms:.6g} ms, {where}; {advice}")
        y, p, u = Y[:, cell], P[:, min(cell, P.shape[1] - 1)], U[:, cell]
        return IntegrationError(
            f"{self.kernel.name}: the {self.reaction} reaction step failed at t = {t_ms:.6g} ms, {where}; {advice}",
            t_ms, dict(zip(self.kernel.state_names, y.tolist())), dict(zip(self.kernel.input_names, u.tolist())),
            culprit(self.kernel, t_model, y, p, u))

    def _react_lsoda(self, t, h, Y, P, U):
        from scipy.integrate import odeint

        mod = self.kernel.module
        rtol, atol = self._lsoda_tol
        p = np.ascontiguousarray(P[:, 0])
        for c in range(self.n):
            u = np.ascontiguousarray(U[:, c])
            y0 = np.ascontiguousarray(Y[:, c])
            sol, info = odeint(lambda yy, tt: mod.rhs(tt, yy, p, u), y0, [t, t + h],
                               Dfun=lambda yy, tt: mod.jacobian(tt, yy, p, u), rtol=rtol, atol=atol,
                               full_output=True, mxstep=100000)
            if info["message"] != "Integration successful." or not np.all(np.isfinite(sol[-1])):
                raise IntegrationError(f"{self.kernel.name}: LSODA failed at node {c}, t = "
                                       f"{t * self.roles.time_factor:g} ms: {info['message']}")
            Y[:, c] = sol[-1]

    # -- driver -------------------------------------------------------------
    def run(self, duration: float, *, firing_times=(0.0,), dt_record: float = 0.1, dt_murf: float = 1.0,
            probes=(), y0=None, activation_threshold: float = -20.0, progress: bool = False,
            adaptive: bool = False, dt_max: float = 0.5, dv_max: float = 0.5,
            lead: float = 0.05, dt_stimulated: float = 0.05, da_max: float | None = 0.003) -> FibreResult:
        """Simulate ``duration`` ms; the stimulated node gets a pulse at each of ``firing_times``.

        ``adaptive``: multirate in time.  The nodes are cut into blocks (2 x ``block`` nodes); each block's
        reaction step is as long as its nodes' V allows: a multiple L of ``dt`` (a divisor of the recording
        intervals, at most ``dt_max``) with L dt |dV/dt| <= ``dv_max`` mV for every node of the block, grown
        one divisor at a time while that holds, and ``dt`` again as soon as an upstroke or the foot of an
        approaching wave raises |dV/dt| (checked after every ``dt``).  A waiting block's reaction is done in
        one step at the end of its wait (Godunov splitting with the diffusion steps in between), and every
        block reacts at every recording time.  The stimulated block has steps of ``dt`` from ``lead`` ms before
        each pulse to ``dt`` after it and at most ``dt_stimulated`` between pulses (its node, driven far above
        the others by the pulse, has slow states the dV/dt bound does not see), and the stimulated node lies
        inside its block, not on an edge.  While no node moves (every block's nodes would allow the longest
        step), the diffusion steps are as long as the stimulated block's, and the blocks wait across them.
        ``da_max``: a block's reaction step is also at most the one over which the recorded states (A_1, A_2)
        change by ``da_max`` of their largest value so far, at their rates over the last recording interval
        (``dt_murf``; None: V's bound alone).  The V bound does not see the slow states' relaxation after an
        AP; with V's alone the slow model's A at the fibre's ends drifted from the fixed step's pulse by pulse
        (docs/fibre.md).  The diffusion steps still follow V alone.  docs/fibre.md has the error and cost of a
        looser ``dv_max``.  Needs Godunov splitting, implicit Euler diffusion and an implicit reaction (SDIRK2,
        L-stable, or backward Euler).

        A pulse is on during the reaction steps whose midpoint lies inside
        ``[t_k, t_k + stimulus_duration)`` (pulse edges on the dt grid are exact).
        V and phi_e are recorded every ``dt_record`` ms, the ``roles.recorded``
        states (A_1, A_2) every ``dt_murf`` ms, and V at the ``probes`` nodes
        every step (with Strang splitting, probes make every step synchronised,
        i.e. two half reactions instead of one merged call).  Activation times
        are the times of maximum dV/dt in each node's first AP, from the
        per-step samples after the diffusion step, refined by a parabola
        through the three rates around the maximum."""
        k, pr, dt = self.kernel, self.params, self.dt
        from .checks import check_number as _check_number, check_size as _check_size

        _check_number("duration", duration, positive=True)
        _check_number("dt_record", dt_record, positive=True)
        _check_number("dt_murf", dt_murf, positive=True)
        _check_size(8 * self.n * (2 * duration / dt_record + len(self.roles.recorded) * duration / dt_murf),
                    f"recording {self.n} nodes over {duration:g} ms", "dt_record (--dt-record) or dt_murf")
        if not np.all(np.isfinite(np.asarray(firing_times, dtype=float))):
            raise ValueError("firing times must be finite")
        check_step_count(duration, dt, self.n)
        n_steps = int(round(duration / dt))
        if abs(n_steps * dt - duration) > 1e-9 * max(duration, 1.0) or n_steps < 1:
            raise ValueError(f"dt = {dt} ms must divide the duration {duration} ms")
        every = int(round(dt_record / dt))
        every_murf = int(round(dt_murf / dt))
        if every < 1 or abs(every * dt - dt_record) > 1e-9 or every_murf < 1 or abs(every_murf * dt - dt_murf) > 1e-9:
            raise ValueError(f"dt_record ({dt_record}) and dt_murf ({dt_murf}) must be multiples of dt ({dt})")
        firing = np.sort(np.asarray(firing_times, dtype=float))
        if adaptive:
            if self.splitting != "godunov" or self.theta != 1.0 or self.reaction not in ("sdirk2", "backward_euler"):
                raise ValueError("adaptive steps need Godunov splitting, implicit-Euler diffusion and an implicit "
                                 f"reaction (sdirk2, backward_euler); got {self.splitting}, theta {self.theta}, "
                                 f"{self.reaction}")
            _check_number("dt_max", dt_max, positive=True)
            _check_number("dv_max", dv_max, positive=True)
            _check_number("lead", lead, nonnegative=True)
            _check_number("dt_stimulated", dt_stimulated, positive=True)
            if da_max is not None:
                _check_number("da_max", da_max, positive=True)
        # step lengths (in dt) that divide the recording intervals, so that steps of one length tile them
        # exactly and a block keeps one step length (and its Jacobian) for as long as it rests
        base = math.gcd(every, every_murf)
        levels = [d for d in range(1, base + 1) if base % d == 0 and d * dt <= dt_max * (1 + 1e-9)] or [1]
        if not adaptive:
            levels = [1]
        max_mult = levels[-1]
        # the stimulated block's longest step between pulses, and so the longest diffusion step
        stim_level = max(d for d in levels if d * dt <= dt_stimulated * (1 + 1e-9) or d == 1)

        level_arr = np.array(levels, dtype=np.int64)

        # tick (multiple of dt) of each pulse start: steps from ``lead`` before it are dt again
        pulse_ticks = np.floor((firing - lead) / dt + 1e-9).astype(np.int64) if adaptive else np.zeros(0, np.int64)
        ns, n = k.n_states, self.n
        y_start = k.initial_state() if y0 is None else np.asarray(y0, dtype=float)
        if y_start.shape not in ((ns,), (ns, n)):
            raise ValueError(f"y0 must have shape ({ns},) or ({ns}, {n}), got {y_start.shape}")
        Y = np.ascontiguousarray(np.broadcast_to(y_start.T, (n, ns)).T, dtype=float).copy()
        P = np.ascontiguousarray(np.repeat(self.cell_parameters[:, None], n, axis=1))
        U = np.zeros((k.module.N_INPUTS, n))
        # uA/cm^2 at the stimulated node, as the model's stimulus input (units and sign converted)
        I_s = self._stim_scale * UA_PER_CM2_PER_UA_PER_MM2 * pr.stimulus_current / pr.Am
        # the pulse as dV/dt [mV/ms] at the node (uA/mm^3 / (1/mm uF/mm^2) = A/F), when the diffusion step gets it
        to_diffusion = self.stimulus_step == "diffusion"
        pulse_rate = pr.stimulus_current / (pr.Am * self.Cm)
        if to_diffusion:
            I_s = 0.0  # the reaction sees no stimulus
        fV, ft = self.roles.voltage_factor, self.roles.time_factor  # model -> mV, ms
        stepper = self._make_stepper()
        if adaptive:  # blocks of nodes, each with its own reaction step (and, in the stepper, its own Jacobian)
            # blocks of B nodes whose edges are multiples of the stepper's block (each keeps its own Jacobians);
            # the stimulated node lies at least block/2 nodes inside its block, not on an edge, where a waiting
            # neighbour block's delayed reaction would meet the stimulus' steep V (activation times 30x closer
            # to the fixed step's on the 40 Hz MURF)
            blk = self._block
            B = 2 * blk
            r = self.stim_node % blk
            first = self.stim_node - r if r >= blk // 2 or self.stim_node < blk else self.stim_node - r - blk
            edges = sorted({0, n, *range(first % B, n, B)})
            bounds = list(zip(edges[:-1], edges[1:]))
            seg_start = np.array([a for a, _ in bounds], dtype=np.intc)
            seg_end = np.array([b for _, b in bounds], dtype=np.intc)
            pend = np.zeros(len(bounds), dtype=np.int64)  # tick at which each block's pending reaction starts
            level = np.ones(len(bounds), dtype=np.int64)  # this block's reaction step, in dt
            cap = np.ones(len(bounds), dtype=np.int64)  # the longest step its nodes' dV/dt allows now
            stim_block = next(i for i, (a, b) in enumerate(bounds) if a <= self.stim_node < b)
            starts = seg_start.astype(np.int64)
            lazy = [0, 0]  # block reactions done, block reactions deferred

            compiled_schedule = self._linalg is not None  # the schedule below in C, the NumPy code the reference
            if compiled_schedule:
                from ._fibre_step import BlockSchedule

                sched = BlockSchedule(level, pend, cap, level_arr, seg_start, seg_end, n, dt / ft, dv_max, dt,
                                      stim_block, stim_level)

            def react_blocks(due, to):
                """The reactions of the blocks ``due`` (indices) from their pending starts to tick ``to``, one call.
                Step lengths are whole ticks times dt, so that equal steps are equal to the bit and a block keeps
                its Jacobian and LU from one to the next."""
                due = due[pend[due] < to]
                if not len(due):
                    return
                fail = stepper.advance_segments(seg_start[due], seg_end[due], pend[due] * (dt / ft),
                                                (to - pend[due]) * (dt / ft), Y, P, U, nsub=self.reaction_substeps)
                if fail is not None:
                    raise self._node_failure(fail[0], fail[1], Y, P, U, "try a smaller dt or dt_max")
                pend[due] = to
                lazy[0] += len(due)

        V = fV * Y[self.iv]
        phi = self.extracellular_solve(V)
        rec_t, rec_V, rec_phi = [0.0], [V.copy()], [phi.copy()]
        murf_idx = [k.state_index(s) for s in self.roles.recorded]
        murf_t = [0.0]
        murf = [Y[murf_idx].copy()]
        probes = list(probes)
        probe_t = [0.0]
        probe_V = [V[probes].copy()]
        # activation: max dV/dt in each node's first AP (until V falls back below the threshold)
        best_rate = np.full(n, -np.inf)
        best_k = np.full(n, -1)
        rates = np.zeros((3, n))  # rate of steps k-1, k, k+1 around the best (for a parabolic fit)
        prev_rate = np.zeros(n)
        above = V > activation_threshold
        done = np.zeros(n, bool)
        peak = V.copy()
        timing = {"reaction": 0.0, "diffusion": 0.0, "extracellular": 0.0}
        reporter = Progress(f"{k.name} fibre", duration, "ms", enabled=progress)
        clock = _time.perf_counter
        t_start, cpu_start = clock(), _time.process_time()

        firing_list, pulse_list = firing.tolist(), pulse_ticks.tolist()

        def stim_on(tm, before=0.0):
            """Whether ``tm`` lies in ``[t_k - before, t_k + stimulus_duration)`` of a pulse t_k."""
            j = bisect.bisect_right(firing_list, tm + before) - 1
            return j >= 0 and tm < firing_list[j] + pr.stimulus_duration

        strang = self.splitting == "strang"
        half_done = False  # Strang: this step's leading half-reaction was merged into the last step's trailing one
        V_old = fV * Y[self.iv]
        linalg, lagged = self._linalg, self.coupling == "lagged"
        if linalg is not None:
            from ._fibre_step import track_activation

            Vd = np.empty(n)  # the activation sample, rewritten each step
            phi = phi.copy()  # phi_e, updated in place
            best_k = best_k.astype(np.int64)
            above_b, done_b = above.view(np.uint8), done.view(np.uint8)  # the same memory as above and done
        tick, step, mult = 0, 0, 1  # time in multiples of dt; steps taken; this step's multiple of dt
        use_da = adaptive and da_max is not None and len(murf_idx) > 0
        if use_da:
            A_last, a_tick = Y[murf_idx], 0  # (indexing with a list copies)
            a_scale = np.maximum(np.abs(A_last).max(axis=1), 1e-300)
            a_term, both = np.zeros(n), np.empty(n)
        step_t, step_h = [], []  # start and length of each step (activation times)
        n_long = 0
        while tick < n_steps:
            if adaptive:
                nxt = min((tick // every + 1) * every, (tick // every_murf + 1) * every_murf, n_steps)
                j = bisect.bisect_right(pulse_list, tick)
                if j < len(pulse_list):
                    nxt = min(nxt, max(pulse_list[j], tick + 1))
                if stim_on((tick + 0.5) * dt) or (j > 0 and tick * dt < firing_list[j - 1] + pr.stimulus_duration + dt):
                    mult = 1
                if tick + mult > nxt or tick % mult:
                    mult = max(d for d in levels if tick + d <= nxt and tick % d == 0) if tick + 1 <= nxt else 1
            h = mult * dt
            t = tick * dt
            end = tick + mult
            step_t.append(t)
            step_h.append(h)
            n_long += mult > 1
            sync = (end % every == 0 or end % every_murf == 0 or end == n_steps or bool(probes))
            c0 = clock()
            on_mid = stim_on(t + 0.5 * h)  # the pulse is on during this step
            if adaptive:
                # a block reacts now if it is excited, if its wait is over or at a recording time; else its
                # reaction waits (the diffusion steps go on, of dt or longer)
                U[self.iu, self.stim_node] = I_s if on_mid else 0.0
                # at dt from ``lead`` before the pulse to dt after it: the whole window, so that no pending
                # (delayed) reaction of the block spans the pulse's start and integrates the stimulus from
                # before it (with a window [t_k - lead, t_k - lead + stimulus_duration) ∪ pulse, a lead
                # longer than the pulse left a gap, and the A at the stimulated node 11 % off)
                if stim_on(t + 0.5 * h, before=lead) or stim_on(t - dt):
                    cap[stim_block] = level[stim_block] = 1
                flush = end % every_murf == 0 or end == n_steps
                if compiled_schedule:  # the same decisions as the NumPy lines below, in one call
                    m = sched.plan(end, flush)
                    if m:
                        fail = stepper.advance_segments(sched.s_out, sched.e_out, sched.t0_out, sched.h_out, Y, P,
                                                        U, self.reaction_substeps, m)
                        if fail is not None:
                            raise self._node_failure(fail[0], fail[1], Y, P, U, "try a smaller dt or dt_max")
                else:
                    due = due_blocks(end, flush, level, pend, cap)
                    lazy[1] += len(bounds) - len(due)
                    react_blocks(due, end)
                    level[due] = next_levels(level[due], cap[due], end, level_arr)
            elif not strang:
                U[self.iu, self.stim_node] = I_s if on_mid else 0.0
                self._react(stepper, t / ft, h / ft, Y, P, U)
            elif not half_done:
                U[self.iu, self.stim_node] = I_s if stim_on(t + 0.25 * dt) else 0.0
                self._react(stepper, t / ft, 0.5 * dt / ft, Y, P, U)
            c1 = clock()
            timing["reaction"] += c1 - c0
            smooth = self.theta < 1.0 and any(stim_on(t + f * dt) for f in (0.5, -0.5, -1.5, -2.5))
            # the sample for activation times: after the diffusion (Godunov: the end of the step;
            # Strang: half a reaction step short of it, i.e. at about t + dt/2 for the reaction)
            src = pulse_rate if to_diffusion and on_mid else 0.0
            if linalg is not None:  # both solves in one call (their time is the diffusion's)
                th_s, dt_s, A_s = self._diffusion_matrix(smooth, mult)
                linalg.diffuse(Y[self.iv], fV, phi, A_s.df, A_s.ef, th_s, dt_s, lagged, Vd, self.stim_node, src)
                timing["diffusion"] += clock() - c1
            else:
                Y[self.iv] = self.diffusion_step(fV * Y[self.iv], phi, implicit_euler=smooth, multiple=mult,
                                                 source=src) / fV
                c2 = clock()
                timing["diffusion"] += c2 - c1
                Vd = fV * Y[self.iv]
                phi = self.extracellular_solve(Vd)
                timing["extracellular"] += clock() - c2
            if strang:
                c0 = clock()
                on_now = stim_on(t + 0.75 * dt)
                merge = not sync and on_now == stim_on(t + 1.25 * dt)
                U[self.iu, self.stim_node] = I_s if on_now else 0.0
                # trailing half of this step, and (merged) the leading half of the next: one call
                self._react(stepper, (t + 0.5 * dt) / ft, (dt if merge else 0.5 * dt) / ft, Y, P, U)
                half_done = merge
                timing["reaction"] += clock() - c0
            if linalg is not None:  # the activation bookkeeping below, in one call
                bad = track_activation(Vd, V_old, h, step, best_rate, best_k, rates, prev_rate, above_b, done_b,
                                       peak, activation_threshold)
                rate = prev_rate
            else:
                bad = int(np.argmax(~np.isfinite(Vd))) if not np.all(np.isfinite(Vd)) else -1
            if bad >= 0:
                raise IntegrationError(f"{k.name}: V became non-finite at t = {t + dt:.6g} ms, node {bad}")
            if linalg is None:
                rate = (Vd - V_old) / h
                V_old = Vd
                live = ~done
                better = live & (rate > best_rate)
                best_rate[better] = rate[better]
                best_k[better] = step
                rates[0, better] = prev_rate[better]
                rates[1, better] = rate[better]
                just_after = live & (best_k == step - 1)
                rates[2, just_after] = rate[just_after]
                now_above = Vd > activation_threshold
                done |= above & ~now_above
                above = now_above
                prev_rate = rate
                np.maximum(peak, Vd, out=peak)
            if adaptive:
                # each block's longest step from its fastest node; the diffusion's: longer than dt only while every
                # block could take the longest step, and at most the stimulated block's
                if use_da and end % every_murf == 0:  # every block has just reacted: the recorded states' rates
                    A_now = Y[murf_idx]
                    np.maximum(a_scale, np.abs(A_now).max(axis=1), out=a_scale)
                    a_term = (np.abs(A_now - A_last) / a_scale[:, None]).max(axis=0) * (
                        dv_max / (da_max * (end - a_tick) * dt))
                    A_last, a_tick = A_now, end
                if compiled_schedule:  # the NumPy lines below, in one call
                    mult = sched.caps(rate, a_term if use_da else None, mult, end)
                else:
                    cap = block_caps_reference(rate, starts, level_arr, dv_max, dt)
                    grown = int(grow_step(mult, end, level_arr)) if cap.min() >= max_mult else 1
                    if use_da:  # the reaction steps also from the recorded states' rates (the diffusion's from V's)
                        np.maximum(np.abs(rate, out=both), a_term, out=both)
                        cap = block_caps_reference(both, starts, level_arr, dv_max, dt)
                    if cap[stim_block] > stim_level:
                        cap[stim_block] = stim_level
                    mult = min(grown, stim_level)
            tick = end
            step += 1
            end_step = end
            if sync:
                Vn = fV * Y[self.iv]
                phi_n = self.extracellular_solve(Vn) if strang else phi
                if end % every == 0:
                    rec_t.append(end * dt)
                    rec_V.append(Vn.copy())
                    rec_phi.append(phi_n.copy())
                if end % every_murf == 0:
                    murf_t.append(end * dt)
                    murf.append(Y[murf_idx].copy())
                if probes:
                    probe_t.append(end * dt)
                    probe_V.append(Vn[probes].copy())
            if progress and end_step % max(n_steps // 50, 1) == 0:
                reporter.update(end_step * dt)
        reporter.close()
        # activation time: parabola through the rates at t_{k-1/2}, t_{k+1/2}, t_{k+3/2}
        act = np.full(n, np.nan)
        found = best_k >= 0
        r0, r1, r2 = rates
        denom = r0 - 2 * r1 + r2
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(np.abs(denom) > 0, 0.5 * (r0 - r2) / denom, 0.0)
        shift = np.clip(shift, -0.5, 0.5)
        has_nbrs = found & (best_k >= 1) & (best_k < step - 1)
        shift = np.where(has_nbrs, shift, 0.0)
        # sample k is at the end of step k (Godunov) or about its middle (Strang); rate k between samples k-1
        # and k, i.e. at the middle of step k (Godunov)
        lag = 0.5 if strang else 0.0
        st, sh = np.asarray(step_t), np.asarray(step_h)
        bk = best_k[found]
        act[found] = st[bk] + (0.5 - lag + shift[found]) * sh[bk]
        # nodes whose "max rate" never became an AP are not activated
        act[peak < activation_threshold] = np.nan
        stats = dict(timing)
        stats["wall_seconds"] = clock() - t_start
        stats["cpu_seconds"] = _time.process_time() - cpu_start
        stats["steps"] = step
        stats["long_steps"] = n_long
        if adaptive:
            stats["block_reactions"], stats["block_reactions_deferred"] = (
                (sched.done, sched.deferred) if compiled_schedule else lazy)
        if stepper is not None:
            stats.update({f"reaction_{key}": v for key, v in stepper.stats.items()})
        settings = {"dt": dt, "splitting": self.splitting, "theta": self.theta, "coupling": self.coupling,
                    "reaction": self.reaction, "reaction_substeps": self.reaction_substeps,
                    "stimulus_step": self.stimulus_step,
                    "length": pr.length, "dx": pr.dx, "Am": pr.Am, "Cm_uF_per_mm2": self.Cm,
                    "sigma_i": pr.sigma_i, "sigma_e": pr.sigma_e, "stimulus_current": pr.stimulus_current,
                    "stimulus_duration": pr.stimulus_duration, "duration": duration, "adaptive": bool(adaptive)}
        if adaptive:
            settings.update(dt_max=max_mult * dt, dv_max=dv_max, lead=lead, dt_stimulated=stim_level * dt,
                            da_max=da_max if use_da else None)
        return FibreResult(
            model=k.name, x=self.x, t=np.array(rec_t), V=np.array(rec_V), phi_e=np.array(rec_phi),
            t_murf=np.array(murf_t), murf={name: np.array([m[i] for m in murf]) for i, name in enumerate(self.roles.recorded)},
            activation_time=act, peak_V=peak, probes={p: (np.array(probe_t), np.array([v[i] for v in probe_V]))
                                                      for i, p in enumerate(probes)},
            stimulus_node=self.stim_node, stimulus_times=firing, settings=settings, stats=stats, y_final=Y.copy(),
        )


def simulate_fibre(model="shorten_fast", duration: float = 30.0, *, length: float = 32.0, dx: float = 0.0625,
                   stimulus: str | int = "end", firing_times=(0.0,), dt: float = 0.01, **options) -> FibreResult:
    """One fibre run with the thesis' tissue parameters (``options`` go to :class:`Fibre` and :meth:`Fibre.run`)."""
    run_keys = set(inspect.signature(Fibre.run).parameters) - {"self", "duration", "firing_times"}
    run_opts = {k: options.pop(k) for k in list(options) if k in run_keys}
    tissue = {k: options.pop(k) for k in list(options) if k in FibreParameters.__dataclass_fields__}
    params = FibreParameters(length=length, dx=dx, stimulus_node=stimulus, **tissue)
    return Fibre(model, params, dt=dt, **options).run(duration, firing_times=firing_times, **run_opts)


@dataclass
class MURF:
    """A motor unit representative fibre (thesis 4.1.3): one fibre stimulated at its centre by a firing train."""

    model: str
    firing_times: tuple
    duration: float
    options: dict = field(default_factory=dict)  # to simulate_fibre (length, dx, dt, splitting, ...)

    def run(self) -> FibreResult:
        opts = {"stimulus": "centre", **self.options}
        return simulate_fibre(self.model, self.duration, firing_times=self.firing_times, **opts)


def run_murfs(murfs, processes: int | None = None, progress: bool = True) -> list:
    """Run several MURFs, over ``processes`` worker processes (default: CPU count; 1 runs in this process).

    Returns their :class:`FibreResult` in the order given (``result.murf`` holds A_1 and A_2 every dt_murf).
    A worker that dies (killed, out of memory) does not hang the run: the MURFs that had not finished are
    named in the :class:`IntegrationError` raised."""
    import os

    murfs = list(murfs)
    processes = processes or os.cpu_count() or 1
    results = [None] * len(murfs)
    reporter = Progress("MURFs", len(murfs), enabled=progress)

    def report(done):
        reporter.update(done)
        if done == len(murfs):
            reporter.close()

    if processes == 1 or len(murfs) <= 1:
        for i, m in enumerate(murfs):
            results[i] = m.run()
            report(i + 1)
        return results
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")  # no fork of a process that may hold threads (BLAS, matplotlib)
    with ProcessPoolExecutor(min(processes, len(murfs)), mp_context=ctx) as pool:
        futures = {pool.submit(_indexed, (i, m)): i for i, m in enumerate(murfs)}
        try:
            for done, fut in enumerate(as_completed(futures), 1):
                i, r = fut.result()
                results[i] = r
                report(done)
        except BrokenProcessPool:
            missing = [i for i in range(len(murfs)) if results[i] is None]
            for f in futures:
                f.cancel()
            raise IntegrationError(
                f"a MURF worker process died (killed, or out of memory) while MURFs {', '.join(map(str, missing))} "
                f"(of {len(murfs)}; {murfs[missing[0]].model} first) had not finished; the others finished. "
                "Rerun with fewer processes, or processes=1 to see the failure in this process") from None
    return results


def _indexed(item):
    i, m = item
    return i, m.run()
