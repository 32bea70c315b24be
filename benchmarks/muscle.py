"""Muscle-structure benchmark: the thesis' test configurations on the generated TA-like mesh.

    python3 benchmarks/muscle.py              # D_fibre 2000, 1000, 500 um at GP 6.25 and 0.625 mm
    python3 benchmarks/muscle.py --quick      # 2000 and 1000 um, GP 6.25 mm

Per case (10 motor units, MU_ratio 10, 70 % slow, rho_MUT from Table 5.1 / eq. 5.4: 0.01, 0.04,
0.16 fibres/mm^2 for 2000, 1000, 500 um; slow units weighted to the proximal end, WTFN 1): fibres,
grid points, the time of each stage, and the growth of the same fibres one at a time (the
thesis' loop over fibres, with the same numerics) as the baseline, with its ratio to ours.
Thesis (Table 5.2, its own mesh): 903, 3565 and 14577 fibres.  One core.
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from myoforge.runtime.muscle import MuscleConfig, build_muscle, statistics  # noqa: E402
from myoforge.runtime.muscle import fibres as F  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "docs" / "muscle_ta.toml"
THESIS = {2000: 903, 1000: 3565, 500: 14577}
DENSITY = {2000: 0.01, 1000: 0.04, 500: 0.16}


def one_at_a_time(mm, diameter, gp):
    """The baseline: every fibre grown by its own call (no vectorisation over fibres), from the same
    seeds (the default arc-length seeding, whose time is included on both sides)."""
    geo = F._Geometry(mm)
    t0 = time.perf_counter()
    n = 0
    for comp in mm.compartments:
        ax = comp.fibre_xi - 1
        for s, chain in F._columns(mm, comp).items():
            seeds, _ = F._arc_length_seeds(geo, comp, chain, diameter)
            for p in seeds:
                F._grow_chain(geo, np.array(chain), p[None], ax, comp.seed_face, gp, 0.01 * gp, 60)
                n += 1
    return time.perf_counter() - t0, n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {0})
    except (AttributeError, OSError):
        pass
    cases = [(2000, 6.25), (1000, 6.25)] if args.quick else \
        [(2000, 6.25), (1000, 6.25), (500, 6.25), (2000, 0.625), (1000, 0.625), (500, 0.625)]
    print("| D um | GP mm | fibres (thesis) | grid points | mesh s | fibres s | motor units s | statistics s | "
          "one-at-a-time s | ratio | unit sizes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for D, gp in cases:
        cfg = MuscleConfig.from_toml(CONFIG)
        cfg.diameter_um, cfg.gp_spacing_mm, cfg.territory_density = float(D), gp, DENSITY[D]
        s = build_muscle(cfg)
        t0 = time.perf_counter()
        statistics(s)
        t_stats = time.perf_counter() - t0
        t_base, n = one_at_a_time(s.muscle, D / 1000.0, gp)
        assert n == len(s.fibres)
        t = s.timings
        print(f"| {D} | {gp} | {len(s.fibres)} ({THESIS[D]}) | {len(s.fibres.x)} | {t['mesh']:.3f} | "
              f"{t['fibres']:.3f} | {t['motor_units']:.3f} | {t_stats:.2f} | {t_base:.2f} | "
              f"{t_base / t['fibres']:.1f}x | {' '.join(map(str, s.units.sizes))} |", flush=True)


if __name__ == "__main__":
    main()
