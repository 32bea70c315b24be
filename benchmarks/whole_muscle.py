"""Whole-muscle benchmark: the thesis' 5.2.1 case end to end, serial, with 2 MURF processes and on 2 MPI ranks.

    python3 benchmarks/whole_muscle.py               # docs/muscle_ta_5_2_1.toml: 10 units, 32 mm MURFs, 500 ms
    python3 benchmarks/whole_muscle.py --quick       # 100 ms instead of 500 ms

Prints, per run, the wall time split into MURFs, mapping and mechanics, the ratio of the two MURF times
(the speed-up of 2 processes, measured in the same run), and the force summary (peak, final, R^2 of the
6th-order fit).  The runs go to benchmarks/out/whole_muscle_{serial,2proc}/ (force.csv, force.png,
run.json).  The issue's targets: under 10 minutes end to end, >= 1.7x on the MURF part with 2 workers.
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import importlib.util  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from myoforge.runtime.muscle.force import polyfit6  # noqa: E402
from myoforge.runtime.muscle.run import simulate_muscle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "docs" / "muscle_ta_5_2_1.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="100 ms instead of 500 ms")
    args = ap.parse_args()
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    text = CONFIG.read_text()
    if args.quick:
        text = re.sub(r"duration_ms = [0-9.]+", "duration_ms = 100.0", text)
    cfg = out / "whole_muscle.toml"
    cfg.write_text(text)
    rows = []
    for label, processes in (("serial", 1), ("2 processes", 2)):  # then 2 MPI ranks, if mpi4py is installed
        folder = out / f"whole_muscle_{processes}proc"
        for f in ("checkpoint.npz",):
            (folder / f).unlink(missing_ok=True)
        t0 = time.perf_counter()
        r, _ = simulate_muscle(cfg, folder, processes=processes)
        wall = time.perf_counter() - t0
        _, _, r2 = polyfit6(r.t, r.magnitude)
        rows.append((label, wall, r.timings, r.magnitude.max(), r.magnitude[-1], r2, r.fibre_sum[-1]))
        print(f"{label}: {wall:.1f} s", flush=True)
    mpiexec = shutil.which("mpiexec") or str(Path(sys.executable).parent / "mpiexec")
    if importlib.util.find_spec("mpi4py") and Path(mpiexec).exists():
        folder = out / "whole_muscle_2ranks"
        (folder / "checkpoint.npz").unlink(missing_ok=True)
        t0 = time.perf_counter()
        subprocess.run([mpiexec, "-n", "2", sys.executable, "-m", "myoforge", "simulate-muscle", str(cfg), "--out",
                        str(folder), "--mpi"], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        info = json.loads((folder / "run.json").read_text())
        t = info["timings_s"]
        rows.append(("2 MPI ranks", wall, t, info["peak_force_N"], info["final_force_N"], info["r2_poly6"],
                     float(np.loadtxt(folder / "force.csv", delimiter=",", skiprows=1)[-1, 5])))
        print(f"2 MPI ranks: {wall:.1f} s", flush=True)
    else:
        print("mpi4py or mpiexec not found: no MPI run (pip install '.[mpi]')")
    print()
    print("| run | total s | MURFs s (wall) | MURF CPU s | mapping s | mechanics s | Newton its | peak N | "
          "final N | fibre sum N | R^2 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, wall, t, peak, final, r2, fsum in rows:
        print(f"| {label} | {wall:.1f} | {t['murfs_wall']:.1f} | {t['murfs_cpu']:.1f} | {t['mapping']:.2f} | "
              f"{t['mechanics']:.1f} | {t['newton_iterations']} | {peak:.4g} | {final:.4g} | {fsum:.4g} | {r2:.4f} |")
    for label, _, t, *_ in rows[1:]:
        print(f"MURF speed-up, {label} (same benchmark run): {rows[0][2]['murfs_wall'] / t['murfs_wall']:.2f}x")


if __name__ == "__main__":
    main()
