"""Single-cell benchmark (issue: single-cell runtime).  One command:

    python3 benchmarks/cell.py

Shorten fast, 500 ms, the built-in 9-pulse stimulus, rtol 1e-6 and atol 1e-8:
CPU seconds and max error against the stored reference trace
(tests/reference/shorten_fast.npz; error of each state relative to that
state's maximum magnitude, as the issue measured Myokit), for

- myoforge LSODA (ODEPACK via SciPy) on the compiled kernels + analytic Jacobian;
- Myokit's CVODES on the same CellML file, stimulus from a myokit.Protocol so
  CVODES stops at the pulse edges (only if myokit is installed:
  ``pip install myokit`` and ``apt-get install libsundials-dev``);
- SciPy LSODA (odeint) on libcellml's generated Python code, the slow baseline,
  also cut at the pulse edges.

- SciPy odeint called directly on the same compiled kernels, the floor under
  myoforge's LSODA (the ratio of the two is printed: the backend's own cost);

and myoforge's own CVODE backend (if built), with the kernel's generated sparse
LU (the default), the same with SUNDIALS' own serial vector operations in place
of runtime/cvode_vector.c's (Debian's libsundials is built without
optimisation), and with KLU.  Ratios are against Myokit
when it ran, else against the slow baseline.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import odeint

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
MODEL = ROOT / "cellml_models" / "shorten_fast.cellml"
REF = np.load(ROOT / "tests" / "reference" / "shorten_fast.npz")
EDGES = sorted({0.0, 500.0} | {50.0 * k for k in range(9)} | {50.0 * k + 0.5 for k in range(9)})
RTOL, ATOL = 1e-6, 1e-8


def error(states):
    scale = np.max(np.abs(REF["states"]), axis=0)
    scale[scale == 0] = 1.0
    return float(np.max(np.abs(states - REF["states"]) / scale))


def run_myoforge(backend, rtol=RTOL, **options):
    from myoforge.runtime import Kernel, simulate

    k = Kernel("shorten_fast")
    extra = {"cvode_options": options} if options else {}
    simulate(k, 10.0, backend=backend, **extra)  # warm-up (imports, first calls)
    best = None
    for _ in range(5):
        t0 = time.process_time()
        r = simulate(k, t_end=500.0, t_eval=REF["t"], rtol=rtol, atol=ATOL, backend=backend, **extra)
        cpu = time.process_time() - t0
        best = cpu if best is None else min(best, cpu)
    return best, error(r.states), r.stats


def run_odeint_direct():
    """SciPy odeint called directly on the same compiled kernels (rhs and dense Jacobian into preallocated
    arrays, the 18 segments cut by hand): the floor under myoforge's LSODA backend, whose difference from it
    is the backend's own per-evaluation cost (clipping the time into the segment, the inputs)."""
    from myoforge.runtime import Kernel

    k = Kernel("shorten_fast")
    mod = k.module
    n = k.n_states
    p = k.parameters()
    y0 = k.initial_state()
    dydt, jac = np.empty(n), np.zeros((n, n))
    t_out = REF["t"]
    best, states = None, None
    for _ in range(5):
        y = y0.copy()
        rows = [y]
        t0 = time.process_time()
        for a, b in zip(EDGES[:-1], EDGES[1:]):
            u = np.array([150.0 if (a % 50.0) < 0.5 and a < 450.0 else 0.0])
            ts = np.concatenate([[a], t_out[(t_out > a) & (t_out <= b)]])
            sol = odeint(lambda t, yy: mod.rhs(t, yy, p, u, dydt), y, ts, tfirst=True,
                         Dfun=lambda t, yy: mod.jacobian(t, yy, p, u, jac), rtol=RTOL, atol=ATOL)
            rows.extend(sol[1:])
            y = sol[-1]
        cpu = time.process_time() - t0
        best = cpu if best is None else min(best, cpu)
        states = np.array(rows)
    return best, error(states)


def run_libcellml_python():
    from libcellml_reference import LibcellmlModel

    m = LibcellmlModel(MODEL)
    t_out = REF["t"]
    y = m.y0.copy()
    rows = [y]
    t0 = time.process_time()
    for a, b in zip(EDGES[:-1], EDGES[1:]):
        ts = np.concatenate([[a], t_out[(t_out > a) & (t_out <= b)]])
        sol = odeint(lambda yy, t: m.rates(t, yy), y, ts, rtol=RTOL, atol=ATOL)
        rows.extend(sol[1:])
        y = sol[-1]
    cpu = time.process_time() - t0
    return cpu, error(np.array(rows))


def myokit_shorten():
    """(myokit, model, protocol): the Shorten fast CellML file in Myokit, its stimulus bound to a Protocol of the
    9 built-in pulses (so CVODES stops at the edges), or None where Myokit is not installed."""
    try:
        import myokit
        import myokit.formats.cellml as cellml
    except ImportError:
        return None
    model = cellml.CellMLImporter().model(str(MODEL))
    stim = model.get("wal_environment.I_HH")
    stim.set_rhs(0)
    stim.set_binding("pace")
    proto = myokit.Protocol()
    for k in range(9):
        proto.schedule(150.0, 50.0 * k, 0.5)
    return myokit, model, proto


def run_myokit(rtol=RTOL):
    found = myokit_shorten()
    if found is None:
        return None
    myokit, model, proto = found
    sim = myokit.Simulation(model, proto)
    sim.set_tolerance(ATOL, rtol)
    names = [s.qname() for s in model.states()]
    order = [names.index(n.replace("/", ".")) for n in REF["state_names"]]
    best, err = None, None
    for _ in range(5):
        sim.reset()
        t0 = time.process_time()
        d = sim.run(500.0 + 1e-9, log=myokit.LOG_STATE, log_times=REF["t"])
        cpu = time.process_time() - t0
        states = np.array([d[names[i]] for i in order]).T
        best = cpu if best is None else min(best, cpu)
        err = error(states)
    return best, err


def main():
    from myoforge.runtime.cell import cvode_available

    rows = []
    all_stats = {}
    if cvode_available():
        cpu, err, all_stats["cvode"] = run_myoforge("cvode")
        rows.append(("myoforge CVODE + generated sparse LU, in C", cpu, err))
        cpu, err, all_stats["cvode_sundials_ops"] = run_myoforge("cvode", vector_ops="sundials")
        rows.append(("  the same, SUNDIALS' own vector operations", cpu, err))
        cpu, err, all_stats["cvode_klu"] = run_myoforge("cvode", linear_solver="klu")
        rows.append(("myoforge CVODE + KLU, in C", cpu, err))
    cpu, err, all_stats["lsoda"] = run_myoforge("lsoda")
    rows.append(("myoforge LSODA (SciPy), compiled kernels + Jacobian", cpu, err))
    direct = run_odeint_direct()
    rows.append(("  SciPy odeint called directly on the same kernels", *direct))
    lsoda_overhead = cpu / direct[0]
    mk = run_myokit()
    if mk is not None:
        rows.insert(0, ("Myokit CVODES (protocol edges)", *mk))
    rows.append(("SciPy LSODA on libcellml's Python code", *run_libcellml_python()))
    if not cvode_available():
        print("(CVODE backend not built: apt-get install libsundials-dev, then reinstall myoforge)")
    base_name, base_cpu = (rows[0][0], rows[0][1]) if mk is not None else (rows[-1][0], rows[-1][1])
    print(f"Shorten fast, 500 ms, 9 pulses, rtol {RTOL}, atol {ATOL}; error = max over states of |x - ref| / max|ref|")
    if mk is None:
        print("(Myokit not installed: pip install myokit; apt-get install libsundials-dev)")
    print(f"{'backend':55s} {'CPU s':>8s} {'max error':>10s} {'speed-up vs ' + base_name.split()[0]:>22s}")
    for name, c, e in rows:
        print(f"{name:55s} {c:8.3f} {e:10.2e} {base_cpu / c:21.1f}x")
    print(f"myoforge LSODA / direct odeint on the same kernels: {lsoda_overhead:.2f}x (the backend's own cost)")
    for name, st in all_stats.items():
        print(f"myoforge {name} statistics: {st}")
    if mk is not None and cvode_available():
        work_precision()


FRESH_J = {"jac_eval_frequency": 1, "lsetup_frequency": 5}


def work_precision():
    """Error against CPU time over rtol, atol fixed: the comparison at equal error."""
    print()
    print(f"work-precision (atol {ATOL}; CPU s / max error), fresh J = cvode_options {FRESH_J}")
    print(f"{'rtol':>8s} {'Myokit CVODES':>22s} {'myoforge CVODE':>22s} {'myoforge CVODE fresh J':>24s}")
    for rtol in (1e-5, 1e-6, 3e-7, 1e-7):
        mk = run_myokit(rtol)
        a = run_myoforge("cvode", rtol)
        b = run_myoforge("cvode", rtol, **FRESH_J)
        print(f"{rtol:8.0e} {mk[0]:11.3f} / {mk[1]:8.2e} {a[0]:11.3f} / {a[1]:8.2e} {b[0]:11.3f} / {b[1]:8.2e}")


if __name__ == "__main__":
    main()
