"""Studies of the whole muscle: one configuration, several runs that differ in one factor, over seeds.

An experiment file (TOML; the thesis' chapter-5 experiments are in ``docs/experiments/``)::

    [experiment]
    section = "5.2.3"
    title = "Number of motor units"
    base = "base.toml"             # the common muscle configuration (relative to this file)
    seeds = [1, 2, 3]              # [motor_units] seed: the muscle's random layout.  The recruitment's
                                   # seed ([activation] seed) stays the base's in every run, so the firing
                                   # trains, and the MURFs, are shared between runs of one unit count
    thesis = "what the thesis reports"

    [[runs]]
    label = "10 units"
    set = { "motor_units.count" = 10 }          # dotted keys into the base configuration
    unset = ["motor_units.slow_weighting"]      # tables or keys to remove (optional)

:func:`run_study` runs every (run, seed) into ``OUT/<label>/seed<k>/`` with
:func:`.run.simulate_muscle`, sharing one :class:`.simulation.MurfCache` folder (``OUT/../murf_cache`` by
default), so that runs with the same firing histories reuse each other's MURFs.  A finished run (its
``run.json`` written, for the same configuration) is not run again; an interrupted one resumes from its
checkpoint.  The measures of a force trace used to compare runs are here too.
"""
from __future__ import annotations

import copy
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ConfigError, read_toml
from .force import polyfit6, read_force_csv


# -- the experiment file -------------------------------------------------------------------------------

@dataclass
class StudyRun:
    label: str
    set: dict = field(default_factory=dict)
    unset: list = field(default_factory=list)

    @property
    def slug(self) -> str:
        return re.sub(r"[^A-Za-z0-9._-]+", "_", self.label).strip("_") or "run"


@dataclass
class Study:
    path: Path
    section: str
    title: str
    base: dict
    runs: list
    seeds: list
    thesis: str = ""
    extra: dict = field(default_factory=dict)  # any other [experiment] keys, for the report

    @property
    def slug(self) -> str:
        return self.path.stem

    def configuration(self, run: StudyRun, seed: int) -> dict:
        """The full configuration of one run with one muscle seed."""
        data = copy.deepcopy(self.base)
        for key in run.unset:
            _unset(data, key, where=f"{self.path}: [[runs]] {run.label!r} unset")
        for key, value in run.set.items():
            _set(data, key, value)
        _set(data, "motor_units.seed", int(seed))
        return data


def _set(data: dict, dotted: str, value) -> None:
    *tables, key = dotted.split(".")
    for t in tables:
        data = data.setdefault(t, {})
        if not isinstance(data, dict):
            raise ConfigError(f"{dotted}: {t} is not a table")
    data[key] = copy.deepcopy(value)


def _unset(data: dict, dotted: str, where: str) -> None:
    *tables, key = dotted.split(".")
    for t in tables:
        data = data.get(t)
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: no table {t!r} in {dotted!r}")
    if key not in data:
        raise ConfigError(f"{where}: no key {dotted!r} in the base configuration")
    del data[key]


def _absolute_paths(data: dict, folder: Path) -> None:
    """Files the configuration names, made absolute (the run's copy lives in another folder)."""
    mesh = data.get("mesh", {})
    if isinstance(mesh.get("file"), str) and not Path(mesh["file"]).is_absolute():
        mesh["file"] = str((folder / mesh["file"]).resolve())
    murf = data.get("murf", {})
    for key in ("fast_model", "slow_model"):
        v = murf.get(key)
        if isinstance(v, str) and v.endswith(".cellml") and not Path(v).is_absolute():
            murf[key] = str((folder / v).resolve())


def load_study(path) -> Study:
    path = Path(path)
    _, data = read_toml(path)
    exp = data.get("experiment")
    if not isinstance(exp, dict):
        raise ConfigError(f"{path}: needs an [experiment] table")
    for key in ("section", "title", "base"):
        if not isinstance(exp.get(key), str):
            raise ConfigError(f"{path}: [experiment] {key} must be a string")
    base_path = path.parent / exp["base"]
    _, base = read_toml(base_path)
    _absolute_paths(base, base_path.parent)
    seeds = exp.get("seeds", [base.get("motor_units", {}).get("seed", 1)])
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)):
        raise ConfigError(f"{path}: [experiment] seeds must be a list of integers")
    runs = []
    raw = data.get("runs")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{path}: needs [[runs]] tables")
    for i, r in enumerate(raw):
        if not isinstance(r, dict) or not isinstance(r.get("label"), str):
            raise ConfigError(f"{path}: [[runs]] number {i + 1} needs a label")
        unknown = set(r) - {"label", "set", "unset"}
        if unknown:
            raise ConfigError(f"{path}: [[runs]] {r['label']!r}: unknown keys {sorted(unknown)}")
        runs.append(StudyRun(r["label"], dict(r.get("set", {})), list(r.get("unset", []))))
    slugs = [r.slug for r in runs]
    if len(set(slugs)) != len(slugs):
        raise ConfigError(f"{path}: two runs have the same label (as a folder name): {slugs}")
    extra = {k: v for k, v in exp.items() if k not in ("section", "title", "base", "seeds", "thesis")}
    study = Study(path, exp["section"], exp["title"], base, runs, list(seeds), exp.get("thesis", ""), extra)
    # every run's configuration is checked now, before hours of simulation
    from .config import MuscleConfig
    from .run import SIMULATION_TABLES, SimulationConfig

    for run in runs:
        cfg = study.configuration(run, seeds[0])
        where = f"{path}: [[runs]] {run.label!r}"
        MuscleConfig.from_dict({k: v for k, v in cfg.items() if k not in SIMULATION_TABLES}, source=where)
        SimulationConfig.from_dict(cfg, source=where)
    return study


# -- TOML out (the run's configuration file) --------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"a configuration value must be finite, got {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def dump_toml(data: dict) -> str:
    """Tables of scalars, lists and at most one level of sub-tables (the configuration files' shape)."""
    lines = []

    def table(name, d):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        lines.append(f"[{name}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in subs.items():
            table(f"{name}.{k}", v)

    for name, d in data.items():
        if not isinstance(d, dict):
            raise ValueError(f"top-level {name!r} must be a table")
        table(name, d)
    return "\n".join(lines)


# -- running ----------------------------------------------------------------------------------------------

@dataclass
class RunRecord:
    label: str
    seed: int
    folder: Path
    t: np.ndarray
    force: np.ndarray        # |F|, N
    fibre_sum: np.ndarray
    info: dict               # run.json
    spikes: list | None = None
    slow: list | None = None


def _finished(folder: Path, text: str) -> bool:
    done = folder / "run.json"
    return done.exists() and (folder / "force.csv").exists() and (folder / "config.toml").exists() and \
        (folder / "config.toml").read_text() == text


def run_study(study: Study, out, murf_cache=None, processes: int | None = None, progress: bool = False,
              only=None, log=print) -> dict:
    """Run (or reuse) every run of ``study`` over its seeds; returns {label: {seed: RunRecord}}.

    ``only``: labels to run (the others are read if they exist, skipped if not)."""
    from .run import simulate_muscle

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(murf_cache) if murf_cache is not None else out.parent / "murf_cache"
    records = {}
    for run in study.runs:
        for seed in study.seeds:
            folder = out / run.slug / f"seed{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            text = dump_toml(study.configuration(run, seed))
            src = folder / "experiment_run.toml"
            if not _finished(folder, text):
                if only is not None and run.label not in only:
                    continue
                src.write_text(text)
                resume = (folder / "checkpoint.npz").exists()
                t0 = time.perf_counter()
                log(f"[{study.section}] {run.label}, seed {seed}: {'resuming' if resume else 'running'} -> {folder}")
                try:
                    simulate_muscle(src, folder, resume=resume, progress=progress, processes=processes,
                                    murf_cache=cache)
                except ValueError as exc:
                    if resume and "other settings" in str(exc):  # the configuration changed: start again
                        (folder / "checkpoint.npz").unlink()
                        simulate_muscle(src, folder, progress=progress, processes=processes, murf_cache=cache)
                    else:
                        raise
                log(f"[{study.section}] {run.label}, seed {seed}: done in {time.perf_counter() - t0:.0f} s")
            records.setdefault(run.label, {})[seed] = read_record(folder, run.label, seed)
    return records


def read_record(folder, label: str = "", seed: int = 0) -> RunRecord:
    folder = Path(folder)
    f = read_force_csv(folder / "force.csv")
    info = json.loads((folder / "run.json").read_text())
    return RunRecord(label, seed, folder, f["time_ms"], f["F_N"], f.get("fibre_sum_N"), info)


# -- measures of a force trace ------------------------------------------------------------------------------

def r_squared(t, y) -> float:
    """R^2 of the 6th-order fit (eqs. 5.1, 5.2)."""
    return polyfit6(t, y)[2]


def fitted(t, y) -> np.ndarray:
    return polyfit6(t, y)[1]


def inflection_times(t, y) -> list:
    """Times (ms) inside the run (5-95 % of it) where the 6th-order fit turns from convex to concave while
    rising: the middle of a sigmoid (slow, fast, slow)."""
    coef, _, _ = polyfit6(t, y)
    t = np.asarray(t, dtype=float)
    span = t[-1] - t[0]
    P = np.polynomial.polynomial
    d1, d2, d3 = (P.polyder(coef, k) for k in (1, 2, 3))
    out = []
    for r in P.polyroots(d2):
        if abs(r.imag) < 1e-9 and 0.05 < r.real < 0.95 and P.polyval(r.real, d1) > 0 and P.polyval(r.real, d3) < 0:
            out.append(float(t[0] + r.real * span))
    return sorted(out)


def fluctuation(t, y, window_ms: float = 50.0) -> float:
    """The ripple of a trace: RMS of its difference from its own moving average over ``window_ms``,
    relative to the trace's mean (a fatigue- and drive-independent measure of smoothness)."""
    y = np.asarray(y, dtype=float)
    if len(y) < 3:
        return float("nan")
    dt = float(np.median(np.diff(t)))
    n = max(1, int(round(window_ms / dt)))
    if len(y) <= n:
        return float("nan")
    kernel = np.ones(n) / n
    smooth = np.convolve(y, kernel, mode="valid")
    lo = (n - 1) // 2
    resid = y[lo:lo + len(smooth)] - smooth
    return float(np.sqrt(np.mean(resid ** 2)) / np.mean(np.abs(y)))


def onset_time(t, y, fraction: float = 0.02) -> float:
    """First time the force exceeds its starting value by ``fraction`` of its rise (peak - start)."""
    y = np.asarray(y, dtype=float)
    base = y[0]
    rise = y.max() - base
    if rise <= 0:
        return float("nan")
    above = np.nonzero(y > base + fraction * rise)[0]
    return float(np.asarray(t)[above[0]]) if len(above) else float("nan")


def relative_difference(a, b):
    """|a - b| / |b| pointwise (b the reference trace): (max, mean)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = np.abs(a - b) / np.maximum(np.abs(b), 1e-300)
    return float(d.max()), float(d.mean())


def mean_sd(values) -> tuple:
    v = np.asarray(list(values), dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")


# -- an FES protocol designed to follow a target force (beyond the thesis' 5.4) -----------------------------

def design_fes(base: dict, target_t, target_force, out, *, E_choices=(0.0, 0.5, 0.75, 1.0),
               hz_choices=(20.0, 35.0, 50.0), interval_ms: float = 100.0, murf_cache=None,
               processes: int | None = None, log=print) -> dict:
    """Choose (E, frequency) for each interval of an FES table so that the force follows a target trace.

    Greedy, interval by interval: with the rows chosen so far, every candidate (E, Hz) for the next
    interval is run from the chosen run's checkpoint at the interval's start (``branch_from``; the same
    state, bit for bit, as running it from t = 0) and the one whose force is nearest the target over that
    interval (RMS) is kept.  Forces
    and target are compared divided by the target's peak.  ``base``: the FES muscle's configuration
    (a dict, as :meth:`Study.configuration` gives); its [protocol] duration is the target's.  Each
    candidate is a run folder under ``out`` named by its table, so an interrupted design resumes.

    Returns {"table": rows, "t": times, "force": the chosen protocol's force, "rms": RMS difference over
    the run / target peak, "candidates": runs made}."""
    from .run import simulate_muscle

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(murf_cache) if murf_cache is not None else out / "murf_cache"
    target_t = np.asarray(target_t, dtype=float)
    target = np.asarray(target_force, dtype=float)
    scale = float(np.max(np.abs(target)))
    duration = float(base["protocol"]["duration_ms"])
    n = int(round(duration / interval_ms))
    rows, chosen, made = [], None, 0
    for k in range(n):
        best = None
        for E in E_choices:
            for hz in (hz_choices if E > 0 else hz_choices[:1]):  # E = 0 recruits nobody: one frequency will do
                table = rows + [[k * interval_ms, float(E), float(hz)]]
                cfg = copy.deepcopy(base)
                cfg["activation"]["mode"] = "fes"
                p = cfg["protocol"]
                for key in ("E_start", "E_end", "E", "frequency_hz"):
                    p.pop(key, None)
                p.update(drive="table", table=table, duration_ms=(k + 1) * interval_ms)
                p["t_phys_ms"] = min(p.get("t_phys_ms", interval_ms), interval_ms)
                name = "_".join(f"{e:g}x{h:g}" for _, e, h in table)
                folder = out / name
                folder.mkdir(exist_ok=True)
                text = dump_toml(cfg)
                if not _finished(folder, text):
                    src = folder / "experiment_run.toml"
                    src.write_text(text)
                    resume = (folder / "checkpoint.npz").exists()
                    simulate_muscle(src, folder, resume=resume, processes=processes, murf_cache=cache,
                                    branch_from=None if resume or chosen is None else chosen.folder)
                    made += 1
                r = read_record(folder)
                m = (r.t > k * interval_ms) & (r.t <= (k + 1) * interval_ms)
                ref = np.interp(r.t[m], target_t, target)
                err = float(np.sqrt(np.mean((r.force[m] - ref) ** 2)) / scale)
                if best is None or err < best[0]:
                    best = (err, table, r)
        rows, chosen = best[1], best[2]
        log(f"FES design: interval {k + 1}/{n}: E = {rows[-1][1]:g} at {rows[-1][2]:g} Hz "
            f"(RMS over the interval {best[0]:.4f} of the target's peak)")
    ref = np.interp(chosen.t, target_t, target)
    rms = float(np.sqrt(np.mean((chosen.force - ref) ** 2)) / scale)
    return {"table": rows, "t": chosen.t, "force": chosen.force, "rms": rms, "candidates": made,
            "folder": chosen.folder}
