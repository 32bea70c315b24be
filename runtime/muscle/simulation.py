"""The whole muscle (thesis 5.1): motor units fire, their MURFs run, the mechanics follow every millisecond.

For each interval of ``t_phys`` ms:

1. the firing trains (:mod:`.activation`) give each unit's spikes in the interval;
2. every unit's MURF (one 1D bidomain fibre, fast or slow model by the unit's
   type, stimulated at its centre) is continued from its state at the
   interval's start over the interval, A_1 and A_2 recorded every 1 ms; the
   MURFs are independent, so they run in parallel processes;
3. every millisecond: A_1, A_2 normalised by their 40 Hz maxima for the
   unit's fibre type (thesis 3.1.1, :func:`activation_maxima`), mapped onto
   the grid points of the unit's mechanical fibres and averaged onto the
   mechanics' Gauss points (:mod:`.mapping`), then a quasi-static mechanics
   solve from the previous solution with the proximal and distal faces fixed
   (isometric); the muscle force is the vector sum of the reaction forces on
   the distal face.

The boundary speaks tissue quantities by role: the MURF hands over the
crossbridge states the cell model's roles name (A_1, A_2), normalised to
[0, 1]; the mechanics receives them as such (``A2_max = 1``, and the passive
fibre term's normaliser ``crossbridges_total = 2``, the sum of the two
normalised maxima, where the thesis' 140 uM is the raw total).

After every interval the run's state (MURF states, mechanics solution, firing
trains with their random streams, the force so far) is checkpointed
atomically; :meth:`WholeMuscle.run` with ``resume=True`` continues an
interrupted run and gives the same trace, bit for bit.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..fibre import CellRoles, Fibre, FibreParameters
from ..mechanics import Mechanics, MuscleMaterial, fibre_stress
from ..progress import Progress
from .activation import FiringTrains
from .config import MuscleStructure
from .mapping import ActivationMap

MAXIMA_FILE = Path(__file__).resolve().parents[2] / "cellml_models" / "activation_maxima.json"


# -- normalisation (thesis 3.1.1) ----------------------------------------------------------------------

def compute_activation_maxima(model: str, frequency: float = 40.0, duration: float = 1000.0,
                              amplitude: float = 150.0, width: float = 0.5) -> dict:
    """The maxima of A_1 and A_2 of a single cell of ``model`` stimulated at ``frequency`` Hz (the
    bundled Shorten stimulus: ``amplitude`` uA/cm^2 for ``width`` ms) over ``duration`` ms, CVODE/LSODA
    at rtol 1e-8.  Returns {state name: maximum}."""
    from ..cell import simulate
    from ..kernels import Kernel
    from ..protocols import OpenPulseTrain

    from ..fibre import stimulus_gain

    k = Kernel(model)
    roles = _muscle_roles(k)
    ft = roles.time_factor  # the pulse train in the model's units: time, stimulus units and sign
    amp = np.sign(stimulus_gain(k, roles, k.parameters())) * amplitude / roles.stimulus_factor
    r = simulate(k, duration / ft, dt_out=0.05 / ft, rtol=1e-8, atol=1e-10,
                 inputs={roles.stimulus: OpenPulseTrain(amp, width / ft, 1000.0 / frequency / ft, 0.0)})
    return {name: float(np.max(r[name])) for name in roles.recorded}


def _muscle_roles(kernel) -> CellRoles:
    """The fibre's roles plus the two crossbridge roles the fibre stress needs (a clear error without)."""
    roles = CellRoles.for_kernel(kernel)
    for role in ("crossbridge_a1", "crossbridge_a2"):
        kernel.role(role, "the muscle's fibre stress (thesis eq. 3.50)")
    return roles


def activation_maxima(model) -> dict:
    """The 40 Hz maxima of a model's crossbridge states.

    A bundled model's are stored with it (``cellml_models/activation_maxima.json``, made by
    ``cellml_models/make_activation_maxima.py``).  Any other kernel module's are computed once and
    cached beside the compiled module, in its cache entry (keyed by the model's content, so a
    changed model gets new maxima; ``myoforge cache clean --all`` removes them)."""
    from ..kernels import Kernel

    if isinstance(model, str) and MAXIMA_FILE.exists():
        stored = json.loads(MAXIMA_FILE.read_text())
        if model in stored.get("models", {}):
            return stored["models"][model]
    module = model.module if isinstance(model, Kernel) else Kernel(model).module if isinstance(model, str) else model
    path = getattr(module, "__file__", None)
    bundled = module.__name__.startswith("myoforge.models.")
    cached = Path(path).parent / "activation_maxima_40Hz.json" if path and not bundled else None
    if cached is not None and cached.exists():
        return json.loads(cached.read_text())
    maxima = compute_activation_maxima(model)
    if cached is not None:
        from ..io import atomic_write

        try:
            atomic_write(cached, lambda f: f.write(json.dumps(maxima)), text=True)
        except OSError:
            pass  # a read-only cache: computed again next time
    return maxima


# -- MURFs, continued interval by interval -------------------------------------------------------------

_TISSUE = ("Am", "sigma_i", "sigma_e", "stimulus_current", "stimulus_duration")  # FibreParameters' own


def _fibre_options() -> set:
    """The keyword arguments of :class:`Fibre` a MURF may be given (the rest the MURF sets itself)."""
    import inspect

    return set(inspect.signature(Fibre.__init__).parameters) - {"self", "kernel", "params", "dt", "roles"}


@dataclass
class MurfSettings:
    """The representative fibres: length and grid (thesis 4.1: 32 mm, 0.0625 mm, dt 0.01 ms), models, scheme."""

    length: float = 32.0
    dx: float = 0.0625
    dt: float = 0.01
    fast_model: str = "shorten_fast"
    slow_model: str = "shorten_slow"
    options: dict = field(default_factory=dict)  # more Fibre options (splitting, theta, coupling, reaction)
    adaptive: bool = False  # multirate steps at rest (Fibre.run(adaptive=True)); off: the thesis' fixed dt

    def __post_init__(self):
        known = set(_TISSUE) | _fibre_options()
        unknown = sorted(k for k in self.options if k not in known)
        if unknown:
            raise ValueError(f"MURF option(s) {', '.join(map(repr, unknown))} unknown: a MURF takes the tissue's "
                             f"{', '.join(_TISSUE)} and the Fibre options {', '.join(sorted(_fibre_options()))}")

    def model(self, slow: bool) -> str:
        return self.slow_model if slow else self.fast_model

    def tissue(self) -> FibreParameters:
        """The MURF's grid and tissue, stimulated at the centre (the neuromuscular junction)."""
        return FibreParameters(length=self.length, dx=self.dx, stimulus_node="centre",
                               **{k: v for k, v in self.options.items() if k in _TISSUE})

    def fibre_options(self) -> dict:
        return {k: v for k, v in self.options.items() if k not in _TISSUE}

    @property
    def stimulus_duration(self) -> float:
        return self.tissue().stimulus_duration

    def node_positions(self) -> np.ndarray:
        return np.linspace(0.0, self.length, FibreParameters(length=self.length, dx=self.dx).n_nodes())


def _advance_murf(job):
    """One MURF over one interval: (A_1 (ms, nodes), A_2, final state, CPU s).  Runs in a worker process."""
    model, settings, y0, firing, duration = job
    cpu0 = time.process_time()
    fibre = Fibre(model, settings.tissue(), dt=settings.dt, **settings.fibre_options())
    r = fibre.run(duration, firing_times=firing, dt_record=duration, dt_murf=1.0, y0=y0, adaptive=settings.adaptive)
    a1, a2 = (r.murf[n][1:] for n in fibre.roles.recorded[:2])
    return a1, a2, r.y_final, time.process_time() - cpu0


def _file_digest(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def murf_origin(settings: MurfSettings, slow: bool) -> str:
    """The key of a MURF that has not run yet: everything its result depends on apart from its firing
    history.  The compiled model's module file, the runtime's code (every module and extension of
    ``myoforge.runtime``, and this file, which runs the MURF) and the settings, hashed; a change of any of
    these gives new keys (and a cold :class:`MurfCache`)."""
    import hashlib

    from ..kernels import Kernel

    module = Kernel(settings.model(slow)).module
    runtime = Path(__file__).resolve().parents[1]
    code = sorted(p for p in runtime.iterdir() if p.suffix in (".py", ".so", ".c", ".h")) + [Path(__file__)]
    parts = {"model": _file_digest(module.__file__), "code": [[p.name, _file_digest(p)] for p in code],
             "settings": [settings.length, settings.dx, settings.dt, sorted(settings.options.items()),
                          settings.adaptive]}
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()


def murf_key(previous: str, t0: float, t1: float, spikes) -> str:
    """The key of a MURF after the interval [t0, t1): the key before it (its state at t0) and the pulses
    it is given.  Two MURFs with one key have the same state at t1, bit for bit."""
    import hashlib

    h = hashlib.sha256(previous.encode())
    h.update(np.array([t0, t1], dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(spikes, dtype=np.float64).tobytes())
    return h.hexdigest()


def _first_difference(a, b, where: str = ""):
    """The first key path (``murf.options.dt``) at which two JSON-like settings differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                return f"{where}{k}: only in the {'checkpoint' if k in a else 'configuration'}"
            d = _first_difference(a[k], b[k], f"{where}{k}.")
            if d is not None:
                return d
        return None
    if a != b:
        return f"{where.rstrip('.')}: {a!r} in the checkpoint, {b!r} now"
    return None


class MurfCache:
    """MURF intervals on disk by :func:`murf_key`: A_1, A_2 (ms, nodes) and the final state.

    Runs that give a fibre type the same firing history (the runs of one experiment that differ only in
    the mesh, the fibres or the mechanics; every unit of an FES run recruited in the same interval) read
    it instead of running the MURF again.  Each entry is written atomically, so an interrupted run leaves
    whole entries only; a reader that finds a damaged one runs the MURF again."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.usable = True
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self._give_up(e)

    def _give_up(self, error: OSError):
        """A cache that cannot be written (read-only, full): warn once and run on without it."""
        import warnings

        if self.usable:
            self.usable = False
            warnings.warn(f"--murf-cache {self.folder}: cannot be written ({error.strerror or error}); "
                          "the run goes on without the MURF cache", stacklevel=3)

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.npz"

    def get(self, key: str):
        """The entry under ``key``, or None when there is none or it is damaged (then the MURF runs again)."""
        from ..errors import DamagedFileError
        from ..io import load_checked_npz

        path = self._path(key)
        if not self.usable or not path.is_file():
            return None
        try:
            z = load_checked_npz(path, "MURF-cache entry")
            return z["A1"], z["A2"], z["state"], 0.0
        except (DamagedFileError, KeyError):
            return None

    def put(self, key: str, result):
        from ..io import save_checked_npz

        if not self.usable:
            return
        path = self._path(key)
        a1, a2, state = result[:3]
        try:
            path.parent.mkdir(exist_ok=True)
            save_checked_npz(path, A1=a1, A2=a2, state=state)
        except OSError as e:
            self._give_up(e)


class MurfPool:
    """One MURF per motor unit with its state between intervals, run over worker processes.

    MURFs with the same key (:func:`murf_key`: same fibre type, same firing history) are run once per
    interval and shared: the units not yet recruited, and FES units recruited together, fire alike.
    ``cache``: a :class:`MurfCache` folder, read before and written after running a MURF."""

    def __init__(self, slow: np.ndarray, settings: MurfSettings, processes: int = 1, cache=None):
        self.slow = np.asarray(slow, dtype=bool)
        self.settings = settings
        self.processes = max(1, int(processes))
        self.states = [None] * len(self.slow)
        self.x = settings.node_positions()
        self._pool = None
        self.cpu_seconds = 0.0
        self.cache = MurfCache(cache) if cache is not None else None
        self.keys = None  # per unit: murf_key of its state (None until the first interval)
        self.counts = {"run": 0, "shared": 0, "from_cache": 0}

    def _origin_keys(self):
        origins = {slow: murf_origin(self.settings, slow) for slow in set(map(bool, self.slow))}
        return [origins[bool(s)] for s in self.slow]

    def advance(self, t0: float, t1: float, spikes: list, progress=None):
        """Continue every MURF over [t0, t1); ``spikes[u]`` are unit u's firing times (ms, absolute).

        Returns (A_1, A_2) arrays of shape (units, ms, nodes) at t0 + 1, ..., t1."""
        from concurrent.futures.process import BrokenProcessPool

        from ..errors import IntegrationError

        duration = t1 - t0
        width = self.settings.stimulus_duration
        if self.keys is None:
            self.keys = self._origin_keys()
        keys, first, jobs, owners = [], {}, [], []
        for u in range(len(self.slow)):
            # a pulse that began before t0 may still be on: pass it, relative to t0
            rel = np.asarray(spikes[u], dtype=float) - t0
            rel = rel[rel > -width]
            key = murf_key(self.keys[u], t0, t1, rel)
            keys.append(key)
            if key in first:
                continue
            first[key] = u
            owners.append(u)
            jobs.append((self.settings.model(self.slow[u]), self.settings, self.states[u], rel, duration))
        found = {}
        if self.cache is not None:
            for u in owners:
                hit = self.cache.get(keys[u])
                if hit is not None:
                    found[keys[u]] = hit
        todo = [(u, j) for u, j in zip(owners, jobs) if keys[u] not in found]
        done = {}
        if self.processes == 1 or len(todo) <= 1:
            for i, (u, j) in enumerate(todo):
                done[keys[u]] = _advance_murf(j)
                if progress:
                    progress(i + 1, len(todo))
        else:
            futures = [(u, self._executor().submit(_advance_murf, j)) for u, j in todo]
            try:
                for i, (u, f) in enumerate(futures):
                    done[keys[u]] = f.result()
                    if progress:
                        progress(i + 1, len(todo))
            except BrokenProcessPool:
                self.close()
                raise IntegrationError(f"a MURF worker process died (killed, or out of memory) in the interval "
                                       f"[{t0:g}, {t1:g}) ms while MURF {len(done)} (motor unit "
                                       f"{todo[len(done)][0] + 1}) or a later one ran") from None
        if self.cache is not None:
            for key, r in done.items():
                self.cache.put(key, r)
        results = {**found, **done}
        A1 = np.stack([results[k][0] for k in keys])
        A2 = np.stack([results[k][1] for k in keys])
        self.states = [results[k][2] for k in keys]
        self.keys = keys
        self.cpu_seconds += sum(r[3] for r in done.values())
        self.counts["run"] += len(done)
        self.counts["from_cache"] += len(found)
        self.counts["shared"] += len(keys) - len(first)
        return A1, A2

    def _executor(self):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.processes, mp_context=mp.get_context("spawn"))
        return self._pool

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class MpiMurfPool(MurfPool):
    """The MURFs over MPI ranks (``mpiexec -n N``, mpi4py): unit u runs on rank u mod N; rank 0 gathers
    A_1, A_2 and the states and does the mapping and the mechanics.  Every rank computes the same firing
    trains (same seeds), so only MURF results travel."""

    def __init__(self, slow, settings: MurfSettings, comm=None):
        super().__init__(slow, settings, processes=1)
        if comm is None:
            from mpi4py import MPI

            comm = MPI.COMM_WORLD
        self.comm = comm
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        self.mine = [u for u in range(len(self.slow)) if u % self.size == self.rank]

    def advance(self, t0, t1, spikes, progress=None):
        duration = t1 - t0
        width = self.settings.stimulus_duration
        local = {}
        for u in self.mine:
            rel = np.asarray(spikes[u], dtype=float) - t0
            local[u] = _advance_murf((self.settings.model(self.slow[u]), self.settings, self.states[u],
                                      rel[rel > -width], duration))
        gathered = self.comm.gather(local, root=0)
        for u, r in local.items():
            self.states[u] = r[2]
        self.cpu_seconds += sum(r[3] for r in local.values())
        if self.rank != 0:
            return None, None
        results = {}
        for part in gathered:
            results.update(part)
        self.states = [results[u][2] for u in range(len(self.slow))]
        self.cpu_seconds += sum(r[3] for u, r in results.items() if u not in local)
        return (np.stack([results[u][0] for u in range(len(self.slow))]),
                np.stack([results[u][1] for u in range(len(self.slow))]))

    def share(self, states):
        """After a resume on rank 0: every rank gets the MURF states."""
        self.states = self.comm.bcast(states, root=0)


# -- the coupled run -----------------------------------------------------------------------------------

@dataclass
class MuscleResult:
    """The force trace and what produced it.  Times in ms, forces in N (mm, N, MPa units)."""

    t: np.ndarray                 # (nt,) ms
    force: np.ndarray             # (nt, 3) N, on the distal face
    fibre_sum: np.ndarray         # (nt,) N: sum of fibre forces (lambda = 1) projected on the line of action
    spikes: list                  # per unit: firing times, ms
    slow: np.ndarray
    timings: dict
    settings: dict
    beyond_murf: int              # grid points farther from their junction than the MURF's half length
    u: np.ndarray | None = None
    A2_gauss: np.ndarray | None = None

    @property
    def magnitude(self) -> np.ndarray:
        return np.linalg.norm(self.force, axis=1)


class WholeMuscle:
    """A muscle structure (mesh, fibres, motor units) driven by firing trains through MURFs to a force."""

    def __init__(self, structure: MuscleStructure, trains: FiringTrains, *, murf: MurfSettings | None = None,
                 material: MuscleMaterial | None = None, t_phys: float = 100.0, duration: float = 500.0,
                 dt_mech: float = 1.0, processes: int = 1, tol: float = 1e-8, maxima: dict | None = None,
                 mpi: bool = False, attachments: str = "ends", murf_cache=None):
        from ..checks import check_number as _check_number

        _check_number("t_phys", t_phys, positive=True)
        _check_number("duration", duration, positive=True)
        if dt_mech != 1.0:
            raise ValueError("the mechanics step is the MURF record interval, 1 ms (dt_mech = 1)")
        if abs(t_phys - round(t_phys)) > 1e-9 or abs(duration / t_phys - round(duration / t_phys)) > 1e-9:
            raise ValueError(f"t_phys ({t_phys} ms) must be a whole number of ms dividing the duration ({duration} ms)")
        units = structure.units
        if trains.recruitment.n != len(units):
            raise ValueError(f"the firing trains have {trains.recruitment.n} units, the muscle {len(units)}")
        self.structure, self.trains = structure, trains
        self.murf = murf or MurfSettings()
        self.t_phys, self.duration = float(t_phys), float(duration)
        self.material = material or MuscleMaterial(c1=DEFAULT_C1, c2=DEFAULT_C2, A2_max=1.0, crossbridges_total=2.0)
        mm = structure.muscle
        self.mechanics = Mechanics(mm.mesh, self.material, fibre=mm.fibre_directions())
        nodes = {"proximal": np.asarray(mm.proximal_nodes), "distal": np.asarray(mm.distal_nodes)}
        if not (len(nodes["proximal"]) and len(nodes["distal"])):
            raise ValueError("the muscle mesh needs proximal and distal faces to fix (isometric)")
        # attachments: "ends" (the thesis: proximal and distal faces fixed); "aponeurosis" (also the faces the
        # fibres end on, a rigid aponeurosis continuous with the distal tendon; the force is the reaction on
        # both); "aponeurosis_and_origins" (and the faces the fibres start from: rigid origins on bone/fascia)
        if attachments not in ("ends", "aponeurosis", "aponeurosis_and_origins"):
            raise ValueError(f"attachments must be ends, aponeurosis or aponeurosis_and_origins, got {attachments!r}")
        self.attachments = attachments
        held, tendon = [nodes["proximal"], nodes["distal"]], [nodes["distal"]]
        if attachments != "ends":
            apo = np.unique(np.concatenate([mm.compartment_face_nodes(c, "end") for c in range(len(mm.compartments))]))
            held.append(apo)
            tendon.append(apo)
        if attachments == "aponeurosis_and_origins":
            held += [mm.compartment_face_nodes(c, "seed") for c in range(len(mm.compartments))]
        held = np.unique(np.concatenate(held))
        self.fixed = [(held, c, 0.0) for c in range(3)]
        self.distal = np.unique(np.concatenate(tendon))
        if mpi and murf_cache is not None:
            raise ValueError("a MURF cache is not available with MPI ranks (--mpi); use worker processes")
        self.pool = MpiMurfPool(units.slow, self.murf) if mpi else \
            MurfPool(units.slow, self.murf, processes, cache=murf_cache)
        self.rank = self.pool.rank if mpi else 0
        self.map = ActivationMap.build(structure.fibres, units.fibre_unit, len(units), self.pool.x,
                                       len(mm.mesh.elements))
        self.maxima = {}  # fibre type (slow?) -> (A_1 max, A_2 max), in the order the fibre records them
        for slow in (False, True):
            m = activation_maxima(self.murf.model(slow)) if maxima is None else maxima[self.murf.model(slow)]
            self.maxima[slow] = tuple(m.values())[:2]
        self.tol = tol
        self._fibre_sum_weights()

    def _fibre_sum_weights(self):
        """Per grid point: D^2 x |fibre direction . line of action| / points of its fibre (for the fibre sum)."""
        fb, mm = self.structure.fibres, self.structure.muscle
        try:
            line = mm.line_of_action()
        except ValueError:
            line = np.array([0.0, 0.0, 1.0])
        first, last = fb.x[fb.offsets[:-1]], fb.x[np.maximum(fb.offsets[1:] - 1, fb.offsets[:-1])]
        d = fb.end - first
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        per_fibre = fb.diameter ** 2 * np.abs(d @ line) / np.maximum(fb.counts(), 1)
        self._point_proj = np.repeat(per_fibre, fb.counts())
        del last

    def _normalised(self, A1, A2):
        """(units, ms, nodes) raw -> normalised by the unit's fibre type's 40 Hz maxima."""
        m = np.array([self.maxima[bool(s)] for s in self.pool.slow])
        return A1 / m[:, 0, None, None], A2 / m[:, 1, None, None]

    def _checkpoint_path(self, folder):
        return Path(folder) / "checkpoint.npz"

    def _save_checkpoint(self, folder, k, u, p, rows):
        from ..io import save_checked_npz

        # one array per unit: the fast and slow models may have different numbers of states
        states = {f"murf_state_{i:05d}": s for i, s in enumerate(self.pool.states)}
        meta = json.dumps({"interval": k, "trains": self.trains.state(), "rows": rows,
                           "settings": self.settings(), "murf_keys": getattr(self.pool, "keys", None)})
        save_checked_npz(self._checkpoint_path(folder), u=u, p=p, meta=np.array(meta), **states)

    def _branch_compatible(self, theirs: dict, t: float) -> bool:
        """Whether a checkpoint made at ``t`` by a run with ``theirs`` settings is this run's state at ``t``:
        the same settings but for the duration and the drive after ``t`` (a drive table may differ in its
        rows from ``t`` on; another drive must be the same)."""
        mine = json.loads(json.dumps(self.settings()))
        a = {k: v for k, v in theirs.items() if k not in ("duration", "drive")}
        b = {k: v for k, v in mine.items() if k not in ("duration", "drive")}
        if a != b:
            return False
        da, db = theirs["drive"], mine["drive"]
        if da.get("kind") == db.get("kind") == "table":
            before = lambda rows: [r for r in rows if r[0] < t - 1e-9]  # noqa: E731
            return before(da["rows"]) == before(db["rows"]) and bool(before(db["rows"]))
        return da == db

    def _load_checkpoint(self, folder, branch: bool = False):
        from ..errors import DamagedFileError
        from ..io import load_checked_npz

        path = self._checkpoint_path(folder)
        z = load_checked_npz(path, "checkpoint")
        try:
            meta = json.loads(str(z["meta"]))
            k, rows, u, p = int(meta["interval"]), meta["rows"], z["u"], z["p"]
            states = [z[f"murf_state_{i:05d}"] for i in range(len(self.pool.slow))]
        except (KeyError, TypeError, ValueError) as e:
            raise DamagedFileError(f"{path}: the checkpoint lacks {e} (not a whole-muscle checkpoint of this "
                                   "run)") from None
        n_int = int(round(self.duration / self.t_phys))
        if branch:
            if not self._branch_compatible(meta["settings"], k * self.t_phys):
                raise ValueError(f"{path}: the run to branch from differs before its checkpoint "
                                 f"(t = {k * self.t_phys:g} ms) in more than its drive's later rows")
        else:
            differ = _first_difference(meta["settings"], json.loads(json.dumps(self.settings())))
            if differ is not None:
                raise ValueError(f"{path}: the checkpoint was made with other settings ({differ}); remove it or "
                                 "run without --resume")
        if not (0 <= k <= n_int) or len(rows) != round(k * self.t_phys) or u.shape != (self.mechanics.mesh.n_nodes, 3) \
                or p.shape != (self.mechanics.mesh.n_pressure,):
            raise DamagedFileError(f"{path}: the checkpoint is inconsistent (interval {k} of {n_int}, {len(rows)} "
                                   f"force rows, displacement {u.shape}); remove it or run without --resume")
        self.pool.states = states
        self.pool.keys = meta.get("murf_keys")
        if self.pool.keys is None and meta["interval"] > 0 and not isinstance(self.pool, MpiMurfPool):
            # a checkpoint without keys: the MURFs' histories are unknown, so none may be shared or cached
            import uuid

            self.pool.keys = [uuid.uuid4().hex for _ in states]
        self.trains.restore(meta["trains"])
        return k, u, p, rows

    def _run_worker(self, n_int, resume):
        """An MPI rank other than 0: the same trains, its own MURFs, nothing else."""
        k0, trains = self.pool.comm.bcast(None, root=0)
        if trains is not None:
            self.trains.restore(trains)
        self.pool.share(None)
        for k in range(k0, n_int):
            t0, t1 = k * self.t_phys, (k + 1) * self.t_phys
            self.trains.advance(t0, t1)
            self.pool.advance(t0, t1, [np.asarray(s) for s in self.trains.spikes])
            if hasattr(self.trains.drive, "update"):  # rank 0 measured the force: take its controller state
                self.trains.drive.restore(self.pool.comm.bcast(None, root=0))
        return None

    def settings(self) -> dict:
        mat = self.material
        return {"t_phys": self.t_phys, "duration": self.duration, "murf": {
            "length": self.murf.length, "dx": self.murf.dx, "dt": self.murf.dt, "fast_model": self.murf.fast_model,
            "slow_model": self.murf.slow_model, "options": self.murf.options, "adaptive": self.murf.adaptive},
            "material": {"c1": mat.c1, "c2": mat.c2, "sigma_active": mat.sigma_active,
                         "sigma_passive": mat.sigma_passive, "lambda_ofl": mat.lambda_ofl},
            "attachments": self.attachments,
            "mode": self.trains.mode, "seed": self.trains.seed, "drive": self.trains.drive.describe(),
            "units": len(self.pool.slow), "tol": self.tol, "structure": self._structure_settings()}

    def _structure_settings(self) -> dict:
        """What the structure was built from (its configuration tables) and a checksum of what was built
        (mesh, fibres' grid points, the units' fibres and types), so that a checkpoint of another muscle is
        refused on resume even where two configurations build different muscles from equal tables."""
        if getattr(self, "_structure_cache", None) is not None:  # built once: its hash need not be made again
            return self._structure_cache
        from ..io import array_digest

        s = self.structure
        digest = array_digest({"nodes": s.muscle.mesh.nodes, "elements": s.muscle.mesh.elements,
                               "grid_points": s.fibres.x, "offsets": s.fibres.offsets,
                               "fibre_unit": s.units.fibre_unit, "slow": s.units.slow})
        config = s.config.describe() if hasattr(s.config, "describe") else {}
        self._structure_cache = {**json.loads(json.dumps(config, default=str)), "sha256": digest}
        return self._structure_cache

    def run(self, checkpoint: str | os.PathLike | None = None, resume: bool = False, progress: bool = False,
            keep_fields: bool = False, each_ms=None, branch_from=None) -> MuscleResult:
        """The coupled run.  ``each_ms(t, u, p, A2_gauss, A2_points, F)`` is called after every mechanics
        solve (e.g. to write a ParaView series); ``checkpoint`` is a folder for the checkpoint.

        ``branch_from``: a run folder whose checkpoint (at t_k) this run starts from, when the two runs
        differ only in their drive table's rows from t_k on and in their duration (one protocol's
        continuations, e.g. the candidates of :func:`.study.design_fes`)."""
        n_int = int(round(self.duration / self.t_phys))
        mech = self.mechanics
        u = np.zeros((mech.mesh.n_nodes, 3))
        p = np.zeros(mech.mesh.n_pressure)
        rows, k0 = [], 0
        if self.rank != 0:
            return self._run_worker(n_int, resume)
        if checkpoint is not None:  # what a killed checkpoint write left (atomic_write's temporary files)
            for part in Path(checkpoint).glob(f".{self._checkpoint_path(checkpoint).name}.*.part"):
                part.unlink(missing_ok=True)
        if resume:
            if checkpoint is None or not self._checkpoint_path(checkpoint).exists():
                raise ValueError(f"--resume: no checkpoint in {checkpoint}")
            k0, u, p, rows = self._load_checkpoint(checkpoint)
        elif branch_from is not None:
            if isinstance(self.pool, MpiMurfPool):
                raise ValueError("branching from a checkpoint is not available with MPI ranks")
            if not self._checkpoint_path(branch_from).exists():
                raise ValueError(f"branch: no checkpoint in {branch_from}")
            k0, u, p, rows = self._load_checkpoint(branch_from, branch=True)
        if isinstance(self.pool, MpiMurfPool):
            self.pool.comm.bcast((k0, self.trains.state() if resume else None), root=0)
            self.pool.share(self.pool.states)
        timing = {"murfs_wall": 0.0, "mapping": 0.0, "mechanics": 0.0, "newton_iterations": 0}
        fields_out = None
        reporter = Progress("whole muscle", n_int * self.t_phys, "ms", enabled=progress, start=k0 * self.t_phys)
        try:
            for k in range(k0, n_int):
                t0, t1 = k * self.t_phys, (k + 1) * self.t_phys
                self.trains.advance(t0, t1)  # appends this interval's spikes to trains.spikes
                c = time.perf_counter()
                report = (lambda i, n: reporter.update(t0, f"interval {k + 1}/{n_int}: MURFs {i}/{n}")
                          ) if progress else None
                A1, A2 = self.pool.advance(t0, t1, [np.asarray(s) for s in self.trains.spikes], report)
                timing["murfs_wall"] += time.perf_counter() - c
                A1, A2 = self._normalised(A1, A2)
                for j in range(A1.shape[1]):
                    c = time.perf_counter()
                    g1 = self.map.gauss_points(A1[:, j])
                    g2 = self.map.gauss_points(A2[:, j])
                    pts2 = self.map.grid_points(A2[:, j])
                    timing["mapping"] += time.perf_counter() - c
                    c = time.perf_counter()
                    mech.set_activation(g1, g2)
                    sol = mech.solve(self.fixed, u0=u, p0=p, load_steps=1, tol=self.tol, activation_ramp=False)
                    u, p = sol.u, sol.p
                    F = mech.reaction_force(u, p, self.distal)
                    timing["mechanics"] += time.perf_counter() - c
                    timing["newton_iterations"] += sol.stats["newton_iterations"]
                    pts1 = self.map.grid_points(A1[:, j])
                    fa = float(fibre_stress(self.material, 1.0, pts1, pts2)[0] @ self._point_proj)
                    rows.append([t0 + j + 1.0, *map(float, F), fa])
                    if each_ms is not None:
                        each_ms(t0 + j + 1.0, u, p, g2, pts2, F)
                    reporter.update(t0 + j + 1.0, f"interval {k + 1}/{n_int}: mechanics {j + 1}/{A1.shape[1]} ms, "
                                    f"|F| = {np.linalg.norm(F):.4g} N")
                if hasattr(self.trains.drive, "update"):  # closed loop: the next interval's E from this force
                    self.trains.drive.update(t1, float(np.linalg.norm(F)), self.t_phys)
                    if isinstance(self.pool, MpiMurfPool):
                        self.pool.comm.bcast(self.trains.drive.state(), root=0)
                if keep_fields:
                    fields_out = (u.copy(), g2.copy())
                if checkpoint is not None:
                    self._save_checkpoint(checkpoint, k + 1, u, p, rows)
            reporter.close()
        finally:
            self.pool.close()
            reporter.close(ok=False)  # a failed or interrupted run: says where it stopped (no-op after close())
        timing["murfs_cpu"] = self.pool.cpu_seconds
        if getattr(self.pool, "counts", None) is not None and not isinstance(self.pool, MpiMurfPool):
            timing["murf_intervals"] = dict(self.pool.counts)
        arr = np.array(rows, dtype=float).reshape(-1, 5)
        return MuscleResult(t=arr[:, 0], force=arr[:, 1:4], fibre_sum=arr[:, 4],
                            spikes=[list(s) for s in self.trains.spikes], slow=self.pool.slow.copy(),
                            timings=timing, settings=self.settings(), beyond_murf=self.map.murf.beyond,
                            u=fields_out[0] if fields_out else None, A2_gauss=fields_out[1] if fields_out else None)


# Mooney-Rivlin constants (MPa) of passive skeletal muscle: see docs/whole_muscle.md for the source
DEFAULT_C1 = 1.65e-3
DEFAULT_C2 = 3.35e-3
