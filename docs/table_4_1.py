"""Thesis Table 4.1: RMS error of the first 5 ms of the fast-twitch action potential.

    python3 docs/table_4_1.py

The thesis (Sec. 4.1.1) integrated the Shorten fast model with LSODA under
pure absolute error control, for "time steps" 0.1, 0.01, 0.001 and 0.0001 ms
and absolute errors 0.1, 1e-4 and 1e-8, sampled vS every 0.2 ms over 5 ms,
and took the RMS difference against the finest time step.  In CMISS the time
step is the interval at which the cell integrator is called (and restarted):
that is what we do here, by cutting the span into steps of dt (every step is
a protocol edge, so LSODA restarts there).  The stimulus is the model's own
(150 uA/cm2 for 0.5 ms from t = 0).  We also print the same study with LSODA
run continuously (output every dt only), to show where the dt dependence
comes from.  See docs/table_4_1.md for the results and the discussion.
"""
from __future__ import annotations

import numpy as np

from myoforge.runtime import Function, Kernel, PulseTimes, simulate

THESIS = {  # Table 4.1, RMS error in mV (rows: time step, columns: absolute error)
    0.1: (3.471, 3.405, 3.405),
    0.01: (0.524, 0.526, 0.526),
    0.001: (0.062, 0.570, 0.580),
}
DTS = (0.1, 0.01, 0.001, 0.0001)
ATOLS = (1e-1, 1e-4, 1e-8)
SAMPLE = np.round(np.arange(0.0, 5.0 + 1e-9, 0.2), 10)


def trace(kernel, dt, atol, restart_every_step):
    stim = PulseTimes([0.0], 150.0, 0.5)
    if restart_every_step:
        grid = np.round(np.arange(dt, 5.0, dt), 10)
        proto = Function(stim.value, breakpoints=grid)
    else:
        proto = stim
    t_out = np.round(np.arange(0.0, 5.0 + 1e-9, dt), 10)  # output every time step, as CMISS does
    r = simulate(kernel, 5.0, t_eval=t_out, inputs={"wal_environment/I_HH": proto}, error_control="absolute",
                 atol=atol, max_steps_per_segment=999 if restart_every_step else 500000, backend="lsoda")
    keep = np.isin(t_out, SAMPLE)
    assert keep.sum() == len(SAMPLE)
    return r["wal_environment/vS"][keep]


def table(kernel, restart_every_step):
    out = {}
    for atol in ATOLS:
        ref = trace(kernel, DTS[-1], atol, restart_every_step)
        for dt in DTS[:-1]:
            v = trace(kernel, dt, atol, restart_every_step)
            out[dt, atol] = float(np.sqrt(np.mean((v - ref) ** 2)))
    return out


def main():
    kernel = Kernel("shorten_fast")
    for restart, title in ((True, "LSODA restarted every time step (as CMISS calls it)"),
                           (False, "LSODA run continuously, output every time step")):
        res = table(kernel, restart)
        print(title)
        print(f"{'dt (ms)':>8s} | " + " | ".join(f"atol {a:g}: ours / thesis" for a in ATOLS))
        for dt in DTS[:-1]:
            cells = [f"{res[dt, a]:10.3g} / {THESIS[dt][k]:5.3f}" for k, a in enumerate(ATOLS)]
            print(f"{dt:8g} | " + " | ".join(f"{c:>22s}" for c in cells))
        print()


if __name__ == "__main__":
    main()
