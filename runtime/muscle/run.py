"""``myoforge simulate-muscle CONFIG.toml --out DIR``: the muscle configuration grows a simulation.

The muscle-structure TOML (:mod:`.config`) takes four more tables::

    [activation]
    mode = "physiological"     # or "fes" (inverse recruitment, eq. 4.23)
    RR = 30.0                  # Fuglevand et al. 1993 defaults (see activation.py)
    Ge = 1.0
    MFR_first = 8.0            # Hz; MFR_last for a minimum rate varying linearly over the pool
    PFR_first = 35.0
    PFRD = 10.0
    CV = 0.2
    seed = 1                   # firing-time jitter

    [protocol]
    duration_ms = 500.0
    t_phys_ms = 100.0          # MURF/mechanics interval (any whole number of ms: trains keep their history)
    drive = "step_ramp"        # "ramp" (continuous), "constant", "table"
    E_start = 0.0              # ramp and step_ramp: from E_start at 0 ms to E_end at duration_ms
    E_end = 1.0
    E = 0.8                    # constant
    frequency_hz = 20.0        # FES with a ramp or a constant drive
    table = [[0.0, 0.5, 20.0], [100.0, 0.6, 30.0]]   # rows of (time ms, E, frequency Hz)
    vtu_every_ms = 10.0        # ParaView series (series/muscle.pvd): every so many ms; 0: none
    # drive = "closed_loop": E from a PI controller on a target force, updated every t_phys_ms
    target = [[0.0, 0.0], [500.0, 8.0]]   # rows of (time ms, force N), linear in between
    Kp = 0.01                  # 1/N
    Ki = 0.1                   # 1/(N s); E_start is the controller's offset

    [mechanics]
    c1_MPa = 1.65e-3           # Mooney-Rivlin, Lee et al. via the review in docs/whole_muscle.md
    c2_MPa = 3.35e-3
    sigma_active_MPa = 0.3     # thesis 3.1.3
    sigma_passive_MPa = 0.3
    tol = 1e-8                 # Newton, relative to the problem's force scale; at most 1e-6
    attachments = "ends"       # the thesis: proximal and distal faces fixed; "aponeurosis": also the fibres'
                               # end faces (a rigid aponeurosis continuous with the tendon; force on both);
                               # "aponeurosis_and_origins": and their start faces (see docs/whole_muscle.md)

    [murf]
    length_mm = 32.0           # thesis 4.1
    dx_mm = 0.0625
    dt_ms = 0.01
    fast_model = "shorten_fast"   # a bundled model name, or a CellML file (relative to this file)
    slow_model = "shorten_slow"
    # fast_roles = { voltage = "membrane/V", stimulus = "membrane/i_stim", crossbridge_a1 = "xb/A_1",
    #                crossbridge_a2 = "xb/A_2" }   # a CellML file's roles (see docs/own_model.md)
    processes = 1              # worker processes for the MURFs
    adaptive = false           # true: multirate fibre steps at rest (Fibre.run(adaptive=True); several times
                               # faster, A_1/A_2 within 0.13 % of the fixed step's range; docs/fibre.md)
    stimulus_step = "diffusion" # the splitting step that gets each pulse: "diffusion" (the stimulated node
                               # converges in dt) or "reaction" (the thesis; docs/fibre.md)

Every value is checked (type, finite, range) and a bad one is refused with the file, the table and
key and the reason.
"""
from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .activation import (ClosedLoopDrive, ConstantDrive, FiringTrains, Ramp, Recruitment, StepRamp, TableDrive,
                         TargetTable)
from .config import ConfigError, MuscleConfig, build_muscle, read_toml

SIMULATION_TABLES = ("activation", "protocol", "mechanics", "murf")

_KEYS = {
    "activation": {"mode": str, "RR": float, "Ge": float, "MFR_first": float, "MFR_last": float, "PFR_first": float,
                   "PFRD": float, "CV": float, "seed": int},
    "protocol": {"duration_ms": float, "t_phys_ms": float, "drive": str, "E_start": float, "E_end": float,
                 "E": float, "frequency_hz": float, "table": list, "vtu_every_ms": float, "target": list,
                 "Kp": float, "Ki": float},
    "mechanics": {"c1_MPa": float, "c2_MPa": float, "sigma_active_MPa": float, "sigma_passive_MPa": float,
                  "tol": float, "attachments": str},
    "murf": {"length_mm": float, "dx_mm": float, "dt_ms": float, "fast_model": str, "slow_model": str,
             "fast_roles": dict, "slow_roles": dict, "processes": int, "adaptive": bool,
             "stimulus_step": str},
}


# Every default of the simulation tables, once: the configuration's readers ask SimulationConfig.value, and a
# test checks that the module docstring's example shows these values. (The Mooney-Rivlin constants' defaults
# are simulation.DEFAULT_C1/C2, the recruitment's are Recruitment's own.)
DEFAULTS = {
    "activation": {"mode": "physiological", "seed": 1},
    "protocol": {"duration_ms": 500.0, "t_phys_ms": 100.0, "drive": "step_ramp", "vtu_every_ms": 10.0,
                 "E_start": 0.0, "E_end": 1.0, "Kp": 0.01, "Ki": 0.1},
    "mechanics": {"tol": 1e-8, "attachments": "ends", "sigma_active_MPa": 0.3, "sigma_passive_MPa": 0.3},
    "murf": {"length_mm": 32.0, "dx_mm": 0.0625, "dt_ms": 0.01, "fast_model": "shorten_fast",
             "slow_model": "shorten_slow", "processes": 1, "adaptive": False, "stimulus_step": "diffusion"},
}


@dataclass
class SimulationConfig:
    activation: dict = field(default_factory=dict)
    protocol: dict = field(default_factory=dict)
    mechanics: dict = field(default_factory=dict)
    murf: dict = field(default_factory=dict)
    source: str = "<dict>"

    def value(self, table: str, key: str):
        """The configured value, else the default (DEFAULTS)."""
        return getattr(self, table).get(key, DEFAULTS[table][key])

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "SimulationConfig":
        def err(where, msg):
            return ConfigError(f"{source}: {where}: {msg}")

        cfg = cls(source=source)
        for table, keys in _KEYS.items():
            raw = data.get(table, {})
            if not isinstance(raw, dict):
                raise err(f"[{table}]", "must be a table")
            out = {}
            for k, v in raw.items():
                if k not in keys:
                    raise err(f"[{table}] {k}", f"unknown key; known: {', '.join(sorted(keys))}")
                kind = keys[k]
                if kind is float:
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        raise err(f"[{table}] {k}", f"must be a number, got {v!r}")
                    if not math.isfinite(v):
                        raise err(f"[{table}] {k}", f"must be finite, got {v!r}")
                    v = float(v)
                elif kind is int:
                    if isinstance(v, bool) or not isinstance(v, int):
                        raise err(f"[{table}] {k}", f"must be an integer, got {v!r}")
                elif not isinstance(v, kind):
                    raise err(f"[{table}] {k}", f"must be a {kind.__name__}, got {v!r}")
                out[k] = v
            setattr(cfg, table, out)
        a, p, m, f = cfg.activation, cfg.protocol, cfg.mechanics, cfg.murf
        if cfg.value("activation", "mode") not in ("physiological", "fes"):
            raise err("[activation] mode", f"must be 'physiological' or 'fes', got {a['mode']!r}")
        for key in ("RR", "Ge", "MFR_first", "MFR_last", "PFR_first"):
            if key in a and not a[key] > 0:
                raise err(f"[activation] {key}", f"must be > 0, got {a[key]!r}")
        if "seed" in a and a["seed"] < 0:
            raise err("[activation] seed", f"must be >= 0 (a seed of NumPy's random numbers), got {a['seed']!r}")
        if "CV" in a and not 0 <= a["CV"] < 1:
            raise err("[activation] CV", f"must lie in [0, 1), got {a['CV']!r}")
        for key in ("duration_ms", "t_phys_ms"):
            if key in p and not p[key] > 0:
                raise err(f"[protocol] {key}", f"must be > 0, got {p[key]!r}")
        duration, t_phys = cfg.value("protocol", "duration_ms"), cfg.value("protocol", "t_phys_ms")
        if abs(t_phys - round(t_phys)) > 1e-9 or abs(duration / t_phys - round(duration / t_phys)) > 1e-9:
            raise err("[protocol] t_phys_ms", f"must be a whole number of ms that divides duration_ms ({duration:g}), "
                      f"got {t_phys:g}")
        if duration / 1.0 > 200000:
            raise err("[protocol] duration_ms", f"{duration:g} ms is more than 200 s of mechanics solves")
        drive = cfg.value("protocol", "drive")
        if drive not in ("step_ramp", "ramp", "constant", "table", "closed_loop"):
            raise err("[protocol] drive", f"must be step_ramp, ramp, constant, table or closed_loop, got {drive!r}")
        if drive == "closed_loop":
            rows = p.get("target")
            if not rows or not all(isinstance(r, list) and len(r) == 2 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r)
                    for r in rows):
                raise err("[protocol] target", "closed_loop needs target = rows of [time ms, force N]")
            if any(b[0] <= a[0] for a, b in zip(rows, rows[1:])):
                raise err("[protocol] target", "row times must increase")
            if a.get("mode") == "fes":
                raise err("[protocol] drive", "closed_loop drives physiological recruitment (mode = \"physiological\")")
        for key in ("Kp", "Ki"):
            if key in p and not p[key] >= 0:
                raise err(f"[protocol] {key}", f"must be >= 0, got {p[key]!r}")
        for key in ("E_start", "E_end", "E"):
            if key in p and not 0 <= p[key] <= 1.5:
                raise err(f"[protocol] {key}", f"a normalised drive must lie in [0, 1.5], got {p[key]!r}")
        if drive == "constant" and "E" not in p:
            raise err("[protocol] E", "drive = \"constant\" needs E")
        if drive == "table":
            rows = p.get("table")
            if not rows or not all(isinstance(r, list) and len(r) in (2, 3) and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r)
                    for r in rows):
                raise err("[protocol] table", "must be rows of [time ms, E] or [time ms, E, frequency Hz] numbers")
            if len({len(r) for r in rows}) != 1:
                raise err("[protocol] table", "every row needs the same number of columns")
            times = [r[0] for r in rows]
            if any(b <= a for a, b in zip(times, times[1:])):
                raise err("[protocol] table", "row times must increase")
            if any(len(r) == 3 and not r[2] > 0 for r in rows):
                raise err("[protocol] table", "frequencies must be > 0")
        if "vtu_every_ms" in p and not (p["vtu_every_ms"] >= 0 and p["vtu_every_ms"] == round(p["vtu_every_ms"])):
            raise err("[protocol] vtu_every_ms", f"must be a whole number of ms >= 0, got {p['vtu_every_ms']!r}")
        if "frequency_hz" in p and not 0 < p["frequency_hz"] <= 1000:
            raise err("[protocol] frequency_hz", f"must lie in (0, 1000], got {p['frequency_hz']!r}")
        if a.get("mode") == "fes" and drive != "table" and "frequency_hz" not in p:
            raise err("[protocol] frequency_hz", "FES (mode = \"fes\") needs a stimulation frequency "
                      "(frequency_hz, or a table with a frequency column)")
        if a.get("mode") == "fes" and drive == "table" and len(p["table"][0]) != 3:
            raise err("[protocol] table", "FES needs a frequency column: rows of [time ms, E, frequency Hz]")
        if "stimulus_step" in f and f["stimulus_step"] not in ("reaction", "diffusion"):
            raise err("[murf] stimulus_step", f"must be reaction or diffusion, got {f['stimulus_step']!r}")
        if cfg.value("mechanics", "attachments") not in ("ends", "aponeurosis", "aponeurosis_and_origins"):
            raise err("[mechanics] attachments", "must be ends, aponeurosis or aponeurosis_and_origins, got "
                      f"{m['attachments']!r}")
        for key in ("c1_MPa", "c2_MPa", "sigma_active_MPa", "sigma_passive_MPa", "tol"):
            if key in m and not m[key] > 0:
                raise err(f"[mechanics] {key}", f"must be > 0, got {m[key]!r}")
        from ..mechanics import MAX_TOL

        if m.get("tol", 0.0) > MAX_TOL:
            raise err("[mechanics] tol", f"must be at most {MAX_TOL:g} (Newton's tolerance relative to the problem's "
                      f"force scale; a looser one leaves the mechanics unsolved), got {m['tol']!r}")
        for key in ("length_mm", "dx_mm", "dt_ms"):
            if key in f and not f[key] > 0:
                raise err(f"[murf] {key}", f"must be > 0, got {f[key]!r}")
        if "dt_ms" in f:
            from ..fibre import check_step_count

            try:
                check_step_count(duration, f["dt_ms"], int(cfg.value("murf", "length_mm") / cfg.value("murf", "dx_mm")) + 1,
                                 "dt_ms")
            except ValueError as exc:
                raise err("[murf] dt_ms", str(exc)) from None
        if cfg.value("murf", "length_mm") / cfg.value("murf", "dx_mm") > 100000:
            raise err("[murf] dx_mm", "more than 100000 MURF nodes: increase dx_mm")
        if "processes" in f and not f["processes"] >= 1:
            raise err("[murf] processes", f"must be >= 1, got {f['processes']!r}")
        from ..kernels import bundled_names

        for key in ("fast_model", "slow_model"):
            if key not in f or f[key] in bundled_names():
                if f"{key[:4]}_roles" in f:
                    raise err(f"[murf] {key[:4]}_roles", "roles are for a CellML file; the bundled model "
                              f"{f.get(key, 'shorten_' + key[:4])!r} declares its own")
                continue
            if not f[key].endswith(".cellml"):
                raise err(f"[murf] {key}", f"no bundled model {f[key]!r} (bundled: {', '.join(bundled_names())}); "
                          "a CellML file must end in .cellml")
            path = Path(f[key]) if Path(f[key]).is_absolute() or source == "<dict>" else \
                Path(source).parent / f[key]
            if not path.is_file():
                raise err(f"[murf] {key}", f"CellML file not found: {path}")
            f[key] = str(path)
        for key in ("fast_roles", "slow_roles"):
            for role, name in f.get(key, {}).items():
                if not isinstance(name, str) or "/" not in name:
                    raise err(f"[murf] {key}", f"role {role} must name \"component/variable\", got {name!r}")
        return cfg

    # -- the objects the run needs ------------------------------------------------------------------------
    def duration(self) -> float:
        return self.value("protocol", "duration_ms")

    def t_phys(self) -> float:
        return self.value("protocol", "t_phys_ms")

    def drive(self):
        p = self.protocol
        kind = self.value("protocol", "drive")
        hz = p.get("frequency_hz")
        if kind == "constant":
            return ConstantDrive(p["E"], hz)
        if kind == "closed_loop":
            rows = np.asarray(p["target"], dtype=float)
            return ClosedLoopDrive(TargetTable(rows[:, 0], rows[:, 1]), Kp=self.value("protocol", "Kp"),
                                   Ki=self.value("protocol", "Ki"), E_start=self.value("protocol", "E_start"))
        if kind == "table":
            rows = np.asarray(p["table"], dtype=float)
            return TableDrive(rows[:, 0], rows[:, 1], rows[:, 2] if rows.shape[1] == 3 else None)
        ramp = Ramp(self.value("protocol", "E_start"), self.value("protocol", "E_end"), 0.0, self.duration(), hz)
        return ramp if kind == "ramp" else StepRamp(ramp, self.t_phys())

    def trains(self, n_units: int) -> FiringTrains:
        a = dict(self.activation)
        mode, seed = self.value("activation", "mode"), self.value("activation", "seed")
        a.pop("mode", None)
        a.pop("seed", None)
        if "MFR_first" in a and "MFR_last" not in a:
            a["MFR_last"] = a["MFR_first"]
        try:
            rec = Recruitment(n_units, **a)
        except ValueError as exc:
            raise ConfigError(f"{self.source}: [activation]: {exc}") from None
        return FiringTrains(rec, self.drive(), mode=mode, seed=seed)

    def murf_settings(self):
        from .simulation import MurfSettings

        from ..kernels import compile_in_child

        f = self.murf
        models = {}
        for kind in ("fast", "slow"):
            model = self.value("murf", f"{kind}_model")
            if model.endswith(".cellml"):  # compiled (through the cache) by the code generator, in a child
                model = compile_in_child(model, f.get(f"{kind}_roles"), where=f"{self.source}: [murf] {kind}_model",
                                         require_roles=("voltage", "stimulus", "crossbridge_a1", "crossbridge_a2"))
            models[kind] = model
        return MurfSettings(length=self.value("murf", "length_mm"), dx=self.value("murf", "dx_mm"),
                            dt=self.value("murf", "dt_ms"), fast_model=models["fast"], slow_model=models["slow"],
                            adaptive=self.value("murf", "adaptive"),
                            options={"stimulus_step": self.value("murf", "stimulus_step")})

    def material(self):
        from ..mechanics import MuscleMaterial
        from .simulation import DEFAULT_C1, DEFAULT_C2

        m = self.mechanics
        return MuscleMaterial(c1=m.get("c1_MPa", DEFAULT_C1), c2=m.get("c2_MPa", DEFAULT_C2), A2_max=1.0,
                              sigma_active=self.value("mechanics", "sigma_active_MPa"),
                              sigma_passive=self.value("mechanics", "sigma_passive_MPa"),
                              crossbridges_total=2.0)


class ParaViewSeries:
    """``series/muscle.pvd`` + VTU files every ``every`` ms, for ParaView (thesis Fig. 5.4): the deformed
    mesh (displacement, A_2 per element), the grid points (A_2) and the force vector (one point on the
    distal face's centroid)."""

    def __init__(self, folder, wm, fibres, every: float):
        self.folder, self.wm, self.fibres, self.every = Path(folder), wm, fibres, float(every)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.entries = []

    def __call__(self, t, u, p, g2, pts2, F):
        if abs(t / self.every - round(t / self.every)) > 1e-9:
            return
        from ..vtk import write_hex27, write_points

        mech = self.wm.mechanics
        m = mech.mesh
        w = mech.wdet / mech.wdet.sum(axis=1, keepdims=True)
        tag = f"{int(round(t)):06d}"
        mesh_file = self.folder / f"muscle_{tag}.vtu"
        write_hex27(mesh_file, m.nodes + u, m.elements, {"displacement": u}, {"A2_normalised": np.sum(w * g2, axis=1)})
        # the force vector, as a point on the distal face's centroid carrying it (ParaView: Glyph)
        centre = m.nodes[self.wm.distal].mean(axis=0, keepdims=True)
        write_points(self.folder / f"force_{tag}.vtu", centre, {"force_N": np.asarray(F, dtype=float).reshape(1, 3)})
        pts_file = self.folder / f"points_{tag}.vtu"
        write_points(pts_file, self.fibres.x, {"A2_normalised": np.asarray(pts2, dtype=float)})
        self.entries.append((t, mesh_file.name, pts_file.name))

    def finish(self) -> Path:
        from ..vtk import write_pvd

        # every file in the folder, so a resumed run lists the steps written before the interruption too
        datasets = []
        for f in sorted(self.folder.glob("muscle_*.vtu")):
            tag = f.stem.split("_")[1]
            datasets += [(int(tag), part, name)
                         for part, name in enumerate((f.name, f"points_{tag}.vtu", f"force_{tag}.vtu"))]
        return write_pvd(self.folder / "muscle.pvd", datasets)


def load_configuration(path):
    """(MuscleConfig, SimulationConfig, the text) from one TOML file."""
    path = Path(path)
    text, data = read_toml(path)
    structure = {k: v for k, v in data.items() if k not in SIMULATION_TABLES}
    return (MuscleConfig.from_dict(structure, source=str(path), base=path.parent),
            SimulationConfig.from_dict(data, source=str(path)), text)


def simulate_muscle(config, out_dir, resume: bool = False, progress: bool = False, processes: int | None = None,
                    mpi: bool = False, murf_cache=None, branch_from=None):
    """Run the configuration and write the run folder; returns (MuscleResult, {what: path}).

    ``mpi``: the MURFs over the MPI ranks of ``mpiexec -n N`` (mpi4py, ``pip install myoforge[mpi]``);
    rank 0 does the rest and writes the folder, the other ranks return (None, {}).
    ``murf_cache``: a folder of MURF intervals (:class:`.simulation.MurfCache`) shared between runs.
    ``branch_from``: a run folder to start from (:meth:`.simulation.WholeMuscle.run`)."""
    from ..io import atomic_write
    from .force import plot_force, write_force_csv
    from .simulation import WholeMuscle

    mcfg, scfg, text = load_configuration(config)
    rank = 0
    if mpi:
        try:
            from mpi4py import MPI
        except ImportError:
            raise ValueError("--mpi needs mpi4py and an MPI library: pip install 'myoforge[mpi]' "
                             "(mpi4py and the mpich wheel), then mpiexec -n N myoforge simulate-muscle ...") from None
        rank = MPI.COMM_WORLD.Get_rank()
    out = Path(out_dir)
    if rank == 0:
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out}: exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    structure = build_muscle(mcfg)
    t_structure = time.perf_counter() - t0
    wm = WholeMuscle(structure, scfg.trains(len(structure.units)), murf=scfg.murf_settings(),
                     material=scfg.material(), t_phys=scfg.t_phys(), duration=scfg.duration(),
                     processes=processes or scfg.value("murf", "processes"), tol=scfg.value("mechanics", "tol"),
                     mpi=mpi, attachments=scfg.value("mechanics", "attachments"), murf_cache=murf_cache)
    every = scfg.value("protocol", "vtu_every_ms")
    series = ParaViewSeries(out / "series", wm, structure.fibres, every) if rank == 0 and every > 0 else None
    t1 = time.perf_counter()
    result = wm.run(checkpoint=out, resume=resume, progress=progress and rank == 0, keep_fields=True,
                    each_ms=series, branch_from=branch_from)
    wall = time.perf_counter() - t1
    if result is None:  # an MPI rank other than 0
        return None, {}
    paths = {"force": write_force_csv(out / "force.csv", result.t, result.force, result.fibre_sum)}
    r2 = plot_force(out / "force.png", result.t, result.magnitude, result.spikes, result.slow,
                    title=f"{Path(config).name}: {len(result.slow)} motor units, {scfg.activation.get('mode', 'physiological')}")
    paths["plot"] = out / "force.png"
    atomic_write(out / "config.toml", lambda f: f.write(text), text=True)
    paths["config"] = out / "config.toml"
    mech_vtu = out / "muscle_final.vtu"
    wm.mechanics.set_activation(wm.mechanics.A1, result.A2_gauss)
    wm.mechanics.write_vtu(str(mech_vtu), result.u)
    paths["mesh"] = mech_vtu
    import myoforge

    info = {"myoforge": getattr(myoforge, "__version__", "?"), "python": platform.python_version(),
            "numpy": np.__version__, "seed": scfg.value("activation", "seed"), "settings": result.settings,
            "r2_poly6": r2, "peak_force_N": float(result.magnitude.max()),
            "final_force_N": float(result.magnitude[-1]), "grid_points_beyond_murf": result.beyond_murf,
            "grid_points": int(len(structure.fibres.x)), "fibres": int(len(structure.fibres)),
            "timings_s": {"structure": t_structure, "run_wall": wall, **result.timings}, "resumed": resume,
            "spikes_per_unit": [len(s) for s in result.spikes],
            "drive_history": getattr(wm.trains.drive, "history", None)}
    atomic_write(out / "run.json", lambda f: f.write(json.dumps(info, indent=2, default=float) + "\n"), text=True)
    paths["run"] = out / "run.json"
    if series is not None:
        paths["paraview"] = series.finish()
    return result, paths
