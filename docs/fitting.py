"""Fitting and sensitivities on the Shorten models (issue 18): the study behind docs/fitting.md.

    python3 docs/fitting.py [--quick]

1. The twin experiment: four parameters of Shorten fast (g_Cl_bar, g_K_bar, g_Na_bar, J_NaK_bar) perturbed
   by +20/-40/+50/-30 %, fitted back from the model's own vS and A_2 traces (the built-in 9-pulse
   stimulus), noise-free and with Gaussian noise of 1 % of each trace's range.
2. The slow-twitch model's single twitch: its features (A_2 time to peak, half-relaxation time, peak; the
   action potential's width at half amplitude), their normalised sensitivities d ln(feature) / d ln(p) to
   ten of the parameters the thesis set by hand, from the forward sensitivities by the implicit-function
   theorem (checked against re-simulation), and what the tau_K2 ambiguity of shorten_slow_parameters.md
   does to them.

Prints Markdown tables; docs/fitting.md quotes one run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from myoforge.runtime import Kernel, PulseTimes, simulate
from myoforge.runtime.fit import fit

ROOT = Path(__file__).resolve().parent.parent
G = "wal_environment/"
TWIN = [G + "g_Cl_bar", G + "g_K_bar", G + "g_Na_bar", G + "J_NaK_bar"]
FACTORS = (1.2, 0.6, 1.5, 0.7)
SLOW_PARAMETERS = [G + "C_m", G + "g_Na_bar", G + "g_K_bar", G + "G_K", G + "tau_K2", G + "tau_K",
                   "razumova/i2", "razumova/nu_SR", "razumova/k_T_on", "razumova/f_o"]


def twin(quick):
    k = Kernel("shorten_fast")
    p0 = k.parameters()
    truth = {n: p0[k.parameter_index(n)] for n in TWIN}
    t_end = 200.0 if quick else 500.0
    t = np.arange(1.0, t_end + 1e-9, 1.0)
    ref = simulate(k, t_end=t_end, t_eval=t, rtol=1e-10, atol=1e-12)
    start = {n: v * f for (n, v), f in zip(truth.items(), FACTORS)}
    print(f"## Twin experiment: Shorten fast, {t_end:g} ms, built-in stimulus, vS and A_2 every 1 ms\n")
    print("| data | parameter | truth | start | fitted | relative error | approx. s.e. (relative) |")
    print("|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(2026)
    rows = []
    for label, noise in (("noise-free", 0.0), ("1 % noise", 0.01)):
        target = {}
        for v in (G + "vS", "razumova/A_2"):
            x = ref[v]
            target[v] = (t, x + noise * np.ptp(x) * rng.standard_normal(x.shape))
        res = fit(k, target, TWIN, initial=start, rtol=1e-10, atol=1e-12, progress=False)
        rows.append((label, res))
        for n in TWIN:
            print(f"| {label} | {n.rsplit('/', 1)[1]} | {truth[n]:.6g} | {start[n]:.6g} | {res.values[n]:.8g} | "
                  f"{res.values[n] / truth[n] - 1:+.1e} | {res.standard_errors[n] / truth[n]:.1e} |")
    print()
    for label, res in rows:
        print(f"- {label}: {res.iterations} iterations, {res.evaluations} simulations with 4 sensitivities, "
              f"{res.seconds:.2f} s ({res.seconds_per_iteration:.3f} s per iteration); final cost {res.cost:.3g}, "
              f"RMS scaled residual {res.rms:.3g}; {res.message}")
    print()


def crossing(t, x, level, i0, i1, rising):
    """The interpolated time in [t[i0], t[i1]] where x crosses level (upwards if rising), and its index."""
    seg = x[i0:i1 + 1] - level
    hit = np.flatnonzero((seg[:-1] < 0) & (seg[1:] >= 0)) if rising else np.flatnonzero((seg[:-1] > 0) & (seg[1:] <= 0))
    if not len(hit):
        raise ValueError("no crossing")
    j = i0 + int(hit[0])
    w = (level - x[j]) / (x[j + 1] - x[j])
    return t[j] + w * (t[j + 1] - t[j]), j, w


def features(t, x, s, t_stim, xdot):
    """Time to peak, half-relaxation time and peak of x after t_stim, each with d/dp (rows of s: times).

    Implicit-function theorem: at the peak xdot = 0, so d t_peak/dp = -sdot(t_peak) / xddot(t_peak) and
    d x_peak/dp = s(t_peak); at the half-relaxation time x(t_h) = x0 + (x_peak - x0)/2, so
    d t_h/dp = -(s(t_h) - (s_peak + s0)/2) / xdot(t_h)."""
    i_s = int(np.searchsorted(t, t_stim))
    ip = i_s + int(np.argmax(x[i_s:]))
    sdot = np.gradient(s, t, axis=0)
    xddot = np.gradient(xdot, t)
    tp, xp, sp = t[ip], x[ip], s[ip]
    dtp = -sdot[ip] / xddot[ip]
    x0, s0 = x[i_s], s[i_s]
    level = x0 + 0.5 * (xp - x0)
    th, j, w = crossing(t, x, level, ip, len(t) - 1, rising=False)
    sh = (1 - w) * s[j] + w * s[j + 1]
    xdh = (1 - w) * xdot[j] + w * xdot[j + 1]
    dth = -(sh - 0.5 * (sp + s0)) / xdh
    return {"time to peak": (tp - t_stim, dtp), "half-relaxation time": (th - tp, dth - dtp), "peak": (xp, sp)}


def ap_width(t, v, s, t_stim, vdot):
    i_s = int(np.searchsorted(t, t_stim))
    ip = i_s + int(np.argmax(v[i_s:]))
    v0, s0 = v[i_s], s[i_s]
    level = v0 + 0.5 * (v[ip] - v0)
    ds_level = 0.5 * (s[ip] + s0)
    out = []
    for i0, i1, rising in ((i_s, ip, True), (ip, len(t) - 1, False)):
        tc, j, w = crossing(t, v, level, i0, i1, rising)
        sc = (1 - w) * s[j] + w * s[j + 1]
        vd = (1 - w) * vdot[j] + w * vdot[j + 1]
        out.append((tc, -(sc - ds_level) / vd))
    return out[1][0] - out[0][0], out[1][1] - out[0][1]


def slow_twitch(quick):
    from myoforge.codegen import compile_model

    t_stim, amplitude, width = 10.0, 150.0, 0.5
    path = ROOT / "cellml_models" / "shorten_slow.cellml"
    roles = {"voltage": G + "vS", "stimulus": G + "I_HH", "capacitance": G + "C_m",
             "crossbridge_a1": "razumova/A_1", "crossbridge_a2": "razumova/A_2"}
    t0 = time.perf_counter()
    k = Kernel(compile_model(path, inputs=[G + "I_HH"], parameters=SLOW_PARAMETERS, roles=roles))
    compile_s = time.perf_counter() - t0
    stim = {G + "I_HH": PulseTimes([t_stim], amplitude, width)}
    t_end = 400.0 if quick else 800.0

    def run(params=None, sens=True, dt=0.02):
        t = np.arange(0.0, t_end + 1e-9, dt)
        return simulate(k, t_end=t_end, t_eval=t, inputs=stim, parameters=params, rtol=1e-9, atol=1e-11,
                        sensitivities=SLOW_PARAMETERS if sens else None)

    def measured(r):
        t = r.t
        a2 = r["razumova/A_2"]
        v = r[G + "vS"]
        rates = np.array([k.module.rhs(float(t[m]), r.states[m], r.parameters, r.inputs[m])
                          for m in range(len(t))])
        ia, iv = k.state_index("razumova/A_2"), k.state_index(G + "vS")
        sa = np.column_stack([r.sensitivity("razumova/A_2", p) for p in SLOW_PARAMETERS]) if r.sensitivity_names else None
        sv = np.column_stack([r.sensitivity(G + "vS", p) for p in SLOW_PARAMETERS]) if r.sensitivity_names else None
        z = np.zeros((len(t), len(SLOW_PARAMETERS)))
        f = features(t, a2, sa if sa is not None else z, t_stim, rates[:, ia])
        f["AP width at half amplitude"] = ap_width(t, v, sv if sv is not None else z, t_stim, rates[:, iv])
        return f

    t0 = time.perf_counter()
    base = run()
    sim_s = time.perf_counter() - t0
    f = measured(base)
    p = base.parameters
    print(f"## Slow-twitch single twitch (one {width:g} ms pulse of {amplitude:g} at t = {t_stim:g} ms)\n")
    print(f"Compiled with {len(SLOW_PARAMETERS)} parameters in {compile_s:.1f} s; the run with their "
          f"{len(SLOW_PARAMETERS)} sensitivities took {sim_s:.2f} s.\n")
    print("| feature | value |")
    print("|---|---|")
    units = {"time to peak": "ms", "half-relaxation time": "ms", "peak": "uM (A_2)", "AP width at half amplitude": "ms"}
    for name, (value, _) in f.items():
        print(f"| {name} | {value:.4g} {units[name]} |")
    print("\nNormalised sensitivities d ln(feature) / d ln(p):\n")
    print("| parameter | value | " + " | ".join(f) + " |")
    print("|---|---|" + "---|" * len(f))
    for i, name in enumerate(SLOW_PARAMETERS):
        cells = [f"{d[i] * p[i] / v:+.3f}" for v, d in f.values()]
        print(f"| {name} | {p[i]:.6g} | " + " | ".join(cells) + " |")

    # the derivatives by re-simulation (central, 1 % of the parameter), for two parameters
    print("\nCheck against re-simulation (central differences, +-1 %):\n")
    print("| parameter | feature | from sensitivities | re-simulated |")
    print("|---|---|---|---|")
    for name in (G + "tau_K2", "razumova/i2"):
        i = SLOW_PARAMETERS.index(name)
        hi, lo = p.copy(), p.copy()
        hi[i] *= 1.01
        lo[i] *= 0.99
        fh, fl = measured(run(hi, sens=False)), measured(run(lo, sens=False))
        for feat, (v, d) in f.items():
            fd = (fh[feat][0] - fl[feat][0]) / (0.02 * p[i])
            print(f"| {name} | {feat} | {d[i]:.5g} | {fd:.5g} |")

    i = SLOW_PARAMETERS.index(G + "tau_K2")
    alt = p.copy()
    alt[i] = 559.0 * 0.2 / 0.00174  # the alternative reading of Table A.1 (shorten_slow_parameters.md)
    fa = measured(run(alt, sens=False))
    print(f"\nThe tau_K2 ambiguity: {p[i]:.6g} (applied) against {alt[i]:.6g} (the other reading):\n")
    print("| feature | applied | other reading | linear prediction from the sensitivity |")
    print("|---|---|---|---|")
    for feat, (v, d) in f.items():
        print(f"| {feat} | {v:.5g} | {fa[feat][0]:.5g} | {v + d[i] * (alt[i] - p[i]):.5g} |")
    print()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter traces")
    args = ap.parse_args()
    twin(args.quick)
    slow_twitch(args.quick)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
