"""Muscle structure (thesis 4.2-4.3): fibres on boxes and skewed blocks against their geometry,
motor-unit sizes against brute force and closed forms, territories, configuration errors, outputs."""
from __future__ import annotations

import json
import math

import meshio
import numpy as np
import pytest
from scipy.integrate import quad

from myoforge.cli import main as cli_main
from myoforge.runtime.mechanics import Mechanics, MuscleMaterial, box_mesh
from myoforge.runtime.muscle import (Compartment, ConfigError, FibreGrowthError, MuscleConfig, MuscleMesh, Weighting,
                                     assign_motor_units, build_muscle, eq_4_11, exponential_sizes, geometric_mu1,
                                     grow_fibres, motor_unit_sizes, slow_unit_count, statistics,
                                     tibialis_anterior_mesh, write_outputs)
from myoforge.runtime.muscle.geometry import face_local_nodes
from myoforge.runtime.muscle.motor_units import _distance_bins, _draw_weighted_centre
from myoforge.runtime.muscle.report import _perpendicular_spacing

from conftest import ROOT


def _block(size, shape, mapping=None, fibre_xi=1, seed_face=0):
    m = box_mesh(size, shape, mapping)
    comp = Compartment("block", np.arange(len(m.elements)), np.zeros(0, dtype=np.int64), fibre_xi, seed_face)
    mm = MuscleMesh(m, [comp])
    from myoforge.runtime.muscle.geometry import boundary_seed_elements

    comp.seed_elements = boundary_seed_elements(mm, comp)
    return mm


def _line_deviation(p):
    """Largest distance of the points from the straight line through the first and last."""
    d = (p[-1] - p[0]) / np.linalg.norm(p[-1] - p[0])
    r = p - p[0]
    return float(np.max(np.linalg.norm(r - np.outer(r @ d, d), axis=1)))


# -- fibres --------------------------------------------------------------------------------------

@pytest.mark.parametrize("seeding", ["arc_length", "xi"])
@pytest.mark.parametrize("fibre_xi, seed_face", [(1, 0), (2, 1), (3, 0)])
def test_box_fibres_straight_even_and_counted(fibre_xi, seed_face, seeding):
    size, shape, D, gp = (12.0, 9.0, 6.0), (2, 2, 2), 1.5, 0.5
    mm = _block(size, shape, fibre_xi=fibre_xi, seed_face=seed_face)
    fb = grow_fibres(mm, D, gp, seeding=seeding)
    ax = fibre_xi - 1
    others = [d for d in range(3) if d != ax]
    cross = size[others[0]] * size[others[1]]
    assert len(fb) == round(cross / D ** 2)            # cross-section / D^2 (dimensions are multiples of D)
    L = size[ax]
    for f in range(len(fb)):
        p = fb.points(f)
        assert _line_deviation(np.vstack([p, fb.end[f]])) < 1e-9
        # grown from the seed face to the far face, parallel to the axis
        assert np.isclose(p[0, ax], 0.0 if seed_face == 0 else L)
        assert np.isclose(fb.end[f, ax], L if seed_face == 0 else 0.0)
        assert np.isclose(fb.length[f], L)
        assert len(p) == math.floor(L / gp + 1e-9) + 1
        assert np.isclose(fb.centre[f, ax], L / 2)
    seg = fb.segment_lengths()
    assert np.all(np.abs(seg - gp) <= 0.01 * gp)
    # across: the seeds form a lattice of spacing D in both in-face directions
    seeds = fb.x[fb.offsets[:-1]][:, others]
    for d in (0, 1):
        vals = np.unique(np.round(seeds[:, d], 9))
        assert np.allclose(np.diff(vals), D)
    sp = _perpendicular_spacing(fb, 0)
    assert np.allclose(sp, D)


@pytest.mark.parametrize("seeding", ["arc_length", "xi"])
def test_skewed_block_spacing_from_eq_4_4(seeding):
    """Fibres along xi_3 of a block sheared by 30 degrees: seeds D / sin(60 deg) apart along x give
    fibres D apart; the mean angle of eq. 4.5 is 60 degrees; grid points stay GP apart across the
    three element boundaries."""
    phi = math.radians(30.0)
    D, gp = 1.0, 0.7
    width = 10 * D / math.cos(phi)                     # ten fibres across x
    mm = _block((width, 6.0, 9.0), (2, 2, 3), lambda X: X + np.outer(X[:, 2] * math.tan(phi), [1, 0, 0]),
                fibre_xi=3)
    fb = grow_fibres(mm, D, gp, seeding=seeding)
    assert len(fb) == 10 * 6
    for s, (na, nb, ta, tb, la, lb) in fb.seed_spacing.items():
        assert math.isclose(math.degrees(ta), 60.0, abs_tol=1e-9)
        assert math.isclose(math.degrees(tb), 90.0, abs_tol=1e-9)
    sp = _perpendicular_spacing(fb, 0)
    assert np.allclose(sp, D, rtol=1e-9)
    seg = fb.segment_lengths()
    assert np.all(np.abs(seg - gp) <= 0.01 * gp)
    L = 9.0 / math.cos(phi)
    assert np.allclose(fb.length, L)
    assert all(len(fb.points(f)) == math.floor(L / gp) + 1 for f in range(len(fb)))
    # the fibres pass through all three elements of their column
    assert all(len(np.unique(fb.element[fb.offsets[f]:fb.offsets[f + 1]])) == 3 for f in range(len(fb)))


@pytest.mark.parametrize("seeding", ["arc_length", "xi"])
def test_skewed_block_spacing_when_not_a_multiple(seeding):
    """Seed counts are rounded, so the spacing is off by at most half a fibre over the face."""
    phi = math.radians(20.0)
    D = 1.0
    mm = _block((7.3, 5.6, 8.0), (2, 1, 2), lambda X: X + np.outer(X[:, 2] * math.tan(phi), [1, 0, 0]), fibre_xi=3)
    fb = grow_fibres(mm, D, 0.5, seeding=seeding)
    n_x = round(7.3 / 2 * math.cos(phi) / D)           # per element
    sp = _perpendicular_spacing(fb, 0)
    assert np.all(np.abs(sp - D) <= D / (2 * n_x) + 1e-9)


def test_tapered_block_arc_length_seeding_keeps_the_spacing():
    """A block whose width in x doubles along z, fibres along y: evenly spaced xi seeds crowd on the
    narrow side (the thesis' caveat); rows with their own counts stay D apart (to the rounding of a
    row's count)."""
    D = 1.0
    mm = _block((8.0, 5.0, 12.0), (1, 1, 2), lambda X: X * np.c_[1 + X[:, 2] / 12.0, np.ones(len(X)), np.ones(len(X))],
                fibre_xi=2)
    arc = _perpendicular_spacing(grow_fibres(mm, D, 0.5), 0)
    xi = _perpendicular_spacing(grow_fibres(mm, D, 0.5, seeding="xi"), 0)
    assert np.all(np.abs(arc - D) <= 0.07 * D)           # 8-16 mm rows: half a fibre's rounding is <= 1/16
    # what arc-length seeding corrects: the xi lattice comes down to 0.83 D here
    assert xi.min() < 0.9 * D and np.abs(xi - D).max() > 2 * np.abs(arc - D).max()


def test_ta_arc_length_spacing_is_the_diameter():
    mm = tibialis_anterior_mesh()
    fb = grow_fibres(mm, 1.0, 6.25)
    for c in (0, 1):
        sp = _perpendicular_spacing(fb, c)
        assert abs(sp.mean() - 1.0) < 0.02 and sp.std() < 0.03 and sp.min() > 0.9


def test_curved_fibres_keep_grid_point_spacing():
    """A bent block (the fibre coordinate follows an arc): Cartesian grid spacing within ErrTol and the
    end point on the far face."""
    R0 = 20.0

    def bend(X):
        r = R0 + X[:, 1]
        a = X[:, 0] / R0
        return np.stack([r * np.sin(a), r * np.cos(a) - R0, X[:, 2]], -1)

    mm = _block((25.0, 4.0, 4.0), (3, 1, 1), bend)
    fb = grow_fibres(mm, 1.0, 0.8, tolerance=0.01)
    seg = fb.segment_lengths()
    assert np.all(np.abs(seg - 0.8) <= 0.008)
    # the end lies on the far face (angle 25/R0 from the start): in the plane through the axis
    a_end = 25.0 / R0
    n = np.array([math.cos(a_end), -math.sin(a_end), 0.0])
    assert np.allclose((fb.end - [0.0, -R0, 0.0]) @ n, 0.0, atol=1e-9)
    # and no grid spacing was skipped: the stub to the end face is shorter than one spacing
    stub = np.linalg.norm(fb.end - fb.x[fb.offsets[1:] - 1], axis=1)
    assert np.all(stub < 0.8 + 0.008)


def test_seed_face_must_be_on_the_compartment_boundary():
    mm = _block((3.0, 2.0, 2.0), (3, 1, 1))
    mm.compartments[0].seed_elements = np.array([1])   # the middle element: its xi_1 = 0 face is inside
    with pytest.raises(FibreGrowthError, match=r"seed element 1 .*not a face of the compartment's boundary"):
        grow_fibres(mm, 0.5, 0.5)
    mm.compartments[0].seed_elements = np.array([7])
    with pytest.raises(FibreGrowthError, match="seed element 7 is not one of its elements"):
        grow_fibres(mm, 0.5, 0.5)


def test_neighbours_with_another_orientation_are_refused():
    mm = _block((2.0, 1.0, 1.0), (2, 1, 1))
    el = mm.mesh.elements
    # turn the second element's xi_2 around (still right-handed if xi_3 turns too)
    loc = np.array([[i, j, k] for k in range(3) for j in range(3) for i in range(3)])
    perm = [i + 3 * (2 - j) + 9 * (2 - k) for i, j, k in loc]
    el[1] = el[1][perm]
    with pytest.raises(FibreGrowthError, match="share a face but not their xi orientation"):
        grow_fibres(mm, 0.5, 0.5)


# -- the generated muscle ------------------------------------------------------------------------

def test_ta_mesh_structure():
    mm = tibialis_anterior_mesh()
    assert [c.name for c in mm.compartments] == ["superficial", "deep"]
    assert [len(c.elements) for c in mm.compartments] == [4, 8]
    assert mm.mesh.elements.shape == (12, 27)
    el = mm.mesh.elements
    # fused along the aponeurosis: the superficial xi_1 = 1 faces share their nodes with the deep ones
    f1 = face_local_nodes(0, 1)
    sup = set(el[mm.compartments[0].elements][:, f1].ravel())
    deep_far = [e for e in mm.compartments[1].elements if e not in mm.compartments[1].seed_elements]
    deep = set(el[deep_far][:, f1].ravel())
    assert sup == deep
    # every element right-handed with positive volume: the mechanics solver accepts the mesh
    mech = Mechanics(mm.mesh, MuscleMaterial(c1=2.0, c2=3.0, A2_max=1.0), fibre=mm.fibre_directions())
    assert mech.volume > 0
    assert len(mm.proximal_nodes) and len(mm.distal_nodes)
    assert np.all(mm.mesh.nodes[mm.distal_nodes, 2] < mm.mesh.nodes[mm.proximal_nodes, 2].min())
    # refined: 5 x 7 x 11 and 7 x 7 x 11 node lattices sharing the 7 x 11 aponeurosis nodes
    fine = tibialis_anterior_mesh(superficial_elements=(2, 3, 5), deep_elements=(3, 3, 5))
    assert len(fine.mesh.nodes) == 5 * 7 * 11 + 7 * 7 * 11 - 7 * 11
    assert [len(c.elements) for c in fine.compartments] == [30, 45]


def test_ta_compartment_faces_and_an_active_isometric_solve():
    """The fibres of both compartments end on the same aponeurosis nodes; the activated muscle,
    fixed at both ends, is in equilibrium (equal and opposite end reactions), mirror-symmetric
    across x (no lateral force), and pulls its distal face proximally."""
    mm = tibialis_anterior_mesh()
    sup_end = mm.compartment_face_nodes("superficial", "end")
    assert np.array_equal(sup_end, mm.compartment_face_nodes("deep", "end")) and len(sup_end) == 3 * 9
    sup_seed = mm.compartment_face_nodes(0, "seed")
    deep_seed = mm.compartment_face_nodes(1, "seed")
    assert mm.mesh.nodes[sup_seed, 1].min() > mm.mesh.nodes[sup_end, 1].max()      # outer surfaces
    assert mm.mesh.nodes[deep_seed, 1].max() < mm.mesh.nodes[sup_end, 1].min()
    mat = MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0)
    mech = Mechanics(mm.mesh, mat, fibre=mm.fibre_directions())
    mech.set_activation(0.0, 1.0)
    fixed = [(nodes, c, 0.0) for nodes in (mm.distal_nodes, mm.proximal_nodes) for c in range(3)]
    sol = mech.solve(fixed, load_steps=2)
    Fd = mech.reaction_force(sol.u, sol.p, mm.distal_nodes)
    Fp = mech.reaction_force(sol.u, sol.p, mm.proximal_nodes)
    assert np.allclose(Fd + Fp, 0.0, atol=1e-8 * np.abs(Fd).max())
    assert abs(Fd[0]) < 1e-8 * abs(Fd[2])
    assert Fd[2] < 0 < np.abs(sol.u).max()


def test_ta_fibres_follow_the_pennation_angles():
    mm = tibialis_anterior_mesh(superficial_pennation=8.0, deep_pennation=14.0)
    s = build_muscle(MuscleConfig.from_dict({"mesh": {"generator": "tibialis_anterior", "superficial_pennation": 8.0,
                                                       "deep_pennation": 14.0},
                                              "motor_units": {"count": 5}}))
    st = statistics(s)
    assert math.isclose(st["compartments"]["superficial"]["angle_to_line_of_action_deg"]["mean"], 8.0, abs_tol=1e-6)
    assert math.isclose(st["compartments"]["deep"]["angle_to_line_of_action_deg"]["mean"], 14.0, abs_tol=1e-6)
    assert len(mm.mesh.elements) == 12
    fb = s.fibres
    assert np.all(np.abs(fb.segment_lengths() - fb.gp_spacing) <= 0.01 * fb.gp_spacing)


# -- motor-unit sizes ----------------------------------------------------------------------------

def test_eq_4_11_is_the_continuum_form_and_4_10_sums_geometrically():
    T, MU, R = 903, 10, 10.0
    a = eq_4_11(T, MU, R)
    integral, _ = quad(lambda i: a * math.exp(i * math.log(R) / MU), 1, MU)
    assert math.isclose(integral, T, rel_tol=1e-10)
    mu1 = geometric_mu1(T, MU, R)
    sizes = exponential_sizes(mu1, R * mu1, MU)
    assert math.isclose(sizes.sum(), T, rel_tol=1e-12)
    assert math.isclose(sizes[-1] / sizes[0], R, rel_tol=1e-12)
    assert abs(a - mu1) > 1.0                          # so 4.11 is not the exact rearrangement


@pytest.mark.parametrize("total, units, ratio", [(903, 10, 10.0), (3565, 10, 10.0), (14577, 10, 10.0),
                                                 (556, 10, 10.0), (903, 30, 10.0), (2000, 50, 20.0),
                                                 (120, 4, 3.0), (10, 10, 10.0), (37, 3, 1.0), (50, 2, 4.0)])
def test_sizes_sum_exactly_and_grow(total, units, ratio):
    s = motor_unit_sizes(total, units, ratio)
    assert len(s) == units and s.sum() == total and s.min() >= 1
    assert np.all(np.diff(s) >= 0)
    try:
        t = motor_unit_sizes(total, units, ratio, "thesis")
    except ValueError as exc:
        assert "use method 'balanced'" in str(exc)
    else:
        assert t.sum() == total and t.min() >= 1 and np.all(np.diff(t) >= 0)


THESIS_CASES = [(903, 10, 10.0), (3565, 10, 10.0), (14577, 10, 10.0), (556, 10, 10.0), (2196, 10, 10.0),
                (8853, 10, 10.0), (903, 30, 10.0), (903, 50, 10.0), (903, 10, 7.3), (2000, 12, 4.55)]


@pytest.mark.parametrize("total, units, ratio", THESIS_CASES)
def test_balanced_sizes_hold_the_ratio_and_the_exponential(total, units, ratio):
    """Mu_n within half a fibre of R Mu_1 (the thesis' steps 1-6 do not manage that), Mu_1 within a
    fibre of the real-valued solution of eq. 4.10 with the exact total (closed form), and the units
    between them eq. 4.10 from Mu_1 to Mu_n times one factor c, to a fibre.  c departs from 1 by
    about the rounding of Mu_1 relative to it (Mu_n is tied to R Mu_1), 0.5 / Mu_1."""
    s = motor_unit_sizes(total, units, ratio)
    assert abs(s[-1] - ratio * s[0]) <= 0.5
    assert abs(s[0] - geometric_mu1(total, units, ratio)) <= 1.0
    shape = exponential_sizes(s[0], s[-1], units)[1:-1]
    c = s[1:-1].sum() / shape.sum()
    assert abs(c - 1.0) <= 0.6 / s[0] + 0.01
    assert np.all(np.abs(s[1:-1] - c * shape) <= 1.0)
    try:
        t = motor_unit_sizes(total, units, ratio, "thesis")
    except ValueError:
        return                                          # steps 1-6 find nothing here (903 fibres, 50 units)
    assert abs(s[-1] - ratio * s[0]) <= abs(t[-1] - ratio * t[0])


def test_too_few_fibres_for_the_ratio():
    """10 fibres in 10 units cannot reach ratio 10: every unit gets one fibre (the largest ratio that fits)."""
    assert motor_unit_sizes(10, 10, 10.0).tolist() == [1] * 10
    s = motor_unit_sizes(25, 10, 10.0)
    assert s.sum() == 25 and s[-1] / s[0] < 10


def test_size_errors():
    with pytest.raises(ValueError, match="at least 10 fibres"):
        motor_unit_sizes(9, 10, 10.0)
    with pytest.raises(ValueError, match="MU_ratio"):
        motor_unit_sizes(100, 10, 0.5)


@pytest.mark.parametrize("pct", [0.0, 10.0, 35.0, 70.0, 95.0, 100.0])
def test_slow_units_closest_to_the_percentage(pct):
    sizes = motor_unit_sizes(903, 10, 10.0)
    k = slow_unit_count(sizes, pct)
    cum = np.r_[0, np.cumsum(sizes)]
    err = np.abs(cum - pct / 100 * sizes.sum())
    assert err[k] == err.min()
    # within one motor unit of the target: the error is at most half a neighbouring unit
    neighbours = sizes[max(k - 1, 0):k + 1]
    assert err[k] <= neighbours.max() / 2 + 1e-9


# -- territories ---------------------------------------------------------------------------------

def _box_fibres(n=(30, 30), seed=0):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(n[0]) * 2.0, np.arange(n[1]) * 2.0, indexing="ij"), -1).reshape(-1, 2)
    z = rng.uniform(40, 60, len(g))
    return np.column_stack([g, z])


def test_every_fibre_in_exactly_one_unit_within_its_territory():
    centres = _box_fibres()
    sizes = motor_unit_sizes(len(centres), 20, 10.0)
    mu = assign_motor_units(centres, sizes, slow_unit_count(sizes, 70), 0.05,
                            Weighting(100, np.array([0.0, 0.0, 50.0]), 1.0), seed=3)
    assert np.all(mu.fibre_unit >= 0)
    assert np.array_equal(np.bincount(mu.fibre_unit, minlength=len(sizes)), sizes)
    for u in range(len(mu)):
        d = np.linalg.norm(centres[mu.fibres_of(u)] - mu.centre[u], axis=1)
        assert np.all(d <= mu.radius[u] + 1e-9)
    assert np.allclose(mu.radius_nominal, np.sqrt(sizes / (0.05 * np.pi)))
    assert np.allclose(mu.radius, mu.radius_nominal * 1.05 ** mu.growth_steps)


def test_same_seed_same_assignment():
    centres = _box_fibres()
    sizes = motor_unit_sizes(len(centres), 10, 10.0)
    w = Weighting(50, np.array([0.0, 0.0, 50.0]), 1.0)
    a = assign_motor_units(centres, sizes, 5, 0.05, w, w, seed=11)
    b = assign_motor_units(centres, sizes, 5, 0.05, w, w, seed=11)
    c = assign_motor_units(centres, sizes, 5, 0.05, w, w, seed=12)
    assert np.array_equal(a.fibre_unit, b.fibre_unit) and np.array_equal(a.centre, b.centre)
    assert not np.array_equal(a.fibre_unit, c.fibre_unit)


def test_weighted_territories_lie_nearer_the_weighting_centre():
    centres = _box_fibres((40, 40))
    sizes = motor_unit_sizes(len(centres), 80, 10.0)
    wc = np.array([0.0, 0.0, 50.0])
    near, far = [], []
    for seed in range(5):
        w = assign_motor_units(centres, sizes, len(sizes), 0.05, Weighting(100, wc, 1.0), seed=seed)
        u = assign_motor_units(centres, sizes, len(sizes), 0.05, Weighting(0, wc, 1.0), seed=seed)
        assert w.weighted.all() and not u.weighted.any()
        near.append(np.linalg.norm(w.centre - wc, axis=1).mean())
        far.append(np.linalg.norm(u.centre - wc, axis=1).mean())
    assert np.mean(near) < 0.75 * np.mean(far)


def test_bin_draw_follows_eq_4_13():
    """WTFN = 1: 68.27 % of the drawn bins lie in the nearest third; WTFN = 0.5: 95.45 %."""
    dist = np.linspace(0.0, 100.0, 10001)                # a hundred fibre centres per bin
    rng = np.random.default_rng(5)
    for wtfn, expect in ((1.0, 0.6827), (0.5, 0.9545)):
        w = Weighting(100, np.zeros(3), wtfn)
        # bins beyond the last are redrawn, so the fraction is conditional on |d| < 100 bins
        p_in = math.erf(100 / (100 / 3 * wtfn) / math.sqrt(2))
        target = math.erf(1 / wtfn / math.sqrt(2)) / p_in
        bins = _distance_bins(dist, w.bins)
        picks = np.array([_draw_weighted_centre(bins, w, rng) for _ in range(20000)])
        frac = np.mean(dist[picks] < 100 / 3)
        assert abs(frac - target) < 0.015, (wtfn, frac, target)
        assert abs(target - expect) < 0.01


# -- configuration, outputs, CLI -------------------------------------------------------------------

def test_thesis_configuration_builds(tmp_path):
    s = build_muscle(ROOT / "docs" / "muscle_ta.toml")
    fb, mu = s.fibres, s.units
    assert mu.sizes.sum() == len(fb) and len(mu) == 10
    assert abs(mu.sizes[-1] - 10 * mu.sizes[0]) <= 0.5
    assert mu.slow[:int(mu.slow.sum())].all()                # slow units are the smallest
    paths = write_outputs(s, tmp_path, plot_units=[1, 5, 10])
    lines = meshio.read(paths["fibres"])
    assert lines.cells[0].type == "line" and len(lines.cells[0].data) == len(fb.x) - len(fb)
    unit = lines.cell_data["motor_unit"][0]
    assert set(np.unique(unit)) == set(range(1, 11))
    st = json.loads((tmp_path / "statistics.json").read_text())
    assert st["fibres"] == len(fb) and st["motor_units"]["sizes"] == mu.sizes.tolist()
    assert (tmp_path / "motor_units.png").stat().st_size > 10000
    assert "| 10 |" in (tmp_path / "motor_units.md").read_text()


def test_user_mesh_round_trip(tmp_path):
    """The generated muscle written to VTU and read back as a user's mesh (compartments from the cell
    data) grows the same fibres."""
    mm = tibialis_anterior_mesh()
    mm.write_vtu(tmp_path / "ta.vtu")
    (tmp_path / "user.toml").write_text('[mesh]\nfile = "ta.vtu"\nlabels = "compartment"\nproximal = "zmax"\n'
                                        'distal = "zmin"\n[fibres]\ndiameter_um = 2000\n[motor_units]\ncount = 5\n')
    s = build_muscle(tmp_path / "user.toml")
    g = build_muscle(MuscleConfig.from_dict({"motor_units": {"count": 5}}))
    assert len(s.fibres) == len(g.fibres)
    assert np.allclose(np.sort(s.fibres.centre, axis=0), np.sort(g.fibres.centre, axis=0))
    # explicit compartments with a seed face that is not on the compartment's boundary
    (tmp_path / "bad.toml").write_text('[mesh]\nfile = "ta.vtu"\n[[compartments]]\nname = "deep"\n'
                                       'elements = [4, 5, 6, 7, 8, 9, 10, 11]\nseed_elements = [5]\n')
    with pytest.raises(ConfigError, match=r"bad.toml: fibres: compartment 'deep': the seed face .* seed element 5"):
        build_muscle(tmp_path / "bad.toml")


@pytest.mark.parametrize("text, message", [
    ("[fibres]\ndiameter_um = -5\n", r"\[fibres\] diameter_um: must be > 0"),
    ("[fibres]\ngp_spacing_mm = 0\n", r"\[fibres\] gp_spacing_mm: must be > 0"),
    ("[fibres]\nseeding = \"random\"\n", r"\[fibres\] seeding: must be 'arc_length' or 'xi'"),
    ("[motor_units]\nslow_percent = 120\n", r"\[motor_units\] slow_percent: must lie in \[0, 100\]"),
    ("[motor_units.slow_weighting]\npercent = -1\n", r"slow_weighting\] percent: must lie in \[0, 100\]"),
    ("[motor_units.fast_weighting]\npercent = 50\n", r"fast_weighting\] centre: a weighting needs a centre"),
    ("[motor_units]\ncount = 100000\n", r"\[motor_units\] count: 100000 motor units but only \d+ fibres"),
    ("[motor_units]\nratio = 0.5\n", r"\[motor_units\] ratio: must be >= 1"),
    ("[motor_units]\ncoutn = 3\n", r"\[motor_units\] coutn: unknown key"),
    ("[mesh]\ngenerator = \"tibialis_anterior\"\nsuperficial_pennation = 95\n", r"\[mesh\]: TA mesh: superficial_pennation"),
    ("[[compartments]]\nname = \"a\"\nelements = [0, 1]\nseed_face = 2\n", r"seed_face: must be 0 or 1"),
    ("[[compartments]]\nname = \"a\"\nelements = [0, 99]\n", r"element 99 does not exist"),
    ("[[compartments]]\nname = \"a\"\nelements = [0, 1]\nseed_elements = [3]\n", r"element 3 is not in compartment 'a'"),
    ("[[compartments]]\nname = \"a\"\nelements = [0, 1]\nseed_elements = [1.5]\n", r"seed_elements: must be a list of element indices"),
    ("[mesh]\nfile = \"nowhere.vtu\"\n", r"\[mesh\] file: .*nowhere.vtu does not exist"),
    ("fibres = 3\n[fibres]\n", r"not valid TOML"),
])
def test_configuration_errors(tmp_path, text, message):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        build_muscle(p)


def test_cli_build_muscle(tmp_path, capsys):
    rc = cli_main(["build-muscle", str(ROOT / "docs" / "muscle_ta.toml"), "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0 and "10 motor units" in out and (tmp_path / "fibres.vtu").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("[fibres]\ndiameter_um = 0\n")
    rc = cli_main(["build-muscle", str(bad), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.toml: [fibres] diameter_um: must be > 0" in err and "Traceback" not in err


def test_user_mesh_fibre_direction_from_cell_data(tmp_path):
    """A box whose two halves are compartments with fibres along xi_3 (cell data fibre_xi = 3) from
    xi_3 = 1 (seed_face = 1): fibres run down z, D apart; mixed fibre_xi in a compartment is refused."""
    from myoforge.runtime.mechanics import VTK_HEX27

    m = box_mesh((4.0, 2.0, 6.0), (2, 1, 2))
    labels = np.array([0, 1, 0, 1])
    path = tmp_path / "box.vtu"

    def write(fxi):
        meshio.Mesh(m.nodes, [("hexahedron27", m.elements[:, VTK_HEX27])],
                    cell_data={"compartment": [labels], "fibre_xi": [np.asarray(fxi)],
                               "seed_face": [np.ones(4, dtype=np.int64)]}).write(path)

    write([3, 3, 3, 3])
    s = build_muscle(MuscleConfig.from_dict({"mesh": {"file": str(path), "proximal": "zmax", "distal": "zmin"},
                                             "fibres": {"diameter_um": 500.0, "gp_spacing_mm": 0.5},
                                             "motor_units": {"count": 4}}))
    fb = s.fibres
    assert len(fb) == round(4.0 * 2.0 / 0.25) and len(s.muscle.compartments) == 2
    assert np.allclose(fb.x[fb.offsets[:-1], 2], 6.0) and np.allclose(fb.end[:, 2], 0.0)
    assert np.allclose(_perpendicular_spacing(fb, 0), 0.5)
    write([3, 3, 1, 3])
    with pytest.raises(ConfigError, match=r"cell data 'fibre_xi' must be .* compartment=0"):
        build_muscle(MuscleConfig.from_dict({"mesh": {"file": str(path)}, "motor_units": {"count": 1}}))


def test_fibre_count_matches_the_volume_over_fibre_length():
    """Evenly spaced fibres tile the muscle: count x D^2 (their cross-sections) equals the volume
    (the mechanics' quadrature of the mesh) over the mean fibre length, to a few per cent."""
    mm = tibialis_anterior_mesh()
    fb = grow_fibres(mm, 1.0, 6.25)
    volume = Mechanics(mm.mesh, MuscleMaterial(c1=2.0, c2=3.0, A2_max=1.0)).volume
    assert abs(len(fb) * 1.0 ** 2 / (volume / fb.length.mean()) - 1.0) < 0.03


def test_an_inverted_user_mesh_and_an_oversized_grid_are_refused_before_growth(tmp_path):
    """build-muscle used to accept an inverted mesh that Mechanics refuses, and gp_spacing_mm = 0.001 ran
    231 s into a MemoryError: both are refused at once, naming the element / the key and the estimate."""
    import time

    from myoforge.runtime.fem import VTK_HEX27, element_volumes

    m = box_mesh((4.0, 2.0, 6.0), (2, 1, 2))
    assert np.allclose(element_volumes(m), 12.0)
    inverted = m.elements.copy()
    inverted[3] = inverted[3].reshape(3, 3, 3)[:, :, ::-1].reshape(27)  # mirror element 3 in xi_1
    labels = np.array([0, 1, 0, 1])
    meshio.Mesh(m.nodes, [("hexahedron27", inverted[:, VTK_HEX27])], cell_data={"compartment": [labels]}).write(
        tmp_path / "inv.vtu")
    (tmp_path / "inv.toml").write_text('[mesh]\nfile = "inv.vtu"\nlabels = "compartment"\n[motor_units]\ncount = 1\n')
    with pytest.raises(ConfigError, match=r"inv.toml: \[mesh\]: element\(s\) 3 are inverted"):
        build_muscle(tmp_path / "inv.toml")
    (tmp_path / "fine.toml").write_text("[fibres]\ngp_spacing_mm = 0.001\n")
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"\[fibres\] gp_spacing_mm: about .* mechanical grid points"):
        build_muscle(tmp_path / "fine.toml")
    assert time.perf_counter() - t0 < 30


@pytest.mark.parametrize("percent, expected", [(50.0, 5), (30.0, 3), (0.0, 0), (100.0, 10), (54.0, 5), (56.0, 6)])
def test_weighting_percentage_takes_the_nearest_whole_units(percent, expected):
    """Ten equal units: the weighted share is the whole number of units nearest the percentage (an
    off-by-one gave 6 units, 60 %, for 50 %, and only 0 and 100 % were tested)."""
    from myoforge.runtime.muscle.motor_units import _weighted_units

    sizes = np.full(10, 12)
    got = _weighted_units(sizes, np.arange(10), percent, np.random.default_rng(0))
    assert len(got) == expected and len(set(got.tolist())) == expected
    uneven = np.array([5, 10, 20, 40, 80])
    got = _weighted_units(uneven, np.arange(5), 50.0, np.random.default_rng(1))
    share = uneven[got].sum() / uneven.sum()
    best = min(abs(uneven[list(s)].sum() / uneven.sum() - 0.5) for s in _prefixes(uneven, np.random.default_rng(1)))
    assert abs(share - 0.5) == pytest.approx(best)


def _prefixes(sizes, rng):
    order = rng.permutation(np.arange(len(sizes)))
    return [order[:k] for k in range(len(sizes) + 1)]


def test_the_docs_quote_the_5_2_1_structure_the_code_builds():
    """docs/whole_muscle.md said 1,156 grid points, fibres of 63-68 mm and 70 % slow for the 5.2.1 case, where
    build-muscle gives 4,318, 28-68 mm (mean 54.3) and 74.8 %: the sentence is now the code's own summary,
    and this test fails when the two drift apart (update the docs with the phrase it prints)."""
    from myoforge.runtime.muscle.report import structure_summary
    from myoforge.runtime.muscle.run import load_configuration

    mcfg, _, _ = load_configuration(ROOT / "docs" / "muscle_ta_5_2_1.toml")
    phrase = structure_summary(build_muscle(mcfg))
    doc = " ".join((ROOT / "docs" / "whole_muscle.md").read_text().split())
    assert phrase in doc, f"docs/whole_muscle.md should quote: {phrase}"


@pytest.mark.parametrize("text, message", [
    ("mesh = 5\n", r"\[mesh\]: must be a table"),
    ("fibres = 5\n", r"\[fibres\]: must be a table"),
    ("motor_units = 5\n", r"\[motor_units\]: must be a table"),
    ("[motor_units.slow_weighting]\npercent = 50.0\ncentre = [nan, 0.0, 0.0]\n",
     r"\[motor_units.slow_weighting\] centre: must be"),
    ("[motor_units]\nseed = -1\n", r"\[motor_units\] seed: must be >= 0"),
])
def test_a_structure_table_of_the_wrong_kind_is_refused_naming_it(tmp_path, text, message):
    """These gave a TypeError or AttributeError traceback (a NaN centre was taken as given)."""
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        MuscleConfig.from_toml(p)
