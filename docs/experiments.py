"""The thesis' chapter-5 experiments on the whole-muscle simulation -> docs/experiments.md.

    python3 docs/experiments.py                        # run what is not finished, then write the report
    python3 docs/experiments.py --only 5.2.3 5.4       # some experiments
    python3 docs/experiments.py --report-only          # the report from the runs there are
    python3 docs/experiments.py --out runs/experiments --processes 2

Each experiment is a file in docs/experiments/ (runtime/muscle/study.py describes the format); its runs
go to OUT/<file name>/<run label>/seed<k>/ (the usual run folders: force.csv, force.png, run.json), and all
experiments share one MURF cache, OUT/murf_cache, so that runs with the same firing histories (same unit
count and recruitment, another mesh, fibre layout or territory density) reuse the MURFs.  Interrupted, the
script resumes: finished runs are read, a run with a checkpoint continues from it.  The report compares each
experiment with the thesis' figure and numbers (docs/experiments.md); figures go to docs/experiments/*.png.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FOLDER = HERE / "experiments"
ORDER = ["5_2_1_grid_spacing", "5_3_2_weighting", "5_3_3_density", "5_2_2_fibre_diameter", "5_3_1_fibre_type",
         "5_2_3_motor_units", "5_4_fes_protocols", "5_3_5_inverse_recruitment", "5_3_4_constant_drive"]


def studies():
    from myoforge.runtime.muscle.study import load_study

    return [load_study(FOLDER / f"{name}.toml") for name in ORDER]


def design(study, out, processes=None):
    """5.4, beyond the thesis: an FES table chosen interval by interval to follow Phys. Norm.
    (runtime.muscle.study.design_fes) -> OUT/5_4_fes_protocols/design/design.json."""
    import json

    from myoforge.runtime.muscle.study import design_fes, read_record

    phys = out / study.slug / next(r for r in study.runs if r.label == "Phys. Norm.").slug / f"seed{study.seeds[0]}"
    if not (phys / "run.json").exists():
        print("FES design: Phys. Norm. has not run; skipped")
        return
    target = read_record(phys)
    base = study.configuration(next(r for r in study.runs if r.label == "Inv. Norm."), study.seeds[0])
    t0 = time.perf_counter()
    E = tuple(study.extra.get("design_E", (0.0, 0.5, 0.75, 1.0)))
    hz = tuple(study.extra.get("design_hz", (20.0, 35.0, 50.0)))
    res = design_fes(base, target.t, target.force, out / study.slug / "design", murf_cache=out / "murf_cache",
                     processes=processes, E_choices=E, hz_choices=hz)
    info = {"table": res["table"], "rms_over_phys_peak": res["rms"], "candidates_run": res["candidates"],
            "E_choices": E, "hz_choices": hz, "wall_s": time.perf_counter() - t0, "folder": str(res["folder"])}
    (out / study.slug / "design" / "design.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"FES design: {res['table']}, RMS {res['rms']:.4f} of Phys. Norm.'s peak", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="SECTION", help="experiments by section (5.2.3) or file name")
    ap.add_argument("--out", type=Path, default=Path("runs/experiments"))
    ap.add_argument("--processes", type=int, default=None, help="MURF worker processes (default: the base's 2)")
    ap.add_argument("--report-only", action="store_true", help="run nothing; report what is finished")
    ap.add_argument("--report", type=Path, default=HERE / "experiments.md")
    ap.add_argument("--no-design", action="store_true", help="5.4 without the automatic FES design")
    args = ap.parse_args(argv)
    # each run's progress: a bar on a terminal, a time-stamped line every 30 s in a log (nohup, a scheduler)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    from myoforge.runtime.muscle.study import run_study

    from experiments_report import write_report

    chosen = studies()
    if args.only:
        chosen = [s for s in chosen if s.section in args.only or s.slug in args.only]
        if not chosen:
            ap.error(f"no experiment matches {args.only}")
    walls = {}
    if not args.report_only:
        for s in chosen:
            t0 = time.perf_counter()
            run_study(s, args.out / s.slug, murf_cache=args.out / "murf_cache", processes=args.processes,
                      progress=True)
            walls[s.slug] = time.perf_counter() - t0
            print(f"== {s.section} {s.title}: {walls[s.slug]:.0f} s", flush=True)
            if s.section == "5.4" and not args.no_design:
                design(s, args.out, args.processes)
    write_report(studies(), args.out, args.report, FOLDER)
    print(f"wrote {args.report}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    sys.exit(main())
