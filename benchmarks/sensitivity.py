"""Forward-sensitivity benchmark (issue 18).  One command:

    python3 benchmarks/sensitivity.py [--quick]

Shorten fast, 500 ms, the built-in 9-pulse stimulus, the sensitivities of every
state to its 5 declared parameters (C_m, g_Cl_bar, g_K_bar, g_Na_bar,
J_NaK_bar), measured in the same run:

1. myoforge: CVODES forward sensitivities on the analytic Jacobian and the
   generated df/dp (simultaneous and staggered correctors);
2. finite differences: 6 plain CVODE runs (the base and one forward difference
   per parameter, step sqrt(rtol) relative), the cheapest way to the same
   derivatives without sensitivities;
3. Myokit's CVODES sensitivities of the same CellML file, if installed
   (``pip install myokit``), its stimulus from a myokit.Protocol.

Accuracy: max error of dvS/dp and dA_2/dp over the output times, relative to
the largest magnitude of each, against a reference from myoforge's
sensitivities at rtol 1e-11 (checked in tests/test_sensitivity.py against
central differences of whole trajectories).  Then the time per iteration of
the twin-experiment fit (docs/fitting.md).  CPU seconds, best of N.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from myoforge.runtime import Kernel, simulate

G = "wal_environment/"
PARAMS = [G + "C_m", G + "g_Cl_bar", G + "g_K_bar", G + "g_Na_bar", G + "J_NaK_bar"]
WATCH = [G + "vS", "razumova/A_2"]
T_END = 500.0


def best_of(fn, repeats):
    best, out = None, None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        cpu = time.process_time() - t0
        best = cpu if best is None else min(best, cpu)
    return best, out


def sens_array(kernel, result):
    """(n_times, n_params, len(WATCH)) from a myoforge result."""
    return np.stack([np.column_stack([result.sensitivity(v, p) for v in WATCH]) for p in PARAMS], axis=1)


def error(s, ref):
    scale = np.abs(ref).max(axis=0)
    scale[scale == 0] = 1.0
    return float(np.max(np.abs(s - ref) / scale))


def myoforge_sens(kernel, t_eval, rtol, atol, method="simultaneous"):
    r = simulate(kernel, t_end=T_END, t_eval=t_eval, rtol=rtol, atol=atol, sensitivities=PARAMS,
                 sensitivity_method=method)
    return sens_array(kernel, r)


def finite_differences(kernel, t_eval, rtol, atol):
    p0 = kernel.parameters()
    base = simulate(kernel, t_end=T_END, t_eval=t_eval, rtol=rtol, atol=atol, backend="cvode")
    cols = []
    for name in PARAMS:
        k = kernel.parameter_index(name)
        h = np.sqrt(rtol) * abs(p0[k])
        r = simulate(kernel, t_end=T_END, t_eval=t_eval, rtol=rtol, atol=atol, backend="cvode",
                     parameters={name: p0[k] + h})
        cols.append(np.column_stack([(r[v] - base[v]) / h for v in WATCH]))
    return np.stack(cols, axis=1)


def myokit_setup(t_eval, rtol, atol):
    from cell import myokit_shorten  # benchmarks/cell.py: the same file and protocol

    found = myokit_shorten()
    if found is None:
        return None
    myokit, model, proto = found
    deps = [v.replace("/", ".") for v in WATCH]
    indeps = [p.replace("/", ".") for p in PARAMS]
    sim = myokit.Simulation(model, proto, sensitivities=(deps, indeps))
    sim.set_tolerance(atol, rtol)

    def run():
        sim.reset()
        _, e = sim.run(T_END + 1e-9, log=myokit.LOG_NONE, log_times=t_eval)
        # e[i] is a (dependents x independents) matrix at log time i
        return np.transpose(np.array(e), (0, 2, 1))

    return run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args()
    repeats = 2 if args.quick else 5
    kernel = Kernel("shorten_fast")
    t_eval = np.linspace(0.0, T_END, 1001)
    simulate(kernel, 10.0, sensitivities=PARAMS)  # warm-up
    ref = myoforge_sens(kernel, t_eval, 1e-11, 1e-13)
    print(f"Shorten fast, {T_END:g} ms, 9 pulses, sensitivities of vS and A_2 to {len(PARAMS)} parameters; "
          f"errors relative to the largest |ds/dp| of each pair, against myoforge at rtol 1e-11")
    print(f"{'method':58s} {'rtol':>6s} {'CPU s':>8s} {'max error':>10s}")
    rows = []
    for rtol in (1e-6, 1e-8):
        for method in ("simultaneous", "staggered"):
            cpu, s = best_of(lambda: myoforge_sens(kernel, t_eval, rtol, rtol * 1e-2, method), repeats)
            rows.append((f"myoforge CVODES sensitivities, {method}", rtol, cpu, error(s, ref)))
    mk = myokit_setup(t_eval, 1e-6, 1e-8)  # at rtol 1e-8 its run took 164 s here, with an error of 2
    if mk is not None:
        cpu, s = best_of(mk, repeats)
        rows.append(("Myokit CVODES sensitivities", 1e-6, cpu, error(s, ref)))
    fd_rows = []
    for rtol in (1e-6, 1e-8, 1e-10, 1e-12):
        cpu, fd = best_of(lambda: finite_differences(kernel, t_eval, rtol, rtol * 1e-2), repeats)
        fd_rows.append(("finite differences (6 CVODE runs, forward, h = sqrt(rtol))", rtol, cpu, error(fd, ref)))
    for name, rtol, cpu, err in rows + fd_rows:
        print(f"{name:58s} {rtol:6.0e} {cpu:8.3f} {err:10.2e}")
    if mk is None:
        print("(Myokit not installed: pip install myokit)")
    ours = rows[0]
    print(f"myoforge (simultaneous, rtol 1e-6): {ours[2]:.3f} s at error {ours[3]:.1e}")
    fd_same = fd_rows[0]
    print(f"  vs finite differences at the same rtol: {fd_same[2] / ours[2]:.2f}x the speed, "
          f"{fd_same[3] / ours[3]:.0f}x more accurate")
    good = [r for r in fd_rows if r[3] <= ours[3]]
    if good:
        r = min(good, key=lambda r: r[2])
        print(f"  vs finite differences at equal or better accuracy (rtol {r[1]:g}): {r[2] / ours[2]:.2f}x faster")
    else:
        r = min(fd_rows, key=lambda r: r[3])
        print(f"  no finite-difference run reached its accuracy; the most accurate (rtol {r[1]:g}, error "
              f"{r[3]:.1e}) took {r[2] / ours[2]:.2f}x as long")
    if mk is not None:
        m = rows[-1]
        print(f"  vs Myokit at rtol 1e-6: {m[2] / ours[2]:.2f}x faster, error {m[3]:.1e} against {ours[3]:.1e}")

    from myoforge.runtime.fit import fit

    names = [G + "g_Cl_bar", G + "g_K_bar", G + "g_Na_bar", G + "J_NaK_bar"]
    t = np.linspace(0.5, 100.0, 200)
    truth = simulate(kernel, t_end=100.0, t_eval=t, rtol=1e-10, atol=1e-12)
    target = {G + "vS": (t, truth[G + "vS"]), "razumova/A_2": (t, truth["razumova/A_2"])}
    p0 = kernel.parameters()
    start = {n: p0[kernel.parameter_index(n)] * f for n, f in zip(names, (1.2, 0.6, 1.5, 0.7))}
    res = fit(kernel, target, names, initial=start, rtol=1e-10, atol=1e-12, progress=False)
    worst = max(abs(res.values[n] / p0[kernel.parameter_index(n)] - 1) for n in names)
    print(f"twin fit (4 conductances from +20/-40/+50/-30 %, vS and A_2 over 100 ms, 200 points): "
          f"{res.iterations} iterations, {res.evaluations} simulations, {res.seconds:.2f} s, "
          f"{res.seconds_per_iteration:.3f} s per iteration; worst relative error {worst:.1e}")


if __name__ == "__main__":
    main()
