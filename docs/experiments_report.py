"""docs/experiments.md from the finished runs of docs/experiments.py (one section per chapter-5 experiment).

Every number in the report is computed here from the runs' force.csv and run.json; the thesis' numbers are
quoted from its text (docs/experiments_prose.py, with whether and why each reproduces).  How forces are normalised is said where it
matters (5.4).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from experiments_prose import PROSE

THESIS_R2 = {"5.2.2": {"2000 um": 0.9884, "1000 um": 0.9950, "500 um": 0.9958},
             "5.2.3": {"10 units": 0.9884, "30 units": 0.9967, "50 units": 0.9972}}
THESIS_522 = {"2000 um": (903, 0.553), "1000 um": (3565, 0.609), "500 um": (14577, 0.618)}
THESIS_54 = {"Inv. Norm.": (0.027, 0.023), "Inv. Slow": (0.029, 0.027), "Inv. New": (0.056, 0.053)}


def _fmt(v, d=3):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{d}f}"


def _ms(values, d=3):
    from myoforge.runtime.muscle.study import mean_sd

    values = list(values)
    if not values:
        return "-"
    if len(values) == 1:
        return _fmt(values[0], d)
    m, s = mean_sd(values)
    return f"{m:.{d}f} ± {s:.{d}f}"


def _plot(path, title, curves, ylabel="force |F| [N]", fits=True, panels=None):
    """curves: [(label, t, y)]: the traces, and their 6th-order fits dashed.  ``panels``: [(panel title,
    word)]: one panel per entry with the curves whose label contains the word (same y axis), so that no
    panel holds more curves than there are distinct colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from myoforge.runtime.muscle.study import fitted

    groups = [(title, curves)] if not panels else \
        [(name, [c for c in curves if word in c[0]]) for name, word in panels]
    fig, axes = plt.subplots(1, len(groups), figsize=(8 if len(groups) == 1 else 12, 4.2), sharey=True,
                             squeeze=False)
    for ax, (name, group) in zip(axes[0], groups):
        for i, (label, t, y) in enumerate(group):
            colour = f"C{i % 10}"
            ax.plot(t, y, color=colour, lw=1.0, label=label)
            if fits:
                ax.plot(t, fitted(t, y), color=colour, lw=0.9, ls="--")
        ax.set_xlabel("time [ms]")
        ax.legend(fontsize=7, loc="upper left")
        if panels:
            ax.set_title(name, fontsize=9)
    note = "  (dashed: 6th-order fits, eq. 5.1)" if fits else ""
    if panels:
        fig.suptitle(title + note, fontsize=9)
    else:
        axes[0][0].set_title(title + note, fontsize=9)
    axes[0][0].set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _wall(records) -> tuple[float, dict]:
    total, counts = 0.0, {"run": 0, "shared": 0, "from_cache": 0}
    for by_seed in records.values():
        for r in by_seed.values():
            t = r.info["timings_s"]
            total += t.get("structure", 0.0) + t.get("run_wall", 0.0)
            for k, v in t.get("murf_intervals", {}).items():
                counts[k] += v
    return total, counts


def _common_rows(study, records):
    from myoforge.runtime.muscle.study import fluctuation, r_squared

    rows = ["| run | seeds | fibres | initial N | peak N | final N | R^2 (eq. 5.2) | ripple |",
            "|---|---|---|---|---|---|---|---|"]
    for run in study.runs:
        rs = list(records.get(run.label, {}).values())
        if not rs:
            rows.append(f"| {run.label} | not run | | | | | | |")
            continue
        rows.append(f"| {run.label} | {len(rs)} | {rs[0].info['fibres']} | {_ms(r.force[0] for r in rs)} | "
                    f"{_ms(r.force.max() for r in rs)} | {_ms(r.force[-1] for r in rs)} | "
                    f"{_ms((r_squared(r.t, r.force) for r in rs), 4)} | {_ms(fluctuation(r.t, r.force) for r in rs)} |")
    return rows


# -- one function per experiment: (lines of markdown) -----------------------------------------------------

def _s521(study, rec):
    from myoforge.runtime.muscle.study import relative_difference

    a, b = rec.get("6.25 mm", {}), rec.get("0.625 mm", {})
    out = []
    for seed in sorted(set(a) & set(b)):
        mx, mean = relative_difference(a[seed].force, b[seed].force)
        out.append(f"- Seed {seed}: 6.25 mm against 0.625 mm, |dF| / F: **maximum {100 * mx:.2f} %, mean "
                   f"{100 * mean:.2f} %** (thesis: 2.4 %, < 1 %).  "
                   f"{'Reproduces' if mx < 0.05 and mean < 0.01 else 'Does not reproduce'}: the coarse grid "
                   f"samples the MURFs at 10x fewer points ({a[seed].info['grid_points']} against "
                   f"{b[seed].info['grid_points']} grid points).")
    return out


def _s522(study, rec):
    from myoforge.runtime.muscle.study import mean_sd, r_squared

    out = ["| diameter | fibres (ours) | fibres (thesis) | final force / 2000 um's (per seed, mean ± sd) | "
           "thesis ratio | R^2 | thesis R^2 |", "|---|---|---|---|---|---|---|"]
    ref = rec.get("2000 um", {})
    trends = []
    for label, (nf, force) in THESIS_522.items():
        rs = rec.get(label, {})
        if not rs:
            continue
        ratios = [rs[s].force[-1] / ref[s].force[-1] for s in rs if s in ref]
        trends.append((label, ratios))
        out.append(f"| {label} | {next(iter(rs.values())).info['fibres']} | {nf} | {_ms(ratios)} | "
                   f"{force / THESIS_522['2000 um'][1]:.3f} | {_ms((r_squared(r.t, r.force) for r in rs.values()), 4)} | "
                   f"{THESIS_R2['5.2.2'][label]} |")
    if len(trends) == 3 and all(trends[i][1] for i in range(3)):
        m = [mean_sd(r)[0] for _, r in trends]
        rising = m[1] > 1.0 and m[2] > m[1]
        out += ["", f"Final force relative to the 2000 um muscle of the same seed: {m[1]:.3f} (1000 um), "
                f"{m[2]:.3f} (500 um); thesis 1.101, 1.118.  The thesis' trend (force rising as the diameter "
                f"falls) {'shows' if rising else 'does not show'} here."]
    return out


def _s523(study, rec):
    from myoforge.runtime.muscle.study import inflection_times, mean_sd, r_squared

    out = ["| units | R^2 per seed | R^2 mean ± sd | thesis R^2 | final force / 10 units' | fit turns from convex to "
           "concave at, per seed |", "|---|---|---|---|---|---|"]
    ref = rec.get("10 units", {})
    means = []
    for run in study.runs:
        rs = rec.get(run.label, {})
        if not rs:
            continue
        r2 = [r_squared(r.t, r.force) for r in rs.values()]
        means.append(mean_sd(r2)[0])
        ratios = [rs[s].force[-1] / ref[s].force[-1] for s in rs if s in ref]
        infl = []
        for r in rs.values():
            ts = inflection_times(r.t, r.force)
            infl.append(" and ".join(f"{x:.0f}" for x in ts) if ts else "none")
        out.append(f"| {run.label} | {', '.join(f'{x:.4f}' for x in r2)} | {_ms(r2, 4)} | "
                   f"{THESIS_R2['5.2.3'][run.label]} | {_ms(ratios)} | {'; '.join(infl)} ms |")
    if len(means) == 3:
        out += ["", f"R^2 {'rises' if means[0] < means[1] < means[2] else 'does not rise monotonically'} with the "
                f"number of units ({means[0]:.4f}, {means[1]:.4f}, {means[2]:.4f}; thesis 0.9884, 0.9967, 0.9972)."]
    return out


def _s531(study, rec):
    from myoforge.runtime.muscle.study import fluctuation

    get = {k: next(iter(v.values())) for k, v in rec.items() if v}
    if not {"100 % fast", "100 % slow"} <= set(get):
        return []
    fast, slow = get["100 % fast"], get["100 % slow"]
    out = ["| muscle | final / peak | ripple | final between fast and slow | least-squares mix of the fast and "
           "slow traces | residual RMS / mean force |", "|---|---|---|---|---|---|"]
    A = np.column_stack([fast.force, slow.force])
    for label in ("100 % fast", "100 % slow", "normal (70 % slow)", "normal, no weighting"):
        r = get.get(label)
        if r is None:
            continue
        row = f"| {label} | {r.force[-1] / r.force.max():.3f} | {fluctuation(r.t, r.force):.4f} |"
        if label.startswith("normal"):
            w, *_ = np.linalg.lstsq(A, r.force, rcond=None)
            res = np.sqrt(np.mean((r.force - A @ w) ** 2)) / r.force.mean()
            between = min(fast.force[-1], slow.force[-1]) <= r.force[-1] <= max(fast.force[-1], slow.force[-1])
            row += f" {'yes' if between else 'no'} | {w[0]:.3f} fast + {w[1]:.3f} slow | {100 * res:.1f} % |"
        else:
            row += " | | |"
        out.append(row)
    lowest = min(get, key=lambda k: get[k].force[-1])
    out += ["", f"- Ends lowest: {lowest}; the fast muscle's final force is "
            f"{100 * fast.force[-1] / slow.force[-1]:.1f} % of the slow muscle's."]
    return out


def _s532(study, rec):
    get = {k: next(iter(v.values())) for k, v in rec.items() if v}
    if len(get) < 3:
        return []
    t = get["none"].t
    out = ["| t [ms] | proximal N | distal N | none N | distal - none | proximal - none |", "|---|---|---|---|---|---|"]
    for tm in (100, 200, 300, 400, 500):
        i = int(np.searchsorted(t, tm))
        i = min(i, len(t) - 1)
        p, d, n = (get[k].force[i] for k in ("proximal", "distal", "none"))
        out.append(f"| {t[i]:.0f} | {p:.3f} | {d:.3f} | {n:.3f} | {d - n:+.3f} | {p - n:+.3f} |")
    return out


def _s533(study, rec):
    from myoforge.runtime.muscle.study import mean_sd

    out = []
    finals = {run.label: [r.force[-1] for r in rec.get(run.label, {}).values()] for run in study.runs}
    finals = {k: v for k, v in finals.items() if v}
    if len(finals) < 3:
        return out
    seeds = sorted(set.intersection(*(set(rec[k]) for k in finals)))
    out.append("| seed | " + " | ".join(finals) + " | order |")
    out.append("|---|" + "---|" * len(finals) + "---|")
    for s in seeds:
        vals = [rec[k][s].force[-1] for k in finals]
        order = " > ".join(k.split()[0] for _, k in sorted(zip(vals, finals), reverse=True))
        out.append(f"| {s} | " + " | ".join(f"{v:.3f}" for v in vals) + f" | {order} |")
    within = np.mean([mean_sd(v)[1] for v in finals.values()])
    between = np.std([mean_sd(v)[0] for v in finals.values()], ddof=1)
    het = []
    for k in finals:
        cvs = [_element_cv(rec[k][s].folder) for s in seeds]
        het.append(f"{k}: {_ms(cvs)}")
    out += ["", f"- Spread of the final force between densities (sd of the three means): {between:.3f} N; within a "
            f"density, over seeds (mean sd): {within:.3f} N.  "
            + ("A trend larger than the seed-to-seed spread." if between > 2 * within else
               "No trend beyond the seed-to-seed spread, as in the thesis."),
            f"- Heterogeneity of the active stress after averaging (coefficient of variation of the per-element "
            f"fibre stress at 500 ms, over the elements, mean ± sd over seeds): {'; '.join(het)}."]
    return out


def _element_cv(folder) -> float:
    try:
        import meshio

        m = meshio.read(Path(folder) / "muscle_final.vtu")
        s = np.asarray(m.cell_data["fibre_stress"][0], dtype=float)
        return float(s.std() / abs(s.mean())) if s.mean() else float("nan")
    except Exception:
        return float("nan")


def _s534(study, rec):
    from myoforge.runtime.muscle.study import fluctuation

    rs = [r for v in rec.values() for r in v.values()]
    if not rs:
        return []
    r = rs[0]
    i = int(np.argmax(r.force))
    out = [f"- Peak {r.force.max():.3f} N at {r.t[i]:.0f} ms; final {r.force[-1]:.3f} N "
           f"({100 * r.force[-1] / r.force.max():.1f} % of the peak); the force reaches 90 % of its peak at "
           f"{r.t[np.nonzero(r.force >= 0.9 * r.force.max())[0][0]]:.0f} ms."]
    parts = []
    for a, b in ((0, 500), (500, 1000), (1000, 1500)):
        m = (r.t > a) & (r.t <= b)
        if m.sum() > 60:
            parts.append(f"{a}-{b} ms: {fluctuation(r.t[m], r.force[m]):.4f}")
    out.append("- Ripple (RMS about the 50 ms moving average / mean): " + "; ".join(parts) + ".")
    return out


def _first_spike(folder) -> float:
    """The first spike of any unit (ms), from the run's checkpoint (it keeps the trains)."""
    try:
        with np.load(Path(folder) / "checkpoint.npz", allow_pickle=False) as z:
            spikes = json.loads(str(z["meta"]))["trains"]["spikes"]
        return min((s[0] for s in spikes if s), default=float("nan"))
    except (OSError, KeyError, ValueError):
        return float("nan")


def _s535(study, rec):
    from myoforge.runtime.muscle.study import fitted, fluctuation, onset_time, r_squared

    out = ["| run | first spike [ms] | force onset [ms] | R^2 | ripple 300-500 ms | final N | fit slope 200-300 ms "
           "[N/s] | fit slope 300-400 ms [N/s] |", "|---|---|---|---|---|---|---|---|"]
    for run in study.runs:
        rs = list(rec.get(run.label, {}).values())
        if not rs:
            out.append(f"| {run.label} | not run | | | | | | |")
            continue
        r = rs[0]
        f = fitted(r.t, r.force)
        m = r.t > 300

        def slope(a, b):
            ia, ib = int(np.searchsorted(r.t, a)), int(np.searchsorted(r.t, b))
            return (f[ib] - f[ia]) / ((r.t[ib] - r.t[ia]) / 1000.0)

        out.append(f"| {run.label} | {_first_spike(r.folder):.0f} | {onset_time(r.t, r.force, 0.1):.0f} | "
                   f"{r_squared(r.t, r.force):.4f} | "
                   f"{fluctuation(r.t[m], r.force[m]):.4f} | {r.force[-1]:.3f} | {slope(200, 300):.2f} | "
                   f"{slope(300, 400):.2f} |")
    return out


def _s54(study, rec):
    from myoforge.runtime.muscle.force import rms_difference
    from myoforge.runtime.muscle.study import fitted

    get = {k: next(iter(v.values())) for k, v in rec.items() if v}
    phys = get.get("Phys. Norm.")
    if phys is None:
        return []
    scale = phys.force.max()
    fp = fitted(phys.t, phys.force)
    out = ["| protocol | RMS / Phys. peak | RMS of fits / Phys. peak | RMS, each by its own max | RMS 0-300 ms / "
           "Phys. peak | thesis RMS | thesis RMS of fits |", "|---|---|---|---|---|---|---|"]
    early = phys.t <= 300.0
    for label in ("Inv. Norm.", "Inv. Slow", "Inv. New", "Inv. New (E 1 at 0.2-0.3 s)"):
        r = get.get(label)
        if r is None:
            continue
        th = THESIS_54.get(label, ("-", "-"))
        out.append(f"| {label} | {np.sqrt(np.mean((r.force - phys.force) ** 2)) / scale:.4f} | "
                   f"{np.sqrt(np.mean((fitted(r.t, r.force) - fp) ** 2)) / scale:.4f} | "
                   f"{rms_difference(r.force, phys.force):.4f} | "
                   f"{np.sqrt(np.mean((r.force[early] - phys.force[early]) ** 2)) / scale:.4f} | {th[0]} | {th[1]} |")
    design = Path(phys.folder).parents[1] / "design" / "design.json"
    if design.exists():
        from myoforge.runtime.muscle.study import read_record

        d = json.loads(design.read_text())
        r = read_record(d["folder"])
        out.append(f"| designed (below) | {np.sqrt(np.mean((r.force - phys.force) ** 2)) / scale:.4f} | "
                   f"{np.sqrt(np.mean((fitted(r.t, r.force) - fp) ** 2)) / scale:.4f} | "
                   f"{rms_difference(r.force, phys.force):.4f} | "
                   f"{np.sqrt(np.mean((r.force[early] - phys.force[early]) ** 2)) / scale:.4f} | | |")
        rows = "; ".join(f"{a / 1000:g}-{(a + 100) / 1000:g} s: E {e:g} at {h:g} Hz" for a, e, h in d["table"])
        out += ["", f"**Designed FES protocol (beyond the thesis).** `design_fes` (runtime/muscle/study.py) "
                f"chooses, interval by interval, E from {{{', '.join(f'{x:g}' for x in d['E_choices'])}}} and the "
                f"frequency from {{{', '.join(f'{x:g}' for x in d['hz_choices'])}}} Hz, keeping the candidate "
                "whose force is nearest Phys. Norm. over that interval (each candidate continues the chosen run "
                "from its checkpoint); "
                f"{d['candidates_run']} candidate runs, {d['wall_s'] / 60:.1f} min.  Chosen: {rows}.  RMS over "
                f"the run, divided by Phys. Norm.'s peak: **{d['rms_over_phys_peak']:.4f}**."]
    return out


ANALYSES = {"5.2.1": _s521, "5.2.2": _s522, "5.2.3": _s523, "5.3.1": _s531, "5.3.2": _s532, "5.3.3": _s533,
            "5.3.4": _s534, "5.3.5": _s535, "5.4": _s54}


def _records(study, out):
    """{label: {seed: RunRecord}} of the finished runs, and of an unfinished one the force so far from its
    checkpoint (``info["partial_ms"]`` says up to when)."""
    from myoforge.runtime.muscle.study import RunRecord, read_record

    rec = {}
    for run in study.runs:
        for seed in study.seeds:
            folder = Path(out) / study.slug / run.slug / f"seed{seed}"
            if (folder / "run.json").exists() and (folder / "force.csv").exists():
                r = read_record(folder, run.label, seed)
            elif (folder / "checkpoint.npz").exists():
                with np.load(folder / "checkpoint.npz", allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                rows = np.asarray(meta["rows"], dtype=float).reshape(-1, 5)
                if len(rows) < 10:
                    continue
                r = RunRecord(run.label, seed, folder, rows[:, 0], np.linalg.norm(rows[:, 1:4], axis=1), rows[:, 4],
                              {"fibres": "-", "timings_s": {}, "partial_ms": float(rows[-1, 0])})
            else:
                continue
            rec.setdefault(run.label, {})[seed] = r
    return rec


def write_report(studies, out, report, folder):
    lines = ["# The thesis' chapter-5 experiments, on myoforge's whole muscle", "",
             "Made by `python3 docs/experiments.py` (the runs) from the configurations in `docs/experiments/`; every "
             "number below is computed from the runs' `force.csv` by `docs/experiments_report.py`.  The "
             "experiments share `docs/experiments/base.toml`: the thesis' 5.2.1 setup (TA-like mesh, 2000 um "
             "fibres, grid points every 6.25 mm, 10 units, 70 % slow, territory density 0.01 /mm^2, slow units "
             "weighted proximally, physiological recruitment under the step-ramp E(t) from 0 to 1, T_phys 100 ms, "
             "500 ms, 32 mm MURFs at 0.0625 mm), with the multirate MURF steps (`[murf] adaptive`), the thesis' "
             "split of each pulse (`[murf] stimulus_step = \"reaction\"`; the default gives it to the diffusion "
             "step) and the "
             "bundled slow model (`cellml_models/shorten_slow_parameters.md`).", "",
             "**How to read the forces.**  Absolute forces differ from the thesis' (our mesh, material constants and "
             "soft ends: `docs/whole_muscle.md`), so trends, shapes and ratios are compared.  `ripple` is the RMS "
             "of the trace about its own 50 ms moving average, divided by its mean force (a smoothness measure "
             "that does not penalise a trace for rising); `R^2` is the thesis' eq. 5.2 for the 6th-order fit.  "
             "Runs of one experiment share the recruitment's random seed, so that they differ only in the factor "
             "studied; where the thesis drew its conclusion from one random muscle (5.2.2, 5.2.3, 5.3.3) the "
             "muscle's seed (`[motor_units] seed`) is varied and the spread given.", "",
             "**Wall times** are those of the runs as they were made here, in the script's order (5.2.1, 5.3.2, "
             "5.3.3, 5.2.2, 5.3.1, 5.2.3, 5.4, 5.3.5, 5.3.4), two MURF worker processes, sometimes beside other "
             "work on the same 2 cores.  An experiment late in the order found many of its MURFs in the cache "
             "that earlier ones filled, so its time is what it cost after them, not alone.", ""]
    for study in studies:
        rec = _records(study, out)
        n_done = sum(1 for v in rec.values() for r in v.values() if "partial_ms" not in r.info)
        partial = [f"{r.label} (seed {r.seed}) up to {r.info['partial_ms']:g} ms" for v in rec.values()
                   for r in v.values() if "partial_ms" in r.info]
        n_all = len(study.runs) * len(study.seeds)
        wall, counts = _wall(rec)
        lines += [f"## {study.section} {study.title}", "",
                  f"Configuration: `docs/experiments/{study.path.name}`; {n_done} of {n_all} runs finished; wall "
                  f"time of the finished runs {wall / 60:.1f} min on this 2-core machine (MURF intervals: "
                  f"{counts['run']} run, {counts['shared']} shared within a run, {counts['from_cache']} from the "
                  "cache of earlier runs)." + (f"  **Unfinished, shown as far as it ran:** {'; '.join(partial)} "
                                              "(run `python3 docs/experiments.py` again to continue it)." if partial else ""),
                  "",
                  "**The thesis.** " + " ".join(PROSE[study.section]["thesis"].split()), ""]
        if not rec:
            lines += ["**Ours.** Not run yet.", ""]
            continue
        png = folder / f"{study.slug}.png"
        curves = []
        for run in study.runs:
            by_seed = rec.get(run.label, {})
            if by_seed:
                s = min(by_seed)
                r = by_seed[s]
                curves.append((f"{run.label}" + (f" (seed {s})" if len(study.seeds) > 1 else ""), r.t, r.force))
        design = Path(out) / study.slug / "design" / "design.json"
        if study.section == "5.4" and design.exists():
            from myoforge.runtime.muscle.study import read_record

            r = read_record(json.loads(design.read_text())["folder"])
            curves.append(("designed FES protocol (design_fes)", r.t, r.force))
        panels = [("normal (70 % slow)", "70 %"), ("95 % slow", "95 %")] if study.section == "5.3.5" else None
        _plot(png, f"{study.section} {study.title}", curves, panels=panels)
        lines += [f"**Ours.** ![{study.section}](experiments/{png.name})", ""]
        lines += _common_rows(study, rec) + [""]
        extra = ANALYSES.get(study.section, lambda s, r: [])(study, rec)
        if extra:
            lines += extra + [""]
        discussion = PROSE[study.section].get("discussion")
        if discussion:
            lines += ["**Does it reproduce?** " + " ".join(discussion.split()), ""]
    Path(report).write_text("\n".join(lines) + "\n")
