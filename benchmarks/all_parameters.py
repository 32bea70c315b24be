"""What parameters="all" costs (own-models issue, item 3).  One command:

    python3 benchmarks/all_parameters.py

Shorten fast compiled twice from cellml_models/shorten_fast.cellml with the
bundled roles: folded (the five declared parameters, every other constant
folded into the code) and ``parameters="all"`` (every literal constant a
run-time parameter, nothing folded).  Printed, with the ratio all / folded
measured in the same run:

- RHS nanoseconds per cell: ``rhs_batch`` over 4096 cells (the fibre's call);
- Jacobian nanoseconds per cell: ``jacobian_batch`` over the same cells;
- single-cell CPU seconds: 500 ms of the 9-pulse stimulus, rtol 1e-6, on the
  default backend, best of 5;
- the number of parameters and the compile time (cold, into a fresh cache).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "cellml_models" / "shorten_fast.cellml"
ROLES = {"voltage": "wal_environment/vS", "stimulus": "wal_environment/I_HH", "capacitance": "wal_environment/C_m",
         "crossbridge_a1": "razumova/A_1", "crossbridge_a2": "razumova/A_2"}
PARAMETERS = ["wal_environment/g_Cl_bar", "wal_environment/g_K_bar", "wal_environment/g_Na_bar",
              "wal_environment/J_NaK_bar"]
CELLS = 4096


def per_cell_ns(fn, *args, repeat=200):
    fn(*args)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn(*args)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return 1e9 * best / CELLS


def measure(kernel):
    from myoforge.runtime import simulate

    m = kernel.module
    rng = np.random.default_rng(1)
    y = np.ascontiguousarray(np.repeat(kernel.initial_state()[:, None], CELLS, 1)
                             * (1 + 1e-3 * rng.standard_normal((kernel.n_states, CELLS))))
    p = np.ascontiguousarray(np.repeat(kernel.parameters()[:, None], CELLS, 1))
    u = np.zeros((m.N_INPUTS, CELLS))
    rhs = per_cell_ns(m.rhs_batch, 0.0, y, p, u)
    jac = per_cell_ns(m.jacobian_batch, 0.0, y, p, u)
    stim = {}  # the model's own 9-pulse stimulus (the input's built-in default)
    simulate(kernel, 10.0, inputs=stim)
    best, trace = float("inf"), None
    for _ in range(5):
        t0 = time.process_time()
        r = simulate(kernel, 500.0, dt_out=0.1, inputs=stim, rtol=1e-6, atol=1e-8)
        best = min(best, time.process_time() - t0)
        trace = r["wal_environment/vS"]
    return rhs, jac, best, trace, r.stats.get("backend")


def main():
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel

    os.environ["MYOFORGE_CACHE_DIR"] = tempfile.mkdtemp(prefix="myoforge-bench-")
    rows = {}
    for label, params in (("folded", PARAMETERS), ("all", "all")):
        t0 = time.perf_counter()
        k = Kernel(compile_model(MODEL, parameters=params, roles=ROLES))
        build = time.perf_counter() - t0
        rows[label] = (len(k.parameter_names), build) + measure(k)
    print(f"Shorten fast, {CELLS} cells per batch call; single cell 500 ms, 9 pulses, rtol 1e-6 "
          f"(backend {rows['folded'][-1]})")
    print(f"{'':8s} {'params':>6s} {'compile s':>9s} {'RHS ns/cell':>12s} {'Jac ns/cell':>12s} {'cell CPU s':>10s}")
    for label, (n, build, rhs, jac, cpu, _, _) in rows.items():
        print(f"{label:8s} {n:6d} {build:9.1f} {rhs:12.1f} {jac:12.1f} {cpu:10.4f}")
    f, a = rows["folded"], rows["all"]
    print(f"ratio all/folded: RHS {a[2] / f[2]:.2f}x, Jacobian {a[3] / f[3]:.2f}x, single cell {a[4] / f[4]:.2f}x")
    print(f"max |vS(all) - vS(folded)| = {np.max(np.abs(a[5] - f[5])):.2e} mV (same model, same defaults)")


if __name__ == "__main__":
    sys.exit(main())
