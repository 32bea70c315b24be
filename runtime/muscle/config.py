"""The muscle-structure configuration file (TOML): the thesis' ``.ipgrid`` skeletal inputs, readable.

    [mesh]
    generator = "tibialis_anterior"        # or: file = "my_muscle.vtu" (27-node hexahedra)
    # generator parameters (TAParameters, mm and degrees), e.g. superficial_pennation = 10.0
    # for a file: labels = "compartment"   (cell data naming each element's compartment)
    #             proximal = "zmax", distal = "zmin"   (the faces to fix: nodes at a coordinate's extreme)

    [[compartments]]                       # optional for the generator (it defines its own)
    name = "superficial"
    elements = [0, 1, 2, 3]                # or: label = 0
    seed_elements = [0, 1, 2, 3]           # optional: default, the elements whose seed face is on the boundary
    fibre_xi = 1                           # 1, 2 or 3
    seed_face = 0                          # 0 or 1

    [fibres]
    diameter_um = 2000.0                   # D_fibre
    gp_spacing_mm = 6.25                   # GP_spacing
    tolerance = 0.01                       # ErrTol / GP_spacing
    seeding = "arc_length"                 # or "xi" (the thesis: evenly spaced in xi)

    [motor_units]
    count = 10
    ratio = 10.0                           # MU_ratio
    slow_percent = 70.0
    territory_density = 0.01               # rho_MUT, fibres per mm^2
    seed = 1                               # random numbers: same seed, same assignment
    method = "balanced"                    # or "thesis" (steps 1-6 literally)

    [motor_units.slow_weighting]           # and [motor_units.fast_weighting]
    percent = 100.0                        # of that type's fibres, by whole units
    centre = "proximal"                    # "proximal", "distal", "centre" or [x, y, z] in mm
    wtfn = 1.0

Every value is checked; a bad one raises :class:`ConfigError` naming the file, the table and key.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .fibres import FibreGrowthError, Fibres, grow_fibres
from ..errors import ConfigError  # noqa: F401 - importable from here too
from ..fem import read_mesh
from .geometry import (Compartment, MuscleMesh, TAParameters, boundary_seed_elements, muscle_from_file,
                       tibialis_anterior_mesh)
from .motor_units import MotorUnits, Weighting, assign_motor_units, motor_unit_sizes, slow_unit_count


def read_toml(path) -> tuple[str, dict]:
    """(text, parsed tables) of a configuration file, or a ConfigError naming it."""
    from ..io import regular_file

    path = Path(path)
    try:
        text = regular_file(path, "configuration").read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a TOML text file (byte {exc.start} is not UTF-8)") from None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return text, _toml().loads(text)
    except Exception as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def _toml():
    from myoforge._toml import tomllib

    return tomllib


@dataclass
class MuscleConfig:
    mesh: dict = field(default_factory=lambda: {"generator": "tibialis_anterior"})
    compartments: list = field(default_factory=list)
    diameter_um: float = 2000.0
    gp_spacing_mm: float = 6.25
    tolerance: float = 0.01
    seeding: str = "arc_length"
    count: int = 10
    ratio: float = 10.0
    slow_percent: float = 70.0
    territory_density: float = 0.01
    seed: int = 1
    method: str = "balanced"
    slow_weighting: dict = field(default_factory=dict)
    fast_weighting: dict = field(default_factory=dict)
    source: str = "<defaults>"
    base: Path = field(default_factory=Path.cwd)

    @classmethod
    def from_toml(cls, path) -> "MuscleConfig":
        path = Path(path)
        _, data = read_toml(path)
        return cls.from_dict(data, source=str(path), base=path.parent)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>", base=None) -> "MuscleConfig":
        def err(where, msg):
            return ConfigError(f"{source}: {where}: {msg}")

        known = {"mesh", "compartments", "fibres", "motor_units"}
        data = {k: v for k, v in data.items() if k not in ("activation", "protocol", "mechanics", "murf")}
        for k in data:
            if k not in known:
                raise err(f"[{k}]", f"unknown table; expected one of {sorted(known)}")
        for table in ("mesh", "fibres", "motor_units"):
            if table in data and not isinstance(data[table], dict):
                raise err(f"[{table}]", f"must be a table ([{table}] with keys under it), got {data[table]!r}")
        cfg = cls(source=source, base=Path(base) if base is not None else Path.cwd())
        mesh = dict(data.get("mesh", {"generator": "tibialis_anterior"}))
        if not isinstance(mesh, dict):
            raise err("[mesh]", "must be a table")
        if ("generator" in mesh) == ("file" in mesh):
            raise err("[mesh]", 'give exactly one of generator = "tibialis_anterior" or file = "path"')
        if "generator" in mesh:
            if mesh["generator"] != "tibialis_anterior":
                raise err("[mesh] generator", f"unknown generator {mesh['generator']!r}; known: 'tibialis_anterior'")
            names = {f.name for f in fields(TAParameters)}
            for k in mesh:
                if k != "generator" and k not in names:
                    raise err(f"[mesh] {k}", f"not a generator parameter; known: {sorted(names)}")
        else:
            for k in mesh:
                if k not in ("file", "labels", "proximal", "distal"):
                    raise err(f"[mesh] {k}", "unknown key for a mesh file; known: file, labels, proximal, distal")
        cfg.mesh = mesh
        comps = data.get("compartments", [])
        if not isinstance(comps, list) or not all(isinstance(c, dict) for c in comps):
            raise err("[[compartments]]", "must be an array of tables")
        for i, c in enumerate(comps):
            where = f"[[compartments]] #{i + 1}"
            for k in c:
                if k not in ("name", "elements", "label", "seed_elements", "fibre_xi", "seed_face"):
                    raise err(f"{where} {k}", "unknown key")
            if ("elements" in c) == ("label" in c):
                raise err(where, "give exactly one of elements = [...] or label = value")
            for key in ("elements", "seed_elements"):
                v = c.get(key)
                if v is not None and not (isinstance(v, list) and
                                          all(isinstance(e, int) and not isinstance(e, bool) for e in v)):
                    raise err(f"{where} {key}", f"must be a list of element indices (integers), got {v!r}")
            if c.get("fibre_xi", 1) not in (1, 2, 3):
                raise err(f"{where} fibre_xi", f"must be 1, 2 or 3, got {c.get('fibre_xi')!r}")
            if c.get("seed_face", 0) not in (0, 1):
                raise err(f"{where} seed_face", f"must be 0 or 1, got {c.get('seed_face')!r}")
        cfg.compartments = comps
        fib = data.get("fibres", {})
        for k, v in fib.items():
            if k not in ("diameter_um", "gp_spacing_mm", "tolerance", "seeding"):
                raise err(f"[fibres] {k}", "unknown key; known: diameter_um, gp_spacing_mm, tolerance, seeding")
            if k == "seeding":
                if v not in ("arc_length", "xi"):
                    raise err("[fibres] seeding", f"must be 'arc_length' or 'xi', got {v!r}")
                cfg.seeding = v
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise err(f"[fibres] {k}", f"must be a number, got {v!r}")
        cfg.diameter_um = float(fib.get("diameter_um", cfg.diameter_um))
        cfg.gp_spacing_mm = float(fib.get("gp_spacing_mm", cfg.gp_spacing_mm))
        cfg.tolerance = float(fib.get("tolerance", cfg.tolerance))
        if not cfg.diameter_um > 0:
            raise err("[fibres] diameter_um", f"must be > 0, got {cfg.diameter_um!r}")
        if not cfg.gp_spacing_mm > 0:
            raise err("[fibres] gp_spacing_mm", f"must be > 0, got {cfg.gp_spacing_mm!r}")
        if not 0 < cfg.tolerance < 0.5:
            raise err("[fibres] tolerance", f"must lie in (0, 0.5) (a fraction of gp_spacing_mm), got {cfg.tolerance!r}")
        mu = dict(data.get("motor_units", {}))
        known_mu = {"count", "ratio", "slow_percent", "territory_density", "seed", "method",
                    "slow_weighting", "fast_weighting"}
        for k in mu:
            if k not in known_mu:
                raise err(f"[motor_units] {k}", f"unknown key; known: {sorted(known_mu)}")
        for k in ("count", "seed"):
            if k in mu and (not isinstance(mu[k], int) or isinstance(mu[k], bool)):
                raise err(f"[motor_units] {k}", f"must be an integer, got {mu[k]!r}")
        for k in ("ratio", "slow_percent", "territory_density"):
            if k in mu and (not isinstance(mu[k], (int, float)) or isinstance(mu[k], bool) or not math.isfinite(mu[k])):
                raise err(f"[motor_units] {k}", f"must be a number, got {mu[k]!r}")
        cfg.count = int(mu.get("count", cfg.count))
        cfg.ratio = float(mu.get("ratio", cfg.ratio))
        cfg.slow_percent = float(mu.get("slow_percent", cfg.slow_percent))
        cfg.territory_density = float(mu.get("territory_density", cfg.territory_density))
        cfg.seed = int(mu.get("seed", cfg.seed))
        cfg.method = mu.get("method", cfg.method)
        if cfg.count < 1:
            raise err("[motor_units] count", f"must be >= 1, got {cfg.count}")
        if cfg.seed < 0:
            raise err("[motor_units] seed", f"must be >= 0 (a seed of NumPy's random numbers), got {cfg.seed}")
        if not cfg.ratio >= 1:
            raise err("[motor_units] ratio", f"must be >= 1 (largest over smallest unit), got {cfg.ratio!r}")
        if not 0 <= cfg.slow_percent <= 100:
            raise err("[motor_units] slow_percent", f"must lie in [0, 100], got {cfg.slow_percent!r}")
        if not cfg.territory_density > 0:
            raise err("[motor_units] territory_density", f"must be > 0 fibres/mm^2, got {cfg.territory_density!r}")
        if cfg.method not in ("balanced", "thesis"):
            raise err("[motor_units] method", f"must be 'balanced' or 'thesis', got {cfg.method!r}")
        for kind in ("slow_weighting", "fast_weighting"):
            w = mu.get(kind, {})
            where = f"[motor_units.{kind}]"
            if not isinstance(w, dict):
                raise err(where, "must be a table")
            for k in w:
                if k not in ("percent", "centre", "wtfn"):
                    raise err(f"{where} {k}", "unknown key; known: percent, centre, wtfn")
            pct = w.get("percent", 0.0)
            if not isinstance(pct, (int, float)) or isinstance(pct, bool) or not 0 <= pct <= 100:
                raise err(f"{where} percent", f"must lie in [0, 100], got {pct!r}")
            wt = w.get("wtfn", 1.0)
            if not isinstance(wt, (int, float)) or isinstance(wt, bool) or not wt > 0:
                raise err(f"{where} wtfn", f"must be > 0, got {wt!r}")
            c = w.get("centre")
            if pct > 0 and c is None:
                raise err(f"{where} centre", 'a weighting needs a centre: "proximal", "distal", "centre" or [x, y, z]')
            if c is not None and not (c in ("proximal", "distal", "centre") or
                                      (isinstance(c, list) and len(c) == 3 and
                                       all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                           for v in c))):
                raise err(f"{where} centre", f'must be "proximal", "distal", "centre" or [x, y, z], got {c!r}')
            setattr(cfg, kind, dict(w))
        return cfg

    def describe(self) -> dict:
        """The resolved structure settings as JSON-able tables ([mesh], [fibres], [motor_units], compartments),
        defaults filled in; a mesh file by its contents' SHA-256 as well as its path."""
        import hashlib

        mesh = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.mesh.items()}
        if "file" in mesh:
            try:
                mesh["file_sha256"] = hashlib.sha256(Path(mesh["file"]).read_bytes()).hexdigest()
            except OSError:
                pass
            mesh["file"] = str(mesh["file"])
        units = {f.name: getattr(self, f.name) for f in fields(self)
                 if f.name in ("count", "ratio", "slow_percent", "territory_density", "seed", "method",
                               "slow_weighting", "fast_weighting")}
        return {"mesh": mesh, "compartments": list(self.compartments),
                "fibres": {"diameter_um": self.diameter_um, "gp_spacing_mm": self.gp_spacing_mm,
                           "tolerance": self.tolerance, "seeding": self.seeding},
                "motor_units": units}

    # -- building ------------------------------------------------------------------------------

    def _err(self, where, msg):
        return ConfigError(f"{self.source}: {where}: {msg}")

    def build_mesh(self) -> MuscleMesh:
        m = self.mesh
        if "generator" in m:
            params = {k: (tuple(v) if isinstance(v, list) else v) for k, v in m.items() if k != "generator"}
            try:
                mm = tibialis_anterior_mesh(TAParameters(**params))
            except (TypeError, ValueError) as exc:
                raise self._err("[mesh]", str(exc)) from None
            if not self.compartments:
                return mm
            mesh = mm.mesh
        else:
            path = Path(m["file"])
            if not path.is_absolute():
                path = self.base / path
            if not path.exists():
                raise self._err("[mesh] file", f"{path} does not exist")
            labels = m.get("labels", "compartment")
            need_labels = not self.compartments or any("label" in c for c in self.compartments)
            try:
                if need_labels:
                    mm = muscle_from_file(path, labels=labels)
                else:
                    mm = MuscleMesh(read_mesh(path), [], source=str(path))
            except ValueError as exc:
                raise self._err("[mesh] file", str(exc)) from None
            mesh = mm.mesh
            for name in ("proximal", "distal"):
                spec = m.get(name)
                if spec is None:
                    continue
                if not (isinstance(spec, str) and len(spec) == 4 and spec[0] in "xyz" and spec[1:] in ("min", "max")):
                    raise self._err(f"[mesh] {name}", f'must be one of "xmin", "xmax", "ymin", ..., "zmax"; got {spec!r}')
                col = mesh.nodes[:, "xyz".index(spec[0])]
                ext = col.min() if spec[1:] == "min" else col.max()
                tol = 1e-6 * max(1.0, float(np.ptp(mesh.nodes)))
                setattr(mm, f"{name}_nodes", np.nonzero(np.abs(col - ext) <= tol)[0])
        if self.compartments:
            ne = len(mesh.elements)
            comps, used = [], {}
            for i, c in enumerate(self.compartments):
                where = f"[[compartments]] #{i + 1}"
                name = str(c.get("name", f"compartment {i + 1}"))
                if "label" in c:
                    if mesh.labels is None:
                        raise self._err(f"{where} label", "the mesh has no element labels")
                    els = np.nonzero(mesh.labels == c["label"])[0]
                    if not len(els):
                        raise self._err(f"{where} label", f"no element has label {c['label']!r}")
                else:
                    els = np.asarray(c["elements"])
                    if els.ndim != 1 or not len(els) or not np.issubdtype(els.dtype, np.integer):
                        raise self._err(f"{where} elements", "must be a non-empty list of element indices")
                    bad = els[(els < 0) | (els >= ne)]
                    if len(bad):
                        raise self._err(f"{where} elements", f"element {int(bad[0])} does not exist (the mesh has {ne})")
                for e in els:
                    if int(e) in used:
                        raise self._err(f"{where} elements", f"element {int(e)} is already in compartment {used[int(e)]!r}")
                    used[int(e)] = name
                seeds = np.asarray(c.get("seed_elements", []), dtype=np.int64)
                comp = Compartment(name, els.astype(np.int64), seeds, int(c.get("fibre_xi", 1)), int(c.get("seed_face", 0)))
                if len(seeds):
                    outside = [int(s) for s in seeds if int(s) not in set(els.tolist())]
                    if outside:
                        raise self._err(f"{where} seed_elements", f"element {outside[0]} is not in compartment {name!r}")
                comps.append(comp)
            mm.compartments = comps
            for i, comp in enumerate(comps):
                if not len(comp.seed_elements):
                    comp.seed_elements = boundary_seed_elements(mm, comp)
                    if not len(comp.seed_elements):
                        raise self._err(f"[[compartments]] #{i + 1}", "no element has its seed face on the "
                                        "compartment's boundary")
        return mm

    def weighting(self, kind: str, mm: MuscleMesh) -> Weighting:
        w = getattr(self, kind)
        c = w.get("centre")
        if isinstance(c, str):
            nodes = {"proximal": mm.proximal_nodes, "distal": mm.distal_nodes}.get(c)
            if c == "centre":
                centre = mm.mesh.nodes.mean(axis=0)
            elif nodes is None or not len(nodes):
                raise self._err(f"[motor_units.{kind}] centre", f"the mesh has no {c} face; give [x, y, z]")
            else:
                centre = mm.centroid(nodes)
        elif c is not None:
            centre = np.asarray(c, dtype=float)
        else:
            centre = None
        return Weighting(float(w.get("percent", 0.0)), centre, float(w.get("wtfn", 1.0)))


@dataclass
class MuscleStructure:
    config: MuscleConfig
    muscle: MuscleMesh
    fibres: Fibres
    units: MotorUnits
    timings: dict


MAX_GRID_POINTS = 20_000_000  # about 1.5 GB of grid points and indices


def _check_mesh_and_size(cfg, mm: MuscleMesh):
    """Refuse an inverted mesh (as the mechanics would, but before any fibre is grown) and a fibre
    configuration whose grid points would not fit in memory (estimated from the mesh volume)."""
    from ..fem import element_volumes

    vol = element_volumes(mm.mesh)
    bad = np.flatnonzero(~(vol > 0))
    if bad.size:
        raise cfg._err("[mesh]", f"element(s) {', '.join(map(str, bad[:10]))} are inverted or degenerate (non-positive "
                       "Jacobian at a Gauss point): check the node order (27-node hexahedra, VTK order)")
    D, gp = cfg.diameter_um / 1000.0, cfg.gp_spacing_mm
    estimate = float(vol.sum()) / (D * D * gp)
    if estimate > MAX_GRID_POINTS:
        raise cfg._err("[fibres] gp_spacing_mm", f"about {estimate:.3g} mechanical grid points (mesh volume "
                       f"{vol.sum():.4g} mm^3 / (diameter^2 x gp_spacing)), more than {MAX_GRID_POINTS:.0e}: increase "
                       "gp_spacing_mm or diameter_um")


def build_muscle(config: MuscleConfig | str | Path) -> MuscleStructure:
    """Mesh, fibres, motor-unit sizes, types and territories from a configuration (or its path)."""
    cfg = config if isinstance(config, MuscleConfig) else MuscleConfig.from_toml(config)
    t0 = time.perf_counter()
    mm = cfg.build_mesh()
    _check_mesh_and_size(cfg, mm)
    t1 = time.perf_counter()
    try:
        fibres = grow_fibres(mm, cfg.diameter_um / 1000.0, cfg.gp_spacing_mm, cfg.tolerance, seeding=cfg.seeding)
    except FibreGrowthError as exc:
        raise cfg._err("fibres", str(exc)) from None
    t2 = time.perf_counter()
    if len(fibres) < cfg.count:
        raise cfg._err("[motor_units] count", f"{cfg.count} motor units but only {len(fibres)} fibres were grown "
                       f"(diameter {cfg.diameter_um} um); use fewer units or a smaller diameter")
    sizes = motor_unit_sizes(len(fibres), cfg.count, cfg.ratio, cfg.method)
    n_slow = slow_unit_count(sizes, cfg.slow_percent)
    units = assign_motor_units(fibres.centre, sizes, n_slow, cfg.territory_density,
                               cfg.weighting("slow_weighting", mm), cfg.weighting("fast_weighting", mm), cfg.seed)
    t3 = time.perf_counter()
    return MuscleStructure(cfg, mm, fibres, units, {"mesh": t1 - t0, "fibres": t2 - t1, "motor_units": t3 - t2,
                                                    "total": t3 - t0})
