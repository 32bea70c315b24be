"""Thesis Fig. 4.4: conduction velocity against grid spacing, fast and slow fibres, Godunov and Strang.

    python3 docs/fibre_cv_study.py [--quick] [--out docs/fibre_cv_study.md]

Runs a 32 mm fibre stimulated at one end with the thesis' parameters (3.2.3)
at dt = 0.01 ms (the thesis' LSODA step) for every spacing, with Godunov and
Strang splitting, and prints two conduction velocities per run:

* ``CV(2 pt)``: between the activation times (max dV/dt) at 8 mm and 24 mm;
* ``CV(4.3)``: the thesis' eq. 4.3, 25 mm over the time of max rise at 25 mm
  measured from the stimulus (includes the latency at the stimulus site).

Then, at 0.0625 mm, a time-step study (dt = 0.01, 0.005, 0.0025 ms) of
Strang splitting with Crank-Nicolson diffusion and the implicit phi_e
coupling (second order in time), which gives the dt-converged CV of the
model to compare the dt = 0.01 ms results and the thesis against; and the
four combinations of diffusion integrator and phi_e coupling at dt = 0.01 ms.
Every run gives the pulse to the reaction step, as the thesis does
(``stimulus_step="reaction"``; the fibre's default gives it to the diffusion
step), so CV(4.3)'s latency at the stimulus is the thesis' scheme's.
Nothing here is tuned to the thesis' numbers.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from myoforge.runtime.fibre import simulate_fibre

THESIS = {"shorten_fast": 2.033, "shorten_slow": 1.466}  # converged at 0.0625 mm (thesis 4.1.2)
DURATION = {"shorten_fast": 24.0, "shorten_slow": 32.0}


def run(model, dx, splitting, dt=0.01, theta=1.0, coupling="lagged"):
    t0 = time.perf_counter()
    r = simulate_fibre(model, DURATION[model], dx=dx, dt=dt, splitting=splitting, theta=theta, coupling=coupling,
                       dt_record=0.5, stimulus_step="reaction")
    return r.conduction_velocity(8.0, 24.0), r.conduction_velocity_thesis(25.0), r.propagated_peak(), \
        time.perf_counter() - t0


SCHEMES = {  # name: (splitting, theta, coupling)
    "Godunov, IE, lagged (thesis)": ("godunov", 1.0, "lagged"),
    "Strang, IE, lagged": ("strang", 1.0, "lagged"),
    "Strang, CN, implicit": ("strang", 0.5, "implicit"),
}
VARIANTS = {
    "Godunov, IE, lagged (thesis)": ("godunov", 1.0, "lagged"),
    "Godunov, IE, implicit coupling": ("godunov", 1.0, "implicit"),
    "Godunov, CN, lagged": ("godunov", 0.5, "lagged"),
    "Godunov, CN, implicit coupling": ("godunov", 0.5, "implicit"),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only 0.5, 0.25, 0.125 mm")
    ap.add_argument("--out", default=None, help="also write the tables (markdown) to this file")
    args = ap.parse_args()
    spacings = (0.5, 0.25, 0.125) if args.quick else (0.5, 0.25, 0.125, 0.0625, 0.03125)
    lines = []

    def table(head):
        lines.extend(head)
        print("\n".join(head), flush=True)

    def row(line):
        lines.append(line)
        print(line, flush=True)

    table(["## CV against grid spacing at dt = 0.01 ms", "",
           "IE: implicit-Euler diffusion; CN: Crank-Nicolson; lagged: phi_e from the previous step (the thesis' "
           "scheme); implicit: the exact 1D phi_e relation in the diffusion step.", "",
           "| model | dx [mm] | scheme | CV(2 pt) [m/s] | CV(4.3) [m/s] | AP peak [mV] | thesis converged | run [s] |",
           "|---|---|---|---|---|---|---|---|"])
    for model in ("shorten_fast", "shorten_slow"):
        for dx in spacings:
            for name, (splitting, theta, coupling) in SCHEMES.items():
                cv, cv43, peak, el = run(model, dx, splitting, theta=theta, coupling=coupling)
                row(f"| {model} | {dx} | {name} | {cv:.4f} | {cv43:.4f} | {peak:.2f} | "
                    f"{THESIS[model] if dx == 0.0625 else ''} | {el:.1f} |")
    table(["", "## Time-step convergence at dx = 0.0625 mm (Strang, CN, implicit coupling)", "",
           "| model | dt [ms] | CV(2 pt) [m/s] | CV(4.3) [m/s] | AP peak [mV] | run [s] |", "|---|---|---|---|---|---|"])
    for model in ("shorten_fast", "shorten_slow"):
        for dt in ((0.01, 0.005) if args.quick else (0.01, 0.005, 0.0025)):
            cv, cv43, peak, el = run(model, 0.0625, "strang", dt=dt, theta=0.5, coupling="implicit")
            row(f"| {model} | {dt} | {cv:.4f} | {cv43:.4f} | {peak:.2f} | {el:.1f} |")
    table(["", "## Which part of the scheme moves the CV: dx = 0.0625 mm, dt = 0.01 ms", "",
           "| model | scheme | CV(2 pt) [m/s] | CV(4.3) [m/s] | thesis |", "|---|---|---|---|---|"])
    for model in ("shorten_fast", "shorten_slow"):
        for name, (splitting, theta, coupling) in VARIANTS.items():
            cv, cv43, peak, el = run(model, 0.0625, splitting, theta=theta, coupling=coupling)
            row(f"| {model} | {name} | {cv:.4f} | {cv43:.4f} | {THESIS[model]} |")
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
