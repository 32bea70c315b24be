"""REGENERATES THE STORED REFERENCE TRACES.  Run only on purpose:

    python3 tests/reference/make_references.py

It overwrites tests/reference/*.npz, which the CI check compares myoforge's
kernels against.  How each trace is made (independent of myoforge's
generator, printers and integrators):

- the model's equations come from libcellml's own Generator (Python profile),
  executed as Python (tests/libcellml_reference.py), with the model's
  built-in stimulus computed inside that code;
- SciPy's Radau (solve_ivp) at rtol 1e-10, atol 1e-12, with its own
  finite-difference Jacobian;
- the span is split at the stimulus edges written out below (0, 0.5, 50,
  50.5, ... 400.5 ms for Shorten, from the piecewise in the CellML file), and
  Radau restarted on each piece, so no step straddles a pulse;
- output sampled every 0.1 ms.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from libcellml_reference import LibcellmlModel  # noqa: E402

ROOT = HERE.parent.parent

SHORTEN_EDGES = sorted({0.0, 500.0} | {50.0 * k for k in range(9)} | {50.0 * k + 0.5 for k in range(9)})
CASES = {
    name: dict(file=ROOT / "cellml_models" / f"{name}.cellml", t_end=500.0, dt=0.1, edges=SHORTEN_EDGES)
    for name in ("shorten_fast", "shorten_slow")
}


def make(name, case):
    model = LibcellmlModel(case["file"])
    t_out = np.round(np.arange(0.0, case["t_end"] + 1e-9, case["dt"]), 10)
    y = model.y0.copy()
    rows = [y.copy()]
    edges = case["edges"]
    t0 = time.process_time()
    nfev = 0
    for a, b in zip(edges[:-1], edges[1:]):
        ts = t_out[(t_out > a) & (t_out <= b)]
        sol = solve_ivp(lambda t, yy: model.rates(t, yy), (a, b), y, method="Radau", rtol=1e-10, atol=1e-12,
                        t_eval=ts if len(ts) else None, dense_output=False)
        if not sol.success:
            raise RuntimeError(f"{name}: Radau failed on [{a}, {b}]: {sol.message}")
        nfev += sol.nfev
        if len(ts):
            rows.extend(sol.y.T)
        y = sol.y[:, -1].copy() if len(ts) and ts[-1] == b else solve_ivp(
            lambda t, yy: model.rates(t, yy), (a, b), y, method="Radau", rtol=1e-10, atol=1e-12).y[:, -1]
        print(f"  {name}: t = {b} ms", flush=True)
    states = np.array(rows)
    assert states.shape == (len(t_out), model.n), states.shape
    np.savez_compressed(HERE / f"{name}.npz", t=t_out, states=states, state_names=np.array(model.state_names),
                        method=np.array("libcellml Python code + SciPy Radau rtol 1e-10 atol 1e-12, split at stimulus edges"))
    print(f"wrote {HERE / (name + '.npz')} ({time.process_time() - t0:.0f} s CPU, {nfev} RHS evaluations)")


if __name__ == "__main__":
    print("REGENERATING REFERENCE TRACES: the CI check will compare against the new files.")
    for name, case in CASES.items():
        if len(sys.argv) > 1 and name not in sys.argv[1:]:
            continue
        make(name, case)
