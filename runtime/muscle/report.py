"""Outputs of a muscle structure: fibre polylines (VTU), the statistics the thesis validates
against (4.4), a motor-unit table and a figure like Fig. 4.12."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .config import MuscleStructure
from .fibres import Fibres
from .geometry import MuscleMesh
from .motor_units import MotorUnits


def write_fibres_vtu(path, fibres: Fibres, units: MotorUnits | None = None, compartments=None):
    """Fibres as VTK lines (one cell per segment between consecutive grid points), with cell data
    fibre id, compartment, and (given units) motor unit (1-based) and type (0 fast, 1 slow); the
    grid points carry the fibre id and the arc length from the seed."""
    from ..vtk import write_lines

    cells, fid = [], []
    arc = np.zeros(len(fibres.x))
    for f in range(len(fibres)):
        a, b = fibres.offsets[f], fibres.offsets[f + 1]
        idx = np.arange(a, b)
        if b - a >= 2:
            cells.append(np.stack([idx[:-1], idx[1:]], -1))
            fid.append(np.full(b - a - 1, f))
            arc[a + 1:b] = np.cumsum(np.linalg.norm(np.diff(fibres.x[a:b], axis=0), axis=1))
    seg = np.concatenate(cells) if cells else np.zeros((0, 2), dtype=np.int64)
    fid = np.concatenate(fid) if fid else np.zeros(0, dtype=np.int64)
    cell_data = {"fibre": fid, "compartment": fibres.compartment[fid]}
    point_fibre = np.repeat(np.arange(len(fibres)), fibres.counts())
    point_data = {"fibre": point_fibre, "arc_length": arc}
    if units is not None:
        cell_data["motor_unit"] = units.fibre_unit[fid] + 1
        cell_data["slow"] = units.slow[units.fibre_unit[fid]].astype(np.int64)
        point_data["motor_unit"] = units.fibre_unit[point_fibre] + 1
    write_lines(path, fibres.x, seg, point_data, cell_data)


def _perpendicular_spacing(fibres: Fibres, comp: int):
    """For every fibre of the compartment: the distance from its centre point to the nearest other
    fibre of the compartment (point to polyline, the segments found by a k-d tree)."""
    from scipy.spatial import cKDTree

    sel = np.nonzero(fibres.compartment == comp)[0]
    p0, p1, owner = [], [], []
    for f in sel:
        poly = np.vstack([fibres.points(f), fibres.end[f]])
        p0.append(poly[:-1])
        p1.append(poly[1:])
        owner.append(np.full(len(poly) - 1, f))
    if not p0:
        return np.zeros(0)
    p0, p1, owner = np.concatenate(p0), np.concatenate(p1), np.concatenate(owner)
    mid = 0.5 * (p0 + p1)
    half = 0.5 * np.linalg.norm(p1 - p0, axis=1).max()
    tree = cKDTree(mid)
    out = np.full(len(sel), np.nan)
    radius = 4 * fibres.diameter
    for n, f in enumerate(sel):
        c = fibres.centre[f]
        cand = np.array(tree.query_ball_point(c, np.hypot(radius, half)), dtype=np.int64)
        cand = cand[owner[cand] != f]
        if not len(cand):
            continue
        a, b = p0[cand], p1[cand]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
        d = np.linalg.norm(a + t[:, None] * ab - c, axis=1)
        out[n] = d.min()
    return out


def _summary(v):
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"n": 0}
    return {"n": int(len(v)), "mean": float(v.mean()), "sd": float(v.std()), "min": float(v.min()),
            "max": float(v.max())}


def statistics(s: MuscleStructure) -> dict:
    """Fibre spacing (perpendicular, at the fibre centres) and grid-point spacing, orientation to
    the line of action per compartment, fibre lengths, motor-unit sizes, types and territory
    densities, and the endplate band (the fibre centres) along the muscle."""
    fb, mm, mu = s.fibres, s.muscle, s.units
    out = {"fibres": len(fb), "grid_points": int(len(fb.x)), "diameter_mm": fb.diameter,
           "gp_spacing_mm": fb.gp_spacing, "timings_s": dict(s.timings)}
    seg = fb.segment_lengths()
    out["grid_point_spacing"] = _summary(seg)
    out["grid_point_spacing"]["max_abs_error_over_gp"] = float(np.max(np.abs(seg - fb.gp_spacing)) / fb.gp_spacing) \
        if len(seg) else 0.0
    try:
        axis = mm.line_of_action()
    except ValueError:
        axis = None
    comps = {}
    for c, comp in enumerate(mm.compartments):
        sel = np.nonzero(fb.compartment == c)[0]
        d = {"fibres": int(len(sel)), "length_mm": _summary(fb.length[sel])}
        sp = _perpendicular_spacing(fb, c)
        d["spacing_mm"] = _summary(sp)
        if len(sp[np.isfinite(sp)]):
            d["spacing_mm"]["cv"] = float(np.nanstd(sp) / np.nanmean(sp))
        if axis is not None and len(sel):
            direction = fb.end[sel] - fb.x[fb.offsets[sel]]
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            ang = np.degrees(np.arccos(np.clip(np.abs(direction @ axis), 0, 1)))
            d["angle_to_line_of_action_deg"] = _summary(ang)
        comps[comp.name] = d
    out["compartments"] = comps
    dens = mu.actual_density()
    out["motor_units"] = {
        "count": len(mu), "sizes": mu.sizes.tolist(), "slow_units": int(mu.slow.sum()),
        "slow_fibre_percent": float(100 * mu.sizes[mu.slow].sum() / mu.sizes.sum()),
        "ratio_last_first": float(mu.sizes[-1] / mu.sizes[0]),
        "territory_density_nominal": mu.density,
        "territory_density_actual": dens.tolist(),
        "radius_growth_steps": mu.growth_steps.tolist(),
        "fibre_types_per_compartment": {
            comp.name: {"slow": int(np.sum(mu.slow[mu.fibre_unit[fb.compartment == c]])),
                        "fast": int(np.sum(~mu.slow[mu.fibre_unit[fb.compartment == c]]))}
            for c, comp in enumerate(mm.compartments)},
    }
    if axis is not None and len(fb):
        # the endplate band: fibre centres, longitudinal position (along the line of action, from the
        # distal face) against the transverse position across the muscle width and its depth
        origin = mm.centroid(mm.distal_nodes)
        rel = fb.centre - origin
        s_long = rel @ axis
        # transverse frame: the principal direction of the centres' spread perpendicular to the axis
        perp = rel - np.outer(s_long, axis)
        _, _, vt = np.linalg.svd(perp - perp.mean(0), full_matrices=False)
        across, depth = perp @ vt[0], perp @ vt[1]
        band = {"longitudinal_mm": _summary(s_long)}
        for name, tv in (("across", across), ("depth", depth)):
            A = np.stack([np.ones_like(tv), tv, tv ** 2], -1)
            coef, *_ = np.linalg.lstsq(A, s_long, rcond=None)
            fit = A @ coef
            ss = np.sum((s_long - s_long.mean()) ** 2)
            r2 = 1.0 - np.sum((s_long - fit) ** 2) / ss if ss > 0 else 1.0
            band[f"parabola_vs_{name}"] = {"coefficients": coef.tolist(), "r2": float(r2)}
        out["endplate_band"] = band
    return out


def structure_summary(s: MuscleStructure) -> str:
    """The structure in one phrase, as the docs quote it (a test checks the docs against it): units by
    type, fibres, grid points and fibre lengths."""
    mu, fb = s.units, s.fibres
    slow = int(mu.slow.sum())
    share = 100.0 * mu.sizes[mu.slow].sum() / mu.sizes.sum()
    return (f"{len(mu)} units ({slow} slow, {len(mu) - slow} fast: {share:.1f} % of the fibres in the slow units), "
            f"{len(fb)} fibres, {len(fb.x)} grid points, fibres {fb.length.min():.0f}-{fb.length.max():.0f} mm long "
            f"(mean {fb.length.mean():.1f} mm)")


def plot_motor_units(s: MuscleStructure, units, path):
    """Fig. 4.12-like: one panel per chosen motor unit (1-based numbers), the muscle seen from the
    side (along the line of action against the depth direction): the unit's fibres over all
    fibres in grey, its territory centre and final radius (the territory is a ball, eq. 4.12; the
    circle is its cut by the plane of the view through the centre)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fb, mu, mm = s.fibres, s.units, s.muscle
    units = [int(u) for u in units]
    for u in units:
        if not 1 <= u <= len(mu):
            raise ValueError(f"motor unit {u} does not exist (1..{len(mu)})")
    try:
        axis = mm.line_of_action()
        origin = mm.centroid(mm.distal_nodes)
    except ValueError:
        axis, origin = np.array([0.0, 0.0, 1.0]), mm.mesh.nodes.min(0)
    # depth: the direction of least spread of the nodes perpendicular to the axis
    rel = mm.mesh.nodes - origin
    perp = rel - np.outer(rel @ axis, axis)
    _, _, vt = np.linalg.svd(perp - perp.mean(0), full_matrices=False)
    depth = vt[1]

    def view(p):
        q = p - origin
        return q @ axis, q @ depth

    fig, axes = plt.subplots(len(units), 1, figsize=(9, 2.3 * len(units)), squeeze=False)
    step = max(1, len(fb) // 800)
    for ax, u in zip(axes[:, 0], units):
        for f in range(0, len(fb), step):
            a, b = view(np.vstack([fb.points(f), fb.end[f]]))
            ax.plot(a, b, color="0.85", lw=0.4)
        colour = "tab:red" if mu.slow[u - 1] else "tab:blue"
        for f in mu.fibres_of(u - 1):
            a, b = view(np.vstack([fb.points(f), fb.end[f]]))
            ax.plot(a, b, color=colour, lw=0.7)
        ca, cb = view(mu.centre[u - 1][None])
        t = np.linspace(0, 2 * np.pi, 200)
        R = mu.radius[u - 1]
        ax.plot(ca + R * np.cos(t), cb + R * np.sin(t), color="k", lw=0.8,
                label="territory: the ball of eq. 4.12 cut through its centre")
        ax.plot(ca, cb, "ko", ms=4, label="territory centre")
        ax.plot([], [], color=colour, lw=1.2, label=f"this unit's fibres ({'slow' if mu.slow[u - 1] else 'fast'})")
        ax.plot([], [], color="0.75", lw=1.2, label="all fibres")
        na, nb = view(mm.mesh.nodes)
        # the panel holds the muscle and the whole territory circle
        ax.set_xlim(min(na.min(), ca[0] - R) - 2, max(na.max(), ca[0] + R) + 2)
        ax.set_ylim(min(nb.min(), cb[0] - R) - 2, max(nb.max(), cb[0] + R) + 2)
        ax.set_aspect("equal")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7, frameon=False)
        ax.set_title(f"motor unit {u}: {'slow' if mu.slow[u - 1] else 'fast'}, {mu.sizes[u - 1]} fibres, "
                     f"territory radius {R:.1f} mm ({mu.growth_steps[u - 1]} growth steps)", fontsize=9)
        ax.set_ylabel("depth, mm")
    axes[-1, 0].set_xlabel("along the line of action from the distal face, mm")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(s: MuscleStructure, out_dir, plot_units=None) -> dict:
    """mesh.vtu, fibres.vtu, motor_units.md, statistics.json (and motor_units.png) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"mesh": out / "mesh.vtu", "fibres": out / "fibres.vtu", "table": out / "motor_units.md",
             "statistics": out / "statistics.json"}
    s.muscle.write_vtu(paths["mesh"])
    write_fibres_vtu(paths["fibres"], s.fibres, s.units)
    paths["table"].write_text(s.units.table() + "\n")
    stats = statistics(s)
    paths["statistics"].write_text(json.dumps(stats, indent=1) + "\n")
    if plot_units:
        paths["figure"] = out / "motor_units.png"
        plot_motor_units(s, plot_units, paths["figure"])
    return {k: str(v) for k, v in paths.items()}
