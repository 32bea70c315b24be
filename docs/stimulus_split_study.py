"""Does the stimulated node converge in dt if the pulse is a source of the diffusion step?  (docs/fibre.md)

    python3 docs/stimulus_split_study.py [--ms 100] [--length 16]

The fibre's Godunov step gives the pulse to the reaction (``Fibre(stimulus_step="reaction")``, the thesis):
the stimulated cell's ODEs see V driven up by dt I_s/Cm within the step (160 mV at dt = 0.01 ms), and the
implicit diffusion then takes most of it away.  ``stimulus_step="diffusion"`` gives the same charge to the
implicit diffusion step instead, (M + dt K) V^{n+1} = M V_hat + dt (I_s/Cm) M e_s, with the reaction seeing
no stimulus: only what the ion channels see changes, the balanced V instead of the overshoot.  Printed, for
both: the stimulated node's peak V and A_1 error against dt = 0.0025 ms at dt = 0.01 and 0.005, the largest
A_1 error elsewhere, and the CV.
"""
from __future__ import annotations

import argparse

import numpy as np

from myoforge.runtime.fibre import Fibre, FibreParameters


def run(split, params, dt, duration, firing):
    return Fibre("shorten_fast", params, dt=dt, stimulus_step=split).run(duration, firing_times=firing,
                                                                          dt_record=1.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ms", type=float, default=100.0, help="length of the 40 Hz train (default 100)")
    ap.add_argument("--length", type=float, default=16.0, help="fibre length in mm (default 16)")
    args = ap.parse_args()
    params = FibreParameters(length=args.length, dx=0.0625, stimulus_node="centre")
    firing = tuple(np.arange(0.0, args.ms, 25.0) + 0.5)
    print(f"fast fibre, {args.length:g} mm, centre stimulus, 40 Hz, {args.ms:g} ms; A_1 errors in % of its range "
          "against dt = 0.0025 ms")
    print("| pulse given to | peak V at the stimulated node, dt 0.01 / 0.005 / 0.0025 | A_1 err there, dt 0.01 | "
          "dt 0.005 | largest A_1 err elsewhere, dt 0.01 | dt 0.005 | CV dt 0.01 / 0.005 / 0.0025 |")
    print("|---|---|---|---|---|---|---|")
    for label, split in (("the reaction (the thesis)", "reaction"), ("the diffusion step", "diffusion")):
        runs = {dt: run(split, params, dt, args.ms, firing) for dt in (0.01, 0.005, 0.0025)}
        ref = runs[0.0025]
        s = ref.stimulus_node
        name = next(iter(ref.murf))
        span = np.ptp(ref.murf[name])
        off = np.arange(ref.x.size) != s

        def err(r, cols):
            return 100 * np.max(np.abs(r.murf[name][:, cols] - ref.murf[name][:, cols])) / span

        peaks = " / ".join(f"{runs[d].peak_V[s]:.1f}" for d in runs)
        cvs = " / ".join(f"{runs[d].conduction_velocity():.4f}" for d in runs)
        print(f"| {label} | {peaks} mV | {err(runs[0.01], s):.3f} | {err(runs[0.005], s):.3f} | "
              f"{err(runs[0.01], off):.3f} | {err(runs[0.005], off):.3f} | {cvs} m/s |", flush=True)


if __name__ == "__main__":
    main()
