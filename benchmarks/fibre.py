"""Fibre benchmark: the batched implicit reaction step against per-node LSODA and explicit Heun.

    python3 benchmarks/fibre.py            # 32 mm at 0.0625 mm (513 nodes), 30 ms: a few minutes
    python3 benchmarks/fibre.py --quick    # 8 ms (the AP is measured over a shorter stretch)
    python3 benchmarks/fibre.py --work-precision   # also CV error against cost, several splittings and dt
    python3 benchmarks/fibre.py --murf --murf-repeat 2 --heun-ms 500   # the whole-muscle MURFs, 500 ms trains:
                                   # fixed, adaptive and Heun (--stimulus-step reaction: the thesis' split)
    python3 benchmarks/fibre.py --murf-pairs 5   # the MURFs' CPU ratio alone: 5 back-to-back fixed/adaptive pairs

One core (the script pins itself to CPU 0 where it can).  Every path uses the
same fibre: the thesis' tissue parameters, Godunov splitting at dt = 0.01 ms,
implicit-Euler diffusion, lagged phi_e.  Only the reaction step differs:

* implicit: SDIRK2 on all nodes in one C call per step (the default);
  also shown with Strang splitting, Crank-Nicolson and the implicit phi_e
  coupling (second order in time; not part of the ratios);
* (a) per-node LSODA: SciPy's odeint on the compiled kernels, node by node,
  restarted every splitting step (what the thesis did; rtol 1e-6, atol 1e-8);
* (b) explicit Heun on the batch RHS, in C, at the largest stable sub-step
  (found here by trying 10, 20, 30, ... sub-steps per 0.01 ms on the first
  4 ms, which contain the stimulus and the upstroke).

Printed: wall and CPU time, time per node per simulated ms, the split into
reaction / diffusion / phi_e, the CV of each path (so the ratios are at equal
CV accuracy), the speed ratios, and the implicit path's cost against its own
kernel calls (cells x calls x per-cell kernel time, measured here at the
block size the stepper uses).
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: no idle BLAS threads spinning in the CPU time
import time
import timeit

import numpy as np

from myoforge.runtime import Kernel
from myoforge.runtime.errors import IntegrationError
from myoforge.runtime.fibre import simulate_fibre

MODEL = "shorten_fast"


def pin_one_core():
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        return True
    except (AttributeError, OSError):
        return False


def run(duration, dt=0.01, **opts):
    r = simulate_fibre(MODEL, duration, length=32.0, dx=0.0625, dt=dt, dt_record=0.5, **opts)
    try:
        cv = r.conduction_velocity(4.0, min(4.0 + 1.6 * (duration - 4.0), 28.0))
    except ValueError:
        cv = float("nan")
    return r, cv


def kernel_times(block):
    """Per-cell seconds of rhs, jac, factor and solve at ``block`` cells per call."""
    k = Kernel(MODEL)
    mod = k.module
    n = block
    Y = np.ascontiguousarray(np.repeat(k.initial_state()[:, None], n, 1))
    P = np.ascontiguousarray(np.repeat(k.parameters()[:, None], n, 1))
    U = np.zeros((mod.N_INPUTS, n))
    f = np.empty_like(Y)
    jv = mod.jacobian_batch(0.0, Y, P, U)
    lu = np.empty((mod.LU_NNZ, n))
    g = np.full(n, 0.003)
    out = {}
    for name, fn in [("rhs", lambda: mod.rhs_batch(0.0, Y, P, U, out=f)),
                     ("jac", lambda: mod.jacobian_batch(0.0, Y, P, U, out=jv)),
                     ("factor", lambda: mod.lu_factor_batch(g, jv, out=lu)),
                     ("solve", lambda: mod.lu_solve_batch(lu, f))]:
        # many calls in a loop: the Python call overhead (~0.3 us) is small against 64 cells
        num = 2000
        out[name] = min(timeit.repeat(fn, number=num, repeat=5)) / num / n
    return out


def work_precision(duration):
    """CV error against the dt-converged CV (Strang + Crank-Nicolson + implicit coupling at dt = 0.0025 ms) vs cost."""
    ref_r, ref = run(duration, reaction="sdirk2", splitting="strang", theta=0.5, coupling="implicit", dt=0.0025)
    print()
    print(f"work-precision: reference CV {ref:.5f} m/s (SDIRK2, Strang, Crank-Nicolson, implicit coupling, "
          f"dt = 0.0025 ms; {ref_r.stats['cpu_seconds']:.1f} s)")
    print("| path | dt ms | CPU s | CV m/s | CV error % |")
    print("|---|---|---|---|---|")
    cases = [("implicit, Godunov", dict(reaction="sdirk2"), (0.01, 0.005)),
             ("implicit, Strang + CN + implicit coupling", dict(reaction="sdirk2", splitting="strang", theta=0.5,
                                                                coupling="implicit"), (0.05, 0.025, 0.01)),
             ("Heun (30 sub-steps per 0.01 ms), Godunov", dict(reaction="heun"), (0.01,)),
             ("Heun (30 sub-steps per 0.01 ms), Strang + CN + implicit coupling",
              dict(reaction="heun", splitting="strang", theta=0.5, coupling="implicit"), (0.01,))]
    for name, opts, dts in cases:
        for dt in dts:
            o = dict(opts)
            if o["reaction"] == "heun":
                o["reaction_substeps"] = max(int(round(30 * dt / 0.01)), 1)  # a merged Strang call spans dt too
            r, cv = run(duration, dt=dt, **o)
            print(f"| {name} | {dt} | {r.stats['cpu_seconds']:.2f} | {cv:.5f} | {abs(cv - ref) / ref * 100:.3f} |",
                  flush=True)


MURF_TRAINS = (("shorten_slow", 10.0), ("shorten_fast", 40.0))  # the models and firing rates of the MURF trains


def murf_case(hz, duration):
    """The MURF a whole-muscle run uses (32 mm at 0.0625 mm, centre stimulus) and its train's firing times."""
    from myoforge.runtime.fibre import FibreParameters

    p = FibreParameters(length=32.0, dx=0.0625, stimulus_node="centre")
    return p, tuple(np.arange(0.0, duration, 1000.0 / hz) + 0.5)


def murf_trains(duration, heun_ms, repeat=1, stimulus_step="diffusion"):
    """The MURFs a whole-muscle run uses (32 mm, centre-stimulated, 10 Hz slow and 40 Hz fast trains): fixed
    dt = 0.01 against adaptive multirate steps (Fibre.run(adaptive=True)) and explicit Heun at its stable
    sub-step, each against a fine fixed-step reference (dt = 0.005 ms).  Errors: max over nodes and 1-ms
    samples of |A - A_ref| / range(A_ref), for A_1 and A_2; CV relative.  Heun runs ``heun_ms`` ms only (its
    CPU time is scaled to the full duration for the ratio; its error is over its own span).  ``repeat``: the fixed
    and adaptive runs are repeated, alternating, and the least CPU time of each is reported.  ``stimulus_step``:
    the splitting step that gets the pulse in every run, the reference's included (Fibre(stimulus_step=...);
    "reaction" is the thesis' split, under which the stimulated node converges only at first order in dt and
    the dt 0.005 reference is 0.7 % from a dt 0.0025 run there; docs/fibre.md)."""
    from myoforge.runtime.fibre import Fibre

    print()
    print(f"MURF trains, 32 mm, 513 nodes, centre stimulus, {duration:g} ms, the pulse in the {stimulus_step} step; "
          "errors against fixed dt = 0.005 ms" + (f"; fixed and adaptive CPU: the least of {repeat} runs" if repeat > 1
                                                  else ""))
    print("| model, train | scheme | CPU s | x fixed | A_1 err % | A_2 err % | CV err % |")
    print("|---|---|---|---|---|---|---|")
    notes = []
    where = []  # the same errors without the stimulated node, and of the fibre-mean A
    for model, hz in MURF_TRAINS:
        p, firing = murf_case(hz, duration)

        def go(span=duration, dt=0.01, **kw):
            t0 = time.process_time()
            r = Fibre(model, p, dt=dt, stimulus_step=stimulus_step,
                      **{k: v for k, v in kw.items() if k in ("reaction", "reaction_substeps")}).run(
                span, firing_times=[f for f in firing if f < span], dt_record=1.0,
                **{k: v for k, v in kw.items() if k in ("adaptive", "dv_max", "dt_max", "da_max", "dt_stimulated")})
            return r, time.process_time() - t0

        ref, _ = go(dt=0.005)
        ref_short = None
        rows = [("fixed dt 0.01", *go()), ("adaptive", *go(adaptive=True))]
        # session 16's scheme (the reaction steps from V's rate alone), and with the stimulated block's steps as long
        # as the resting blocks' too (what its short steps, dt_stimulated, buy)
        extra = [("adaptive, no da_max (session 16)", *go(adaptive=True, da_max=None)),
                 ("adaptive, no da_max, dt_stimulated 0.5 ms", *go(adaptive=True, da_max=None, dt_stimulated=0.5))]
        for _ in range(repeat - 1):  # the least CPU of ``repeat`` runs each, alternating (noisy hosts)
            for i, kw in enumerate(({}, {"adaptive": True})):
                r_again, cpu_again = go(**kw)
                rows[i] = (rows[i][0], r_again, min(rows[i][2], cpu_again))
        for nsub in (30, 40, 60, 80, 120, 160):  # the fewest Heun sub-steps per 0.01 ms that stay stable
            try:
                r_h, cpu_h = go(span=heun_ms, reaction="heun", reaction_substeps=nsub)
                break
            except IntegrationError:
                continue
        else:
            raise SystemExit(f"{model}: Heun unstable up to 160 sub-steps per 0.01 ms")
        fixed_cpu = rows[0][2]
        for label, r, cpu in rows + extra + [(f"Heun, {nsub} sub-steps ({heun_ms:g} ms)", r_h,
                                               cpu_h * duration / heun_ms)]:
            m = len(r.t_murf)
            if m != len(ref.t_murf):
                ref_short = ref_short or {n: ref.murf[n][:m] for n in ref.murf}
                base = ref_short
            else:
                base = ref.murf
            errs = [100 * np.max(np.abs(r.murf[n] - base[n])) / (base[n].max() - base[n].min()) for n in base]
            off = np.arange(p.n_nodes()) != r.stimulus_node
            rest = [100 * np.max(np.abs(r.murf[n] - base[n])[:, off]) / (base[n].max() - base[n].min()) for n in base]
            mean = [100 * np.max(np.abs(r.murf[n].mean(axis=1) - base[n].mean(axis=1)))
                    / np.ptp(base[n].mean(axis=1)) for n in base]
            where.append(f"| {model} {hz:g} Hz | {label} | {rest[0]:.3f} | {rest[1]:.3f} | {mean[0]:.3f} | {mean[1]:.3f} |")
            try:
                cv = 100 * (r.conduction_velocity() / ref.conduction_velocity() - 1)
            except ValueError:
                cv = float("nan")
            print(f"| {model} {hz:g} Hz | {label} | {cpu:.1f} | {fixed_cpu / cpu:.2f} | {errs[0]:.3f} | {errs[1]:.3f} | "
                  f"{cv:+.3f} |", flush=True)
        (_, fx, _), (_, ad, _) = rows
        vs = [100 * np.max(np.abs(ad.murf[n] - fx.murf[n])) / (fx.murf[n].max() - fx.murf[n].min()) for n in fx.murf]
        try:
            cv = f"{100 * (ad.conduction_velocity() / fx.conduction_velocity() - 1):+.4f} %"
        except ValueError:  # a train too short for the wave to cross the CV window
            cv = "n/a"
        notes.append(f"{model} {hz:g} Hz: adaptive against fixed dt 0.01: A_1 {vs[0]:.3f} %, A_2 {vs[1]:.3f} % of "
                     f"range, CV {cv}")
    print()
    print("Where the errors are: the same maxima without the stimulated node, and the error of the fibre-mean A "
          "(% of its range)")
    print("| model, train | scheme | A_1 err % off the stimulated node | A_2 | fibre-mean A_1 err % | A_2 |")
    print("|---|---|---|---|---|---|")
    for line in where:
        print(line)
    for line in notes:
        print(line)


def murf_pairs(duration, pairs, stimulus_step="diffusion"):
    """The CPU ratio of the MURF trains alone, as pairs: ``pairs`` fixed/adaptive pairs per train, each pair
    run back to back (the order alternating), so that the host's drift over minutes shifts both runs of a
    pair; the pair ratios and their median.  Also the ratio of the right-hand-side evaluations (cells x
    calls), which does not depend on the host."""
    from myoforge.runtime.fibre import Fibre

    print()
    print(f"MURF trains, {duration:g} ms, the pulse in the {stimulus_step} step: {pairs} fixed/adaptive pairs each")
    print("| model, train | fixed CPU s | adaptive CPU s | pair ratios | median | RHS evaluations ratio |")
    print("|---|---|---|---|---|---|")
    for model, hz in MURF_TRAINS:
        p, firing = murf_case(hz, duration)
        cpu = {"fixed": [], "adaptive": []}
        rhs = {}
        for i in range(pairs):
            order = ("fixed", "adaptive") if i % 2 == 0 else ("adaptive", "fixed")
            for kind in order:
                t0 = time.process_time()
                r = Fibre(model, p, stimulus_step=stimulus_step).run(duration, firing_times=firing, dt_record=1.0,
                                                                     adaptive=kind == "adaptive")
                cpu[kind].append(time.process_time() - t0)
                rhs[kind] = r.stats["reaction_rhs_cells"]
        ratios = [f / a for f, a in zip(cpu["fixed"], cpu["adaptive"])]
        print(f"| {model} {hz:g} Hz | {min(cpu['fixed']):.1f}-{max(cpu['fixed']):.1f} | "
              f"{min(cpu['adaptive']):.1f}-{max(cpu['adaptive']):.1f} | {', '.join(f'{x:.2f}' for x in ratios)} | "
              f"{np.median(ratios):.2f} | {rhs['fixed'] / rhs['adaptive']:.2f} |", flush=True)


def reaction_against_splitting(duration):
    """Whether a more accurate reaction step brings the fast MURF (40 Hz, centre stimulus) closer to the
    fine references: SDIRK2 with one step per dt = 0.01, with 4 sub-steps, and Heun with 40, each against
    fixed-step runs at dt 0.005 and 0.0025 (all Godunov, the thesis' split of the pulse; the maximum over
    nodes and 1-ms samples of |A_1 - A_1,ref| / range).  If the reaction step's error mattered, the
    sub-stepped runs would be closer."""
    from myoforge.runtime.fibre import Fibre, FibreParameters

    p = FibreParameters(length=32.0, dx=0.0625, stimulus_node="centre")
    firing = tuple(np.arange(0.0, duration, 25.0) + 0.5)

    def go(dt=0.01, **kw):
        return Fibre("shorten_fast", p, dt=dt, stimulus_step="reaction", **kw).run(duration, firing_times=firing,
                                                                                 dt_record=1.0)

    refs = {dt: go(dt) for dt in (0.005, 0.0025)}

    def err(r, ref):  # A_1: the first recorded crossbridge state
        name = next(iter(ref.murf))
        return 100 * np.max(np.abs(r.murf[name] - ref.murf[name])) / np.ptp(ref.murf[name])

    print()
    print(f"The reaction step against the splitting: fast MURF, 40 Hz, {duration:g} ms, Godunov dt = 0.01; A_1 error %")
    print("| reaction | against dt 0.005 | against dt 0.0025 |")
    print("|---|---|---|")
    print(f"| (dt 0.005 itself) | | {err(refs[0.005], refs[0.0025]):.3f} |")
    for label, kw in (("SDIRK2, 1 step", {}), ("SDIRK2, 4 sub-steps", {"reaction_substeps": 4}),
                      ("Heun, 40 sub-steps", {"reaction": "heun", "reaction_substeps": 40})):
        r = go(**kw)
        print(f"| {label} | {err(r, refs[0.005]):.3f} | {err(r, refs[0.0025]):.3f} |", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="8 ms instead of 30")
    ap.add_argument("--murf", action="store_true",
                    help="only the MURF trains (10 Hz slow, 40 Hz fast, 500 ms): fixed, adaptive and Heun")
    ap.add_argument("--murf-ms", type=float, default=500.0, help="length of the MURF trains (default 500)")
    ap.add_argument("--murf-repeat", type=int, default=1,
                    help="run fixed and adaptive this many times, alternating, and report the least CPU of each")
    ap.add_argument("--murf-pairs", type=int, default=None, metavar="N",
                    help="only: N fixed/adaptive pairs of each MURF train, run back to back, and the median CPU "
                         "ratio (with the ratio of right-hand-side evaluations)")
    ap.add_argument("--stimulus-step", choices=("diffusion", "reaction"), default="diffusion",
                    help="with --murf: the splitting step that gets the pulse in every run (default diffusion; "
                         "reaction: the thesis' split, session 16's tables)")
    ap.add_argument("--heun-ms", type=float, default=None,
                    help="how long the MURFs' Heun runs are (default: the train's length, at most 50 ms; "
                         "its error is comparable with the others' only at the full length)")
    ap.add_argument("--reaction-study-ms", type=float, default=None,
                    help="only: does a more accurate reaction step bring the 40 Hz MURF closer to fine references? "
                         "(SDIRK2 with 1 and 4 sub-steps, Heun with 40, over this many ms; docs/fibre.md used 100)")
    ap.add_argument("--work-precision", action="store_true",
                    help="also: CV error against a dt-converged reference vs CPU time, for several splittings and dt")
    args = ap.parse_args()
    pinned = pin_one_core()
    if args.reaction_study_ms:
        reaction_against_splitting(args.reaction_study_ms)
        return
    if args.murf_pairs:
        print(f"{'pinned to one core' if pinned else 'not pinned'}")
        murf_pairs(args.murf_ms, args.murf_pairs, stimulus_step=args.stimulus_step)
        return
    if args.murf:
        print(f"{'pinned to one core' if pinned else 'not pinned'}")
        heun_ms = args.heun_ms if args.heun_ms is not None else min(args.murf_ms, 50.0)
        murf_trains(args.murf_ms, heun_ms=min(heun_ms, args.murf_ms), repeat=max(args.murf_repeat, 1),
                    stimulus_step=args.stimulus_step)
        return
    duration = 8.0 if args.quick else 30.0
    nodes = 513
    print(f"fast fibre, 32 mm at 0.0625 mm ({nodes} nodes), {duration} ms, Godunov dt = 0.01 ms; "
          f"{'pinned to one core' if pinned else 'not pinned'}")

    rows = []
    r_imp, cv_imp = run(duration, reaction="sdirk2")
    rows.append(("implicit batch (SDIRK2, C)", r_imp, cv_imp))
    r_str, cv_str = run(duration, reaction="sdirk2", splitting="strang", theta=0.5, coupling="implicit")
    rows.append(("implicit batch, Strang + Crank-Nicolson (2nd order)", r_str, cv_str))

    # (b) the largest stable Heun sub-step
    nsub = None
    for trial in range(10, 201, 10):
        try:
            run(4.0, reaction="heun", reaction_substeps=trial)
            nsub = trial
            break
        except IntegrationError:
            continue
    if nsub is None:
        raise SystemExit("Heun was unstable up to 200 sub-steps per 0.01 ms")
    r_heun, cv_heun = run(duration, reaction="heun", reaction_substeps=nsub)
    rows.append((f"(b) explicit Heun (C), h = {0.01 / nsub:.2e} ms", r_heun, cv_heun))

    r_lsoda, cv_lsoda = run(duration, reaction="lsoda", lsoda_tol=(1e-6, 1e-8))
    rows.append(("(a) per-node LSODA (SciPy)", r_lsoda, cv_lsoda))

    print()
    # the compiled step (LAPACK factors) does the diffusion and the phi_e solve in one call: their time is one column
    print("| path | wall s | CPU s | us per node per ms | reaction s | diffusion + phi_e s | CV m/s |")
    print("|---|---|---|---|---|---|---|")
    for name, r, cv in rows:
        s = r.stats
        per = s["cpu_seconds"] / nodes / duration * 1e6
        print(f"| {name} | {s['wall_seconds']:.2f} | {s['cpu_seconds']:.2f} | {per:.2f} | {s['reaction']:.2f} | "
              f"{s['diffusion'] + s['extracellular']:.3f} | {cv:.4f} |")
    base = r_imp.stats["cpu_seconds"]
    print()
    print(f"speed-up of the implicit batch path: {r_lsoda.stats['cpu_seconds'] / base:.1f}x against (a) per-node LSODA, "
          f"{r_heun.stats['cpu_seconds'] / base:.1f}x against (b) Heun at its largest stable step")
    print(f"CV differences: (a) {abs(cv_lsoda - cv_imp) / cv_lsoda * 100:.3f} %, (b) {abs(cv_heun - cv_imp) / cv_heun * 100:.3f} %")

    if args.work_precision:
        work_precision(duration)

    s = r_imp.stats
    # the cheapest per-cell time of each kernel over block sizes (so the ratio below is not flattered
    # by Python call overhead in the measurement)
    per_size = [kernel_times(b) for b in (16, 64, 128)]
    kt = {name: min(t[name] for t in per_size) for name in per_size[0]}
    cost = (s["reaction_rhs_cells"] * kt["rhs"] + s["reaction_jacobian_cells"] * kt["jac"]
            + s["reaction_factor_cells"] * kt["factor"] + s["reaction_solve_cells"] * kt["solve"])
    steps = s["steps"]
    print()
    print("per-cell kernel times (best of 16, 64, 128 cells per call): " + ", ".join(f"{k} {v * 1e6:.3f} us" for k, v in kt.items()))
    print(f"implicit path: {s['reaction_newton_iterations']} block Newton iterations, "
          f"{s['reaction_rhs_cells'] / (nodes * steps):.2f} RHS and {s['reaction_jacobian_cells'] / (nodes * steps):.2f} "
          f"Jacobian evaluations per node per step, {s['reaction_halvings']} halved block steps")
    print(f"kernel calls would cost {cost:.2f} s; the reaction step took {s['reaction']:.2f} s: "
          f"{s['reaction'] / cost:.2f}x its own kernel calls")


if __name__ == "__main__":
    main()
