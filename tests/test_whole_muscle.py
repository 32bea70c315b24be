"""The whole muscle: recruitment against the equations, the mapping of MURFs onto the mesh, a force against
a closed-form fibre sum, interval independence, resume after a kill, and the run folder."""
from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import meshio
import numpy as np
import pytest

from myoforge.runtime.fem import VTK_HEX27, box_mesh
from myoforge.runtime.mechanics import f_active
from myoforge.runtime.muscle import MuscleConfig, build_muscle
from myoforge.runtime.muscle.activation import (ConstantDrive, FiringTrains, Ramp, Recruitment, StepRamp,
                                                TableDrive)
from myoforge.runtime.muscle.force import polyfit6, read_force_csv, rms_difference, write_force_csv
from myoforge.runtime.muscle.mapping import ActivationMap, MurfMap, gauss_average_matrix, junction_distance
from myoforge.runtime.muscle.simulation import (MurfSettings, WholeMuscle, activation_maxima,
                                                compute_activation_maxima)

HERE = Path(__file__).parent


# -- recruitment (thesis 4.17-4.23) -------------------------------------------------------------------

def test_thresholds_emax_and_peak_rates_follow_the_equations():
    r = Recruitment(10)
    raw = np.exp(np.log(30.0) / 10 * np.arange(1, 11))
    assert np.allclose(r.rte_raw, raw) and math.isclose(r.rte_raw[-1], 30.0)
    assert np.allclose(r.pfr, 35.0 - 10.0 * raw / 30.0)
    # E_max = (PFR_n - MFR)/Ge + RR = (25 - 8)/1 + 30
    assert math.isclose(r.E_max, 47.0)
    assert np.allclose(r.thresholds, raw / 47.0)


def test_rates_start_at_the_minimum_rise_with_the_gain_and_cap_at_the_peak():
    r = Recruitment(10, MFR_first=6.0, MFR_last=10.0)
    rte = r.thresholds
    mfr = np.linspace(6.0, 10.0, 10)
    at = np.array([r.rates(e)[i] for i, e in enumerate(rte)])
    assert np.allclose(at, mfr)                                   # at threshold: the minimum rate
    below = np.array([r.rates(e - 1e-9)[i] for i, e in enumerate(rte)])
    assert np.all(below == 0.0)
    E = rte[3] + 0.1
    assert math.isclose(r.rates(E)[3], min(1.0 * 0.1 * r.E_max + mfr[3], r.pfr[3]))
    assert np.allclose(r.rates(1.0), r.pfr) and np.allclose(r.rates(1.3), r.pfr)   # E >= 1: all at the peak
    assert np.all(np.diff([r.rates(e)[5] for e in np.linspace(0, 1, 50)]) >= 0)


def test_fes_recruits_the_largest_units_first_and_fires_them_together():
    rec = Recruitment(5)
    tr = FiringTrains(rec, ConstantDrive(1.0 - rec.thresholds[2] + 1e-9, hz=20.0), mode="fes")
    spikes = tr.advance(0.0, 200.0)
    assert [len(s) for s in spikes] == [0, 0, 4, 4, 4]           # units 3-5 (thresholds 1 - RTE) only
    assert np.allclose(spikes[2], [0.0, 50.0, 100.0, 150.0]) and np.array_equal(spikes[2], spikes[4])


def test_jitter_statistics_match_the_rate_and_cv():
    rec = Recruitment(3, CV=0.2)
    tr = FiringTrains(rec, ConstantDrive(0.5), seed=7)
    s = np.concatenate(tr.advance(0.0, 60000.0)[:1])
    isi = np.diff(s)
    expected = 1000.0 / rec.rates(0.5)[0]
    assert abs(isi.mean() / expected - 1.0) < 0.02
    assert abs(isi.std() / isi.mean() - 0.2) < 0.02
    first = s[0] - math.ceil(0.0)  # recruited at t = 0
    assert 0.0 < first < 2.0 * expected


def test_trains_keep_their_history_across_intervals():
    """The same spikes whatever the interval length (1, 10 or 100 ms), so a slow unit's 10 Hz train
    survives T_phys = 10 ms (the thesis restarted each interval and needed T_phys >= 100 ms)."""
    rec = Recruitment(6)
    drive = Ramp(0.1, 0.9, 0.0, 400.0)
    out = []
    for t_phys in (1.0, 10.0, 100.0):
        tr = FiringTrains(rec, drive, seed=11)
        for k in range(int(400 / t_phys)):
            tr.advance(k * t_phys, (k + 1) * t_phys)
        out.append(tr.spikes)
    assert out[0] == out[1] == out[2]
    one = Recruitment(1, MFR_first=10.0, CV=0.0)
    slow = FiringTrains(one, ConstantDrive(one.thresholds[0]), seed=1)  # at threshold: 10 Hz
    for k in range(40):
        slow.advance(k * 10.0, (k + 1) * 10.0)
    assert np.allclose(np.diff(slow.spikes[0]), 100.0) and math.isclose(slow.spikes[0][0], 50.0)


def test_checkpointed_trains_continue_identically():
    rec = Recruitment(4)
    a = FiringTrains(rec, Ramp(0.2, 1.0, 0.0, 300.0), seed=5)
    a.advance(0.0, 150.0)
    state = json.loads(json.dumps(a.state()))
    b = FiringTrains(rec, Ramp(0.2, 1.0, 0.0, 300.0), seed=5)
    b.restore(state)
    assert [list(x) for x in a.advance(150.0, 300.0)] == [list(x) for x in b.advance(150.0, 300.0)]


def test_drives():
    ramp = Ramp(0.0, 1.0, 0.0, 500.0)
    step = StepRamp(ramp, 100.0)
    assert step.E(0.0) == step.E(99.9) == pytest.approx(0.1) and step.E(450.0) == pytest.approx(0.9)
    table = TableDrive([0.0, 100.0], [0.3, 0.6], [20.0, 40.0])
    assert table.E(50.0) == 0.3 and table.E(100.0) == 0.6 and table.frequency(150.0) == 40.0


# -- mapping (thesis 5.1 steps 2-3) -------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_muscle():
    return build_muscle(MuscleConfig.from_dict({"motor_units": {"count": 4}, "fibres": {"diameter_um": 4000}}))


def test_grid_points_take_the_murf_value_at_their_distance_from_the_junction(small_muscle):
    fb = small_muscle.fibres
    x = np.linspace(0.0, 80.0, 641)                      # longer than every fibre: nothing beyond
    values = np.abs(x - 40.0)                            # value = distance from the stimulated centre
    m = MurfMap.build(fb, small_muscle.units.fibre_unit, 4, x)
    got = m.matrix @ np.tile(values, 4)
    assert m.beyond == 0 and np.allclose(got, junction_distance(fb), atol=1e-12)
    short = MurfMap.build(fb, small_muscle.units.fibre_unit, 4, np.linspace(0.0, 20.0, 161))
    clipped = short.matrix @ np.tile(np.abs(np.linspace(0.0, 20.0, 161) - 10.0), 4)
    assert short.beyond == int(np.sum(junction_distance(fb) > 10.0 + 1e-9)) > 0
    assert np.allclose(clipped, np.minimum(junction_distance(fb), 10.0), atol=1e-12)


def test_uniform_field_maps_exactly_and_one_unit_stays_in_its_elements(small_muscle):
    s = small_muscle
    ne = len(s.muscle.mesh.elements)
    amap = ActivationMap.build(s.fibres, s.units.fibre_unit, 4, np.linspace(0, 32, 257), ne)
    g = amap.gauss_points(np.full((4, 257), 0.37))
    has = np.bincount(s.fibres.element, minlength=ne) > 0
    assert has.all() and np.allclose(g, 0.37, rtol=0, atol=1e-14)
    one = np.zeros((4, 257))
    one[2] = 1.0
    g = amap.gauss_points(one)
    pts_unit = s.units.fibre_unit[np.repeat(np.arange(len(s.fibres)), s.fibres.counts())] == 2
    own = np.unique(s.fibres.element[pts_unit])
    assert np.all(g[np.setdiff1d(np.arange(ne), own)] == 0.0) and np.all(g[own].max(axis=1) > 0)


def test_averaging_does_not_depend_on_fibre_order(small_muscle):
    from dataclasses import replace

    fb = small_muscle.fibres
    rng = np.random.default_rng(3)
    order = rng.permutation(len(fb))
    idx = np.concatenate([np.arange(fb.offsets[f], fb.offsets[f + 1]) for f in order])
    counts = fb.counts()[order]
    perm = replace(fb, x=fb.x[idx], xi=fb.xi[idx], element=fb.element[idx],
                   offsets=np.concatenate([[0], np.cumsum(counts)]), length=fb.length[order],
                   centre=fb.centre[order], end=fb.end[order], compartment=fb.compartment[order],
                   seed_element=fb.seed_element[order])
    values = rng.random(len(fb.x))
    ne = len(small_muscle.muscle.mesh.elements)
    a = gauss_average_matrix(fb, ne) @ values
    b = gauss_average_matrix(perm, ne) @ values[idx]
    assert np.allclose(a, b, rtol=1e-13, atol=1e-15)


# -- the force against a closed form ------------------------------------------------------------------

def _box_structure(tmp_path):
    """One 18 x 18 x 10 mm element, fibres along x (D = 1 mm: 18 x 18 of them), two units split at y = 9."""
    m = box_mesh((10.0, 18.0, 18.0), (1, 1, 1))
    path = tmp_path / "box.vtu"
    meshio.Mesh(m.nodes, [("hexahedron27", m.elements[:, VTK_HEX27])],
                cell_data={"compartment": [np.array([0])], "fibre_xi": [np.array([1])],
                           "seed_face": [np.array([0])]}).write(path)
    s = build_muscle(MuscleConfig.from_dict({"mesh": {"file": str(path), "proximal": "xmax", "distal": "xmin"},
                                             "fibres": {"diameter_um": 1000.0, "gp_spacing_mm": 2.0},
                                             "motor_units": {"count": 2}}))
    assert len(s.fibres) == 324
    y = s.fibres.centre[:, 1]
    s.units.fibre_unit = np.where(y < 9.0, 0, 1)
    s.units.slow = np.array([False, True])
    return s


class _ConstantPool:
    """Stands in for the MURFs: each unit's A_1, A_2 constant along the fibre and in time."""

    def __init__(self, values, n_nodes):
        self.values, self.n_nodes, self.cpu_seconds = values, n_nodes, 0.0
        self.slow = np.array([False, True])
        self.x = np.linspace(0.0, 32.0, n_nodes)
        self.states = [np.zeros(1), np.zeros(1)]

    def advance(self, t0, t1, spikes, progress=None):
        n = int(round(t1 - t0))
        A = np.repeat(np.asarray(self.values, float)[:, None, None], n, axis=1) * np.ones((1, 1, self.n_nodes))
        return A, A

    def close(self):
        pass


def test_force_equals_the_closed_form_fibre_sum(tmp_path):
    """With A constant along each fibre, the fixed-fixed block does not deform (u = 0 solves the discrete
    problem), every fibre is at lambda = 1 and the distal force is sum_f D^2 sigma_f(A_f), with
    sigma_f = A_2/A2max sigma_active f_active(1) (the passive term is 0 at lambda = 1)."""
    s = _box_structure(tmp_path)
    maxima = {"shorten_fast": {"A_1": 2.0, "A_2": 1.5}, "shorten_slow": {"A_1": 8.0, "A_2": 6.0}}
    trains = FiringTrains(Recruitment(2), ConstantDrive(0.0))
    wm = WholeMuscle(s, trains, t_phys=2.0, duration=2.0, maxima=maxima, tol=1e-12)
    raw = np.array([0.9, 3.0])  # unit 0 fast, unit 1 slow (raw uM): normalised 0.6 and 0.5
    wm.pool = _ConstantPool(raw, len(wm.pool.x))
    r = wm.run(keep_fields=True)
    a2n = raw / np.array([1.5, 6.0])
    per_fibre = np.where(s.units.fibre_unit == 0, a2n[0], a2n[1])
    expected = 1.0 ** 2 * 0.3 * float(f_active(1.0)[0]) * per_fibre.sum()
    assert np.max(np.abs(r.u)) < 1e-9
    assert r.force[-1, 0] == pytest.approx(-expected, rel=1e-9) or r.force[-1, 0] == pytest.approx(expected, rel=1e-9)
    assert abs(r.force[-1, 1]) < 1e-9 * expected and abs(r.force[-1, 2]) < 1e-9 * expected
    assert r.fibre_sum[-1] == pytest.approx(expected, rel=1e-9)


# -- the coupled run ----------------------------------------------------------------------------------

TINY = """[fibres]
diameter_um = 4000.0
[motor_units]
count = 3
[activation]
seed = 3
[protocol]
duration_ms = {duration}
t_phys_ms = {t_phys}
drive = "ramp"
E_start = 0.6
E_end = 1.0
[murf]
length_mm = 4.0
dx_mm = 0.125
"""


def _tiny(tmp_path, name, duration=30.0, t_phys=10.0):
    p = tmp_path / f"{name}.toml"
    p.write_text(TINY.format(duration=duration, t_phys=t_phys))
    return p


def test_the_force_does_not_depend_on_the_interval_length(tmp_path):
    """Trains keep their history and MURFs continue from their state: T_phys = 10 and 15 ms give the
    same spikes and the same force (to the MURFs' Newton tolerance, restarted at other times)."""
    from myoforge.runtime.muscle.run import simulate_muscle

    a, _ = simulate_muscle(_tiny(tmp_path, "a", t_phys=10.0), tmp_path / "a")
    b, _ = simulate_muscle(_tiny(tmp_path, "b", t_phys=15.0), tmp_path / "b")
    assert a.spikes == b.spikes and sum(len(s) for s in a.spikes) >= 2
    assert np.allclose(a.force, b.force, rtol=1e-5, atol=1e-6 * np.abs(a.force).max())
    assert a.magnitude[-1] > a.magnitude[0] * 1.02  # the spikes raise the force


def test_resume_after_a_kill_gives_the_same_trace_bit_for_bit(tmp_path):
    from myoforge.runtime.muscle.run import simulate_muscle

    cfg = _tiny(tmp_path, "r", duration=40.0, t_phys=10.0)
    simulate_muscle(cfg, tmp_path / "whole")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "myoforge", "simulate-muscle", str(cfg), "--out",
                             str(tmp_path / "killed")], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ck = tmp_path / "killed" / "checkpoint.npz"
    t0 = time.time()
    while not ck.exists() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(60)
    assert ck.exists(), proc.stderr.read().decode()
    with np.load(ck) as z:
        done = json.loads(str(z["meta"]))["interval"]
    assert done < 4, "the run finished before it was killed: nothing was resumed"
    stale = tmp_path / "killed" / ".checkpoint.npz.k1ll3d.part"  # as a kill during the write leaves it
    stale.write_bytes(b"half a checkpoint")
    simulate_muscle(cfg, tmp_path / "killed", resume=True)
    assert not stale.exists()
    assert (tmp_path / "killed" / "force.csv").read_text() == (tmp_path / "whole" / "force.csv").read_text()


def test_cli_run_folder_and_compare(tmp_path, capsys, monkeypatch):
    from myoforge.cli import main

    cfg = _tiny(tmp_path, "c", duration=20.0, t_phys=10.0)
    monkeypatch.setenv("MYOFORGE_PROGRESS_INTERVAL", "0")  # a record at every update, as a long run's log has
    assert main(["simulate-muscle", str(cfg), "--out", str(tmp_path / "run")]) == 0
    out, err = capsys.readouterr()
    assert "peak |F|" in out and "R^2" in out
    # stderr is not a terminal here (as under nohup or a scheduler): progress comes as log lines with an ETA
    assert "\r" not in err
    assert re.search(r"^\d\d:\d\d:\d\d whole muscle: 5 / 20 ms \(25 %\), interval 1/2: mechanics 5/10 ms, "
                     r"\|F\| = [0-9.]+ N, \d+ s elapsed, ETA \d+ s$", err, re.M), err
    assert re.search(r"interval 2/2: MURFs \d/\d", err) and re.search(r"20 / 20 ms \(100 %\).*, done after", err)
    for f in ("force.csv", "force.png", "run.json", "config.toml", "muscle_final.vtu", "series/muscle.pvd"):
        assert (tmp_path / "run" / f).exists(), f
    pvd = (tmp_path / "run" / "series" / "muscle.pvd").read_text()
    assert pvd.count("<DataSet") == 6 and 'timestep="20"' in pvd  # every 10 ms: mesh, points, force at 10, 20
    m = meshio.read(tmp_path / "run" / "series" / "muscle_000020.vtu")
    assert "A2_normalised" in m.cell_data and "displacement" in m.point_data
    f = meshio.read(tmp_path / "run" / "series" / "force_000020.vtu").point_data["force_N"][0]
    csv = read_force_csv(tmp_path / "run" / "force.csv")
    assert np.allclose(f, [csv["Fx_N"][-1], csv["Fy_N"][-1], csv["Fz_N"][-1]], rtol=1e-12)
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["settings"]["units"] == 3 and "murfs_wall" in info["timings_s"]
    assert main(["compare-force", str(tmp_path / "run" / "force.csv"), str(tmp_path / "run" / "force.csv")]) == 0
    assert "RMS difference (eq. 5.5, each trace / its maximum): 0.0000" in capsys.readouterr().out


@pytest.mark.parametrize("text, message", [
    ("[protocol]\nt_phys_ms = 7\nduration_ms = 20\n", r"\[protocol\] t_phys_ms: must be a whole number"),
    ("[protocol]\ndrive = \"sine\"\n", r"\[protocol\] drive: must be"),
    ("[protocol]\nE_end = nan\n", r"\[protocol\] E_end: must be finite"),
    ("[protocol]\ndrive = \"table\"\ntable = [[0, 0.5], [0, 0.6]]\n", r"row times must increase"),
    ("[activation]\nmode = \"fes\"\n", r"\[protocol\] frequency_hz: FES"),
    ("[activation]\nCV = 2\n", r"\[activation\] CV: must lie in"),
    ("[activation]\nseed = 1.5\n", r"\[activation\] seed: must be an integer"),
    ("[activation]\nseed = -1\n", r"\[activation\] seed: must be >= 0"),
    ("[mechanics]\nc1_MPa = -1\n", r"\[mechanics\] c1_MPa: must be > 0"),
    ("[murf]\nfast_model = \"nope\"\n", r"\[murf\] fast_model: no bundled model"),
    ("[murf]\nlengthmm = 3\n", r"\[murf\] lengthmm: unknown key"),
    ("[mechanics]\nattachments = \"glued\"\n", r"\[mechanics\] attachments: must be"),
    ("[murf]\nstimulus_step = \"membrane\"\n", r"\[murf\] stimulus_step: must be reaction or diffusion"),
    ("[murf]\ndt_ms = 1e-9\n", r"\[murf\] dt_ms: dt = 1e-09 ms over 500 ms is 5e\+11 splitting steps of 513 nodes "
                             r"\(about .* CPU hours\)"),
])
def test_simulation_configuration_errors(tmp_path, text, message):
    from myoforge.runtime.muscle import ConfigError
    from myoforge.runtime.muscle.run import load_configuration

    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_configuration(p)


def test_the_murfs_stimulus_step_reaches_the_fibre(tmp_path):
    """[murf] stimulus_step becomes a Fibre option of every MURF and part of its cache key; left out, the
    MURFs give the pulse to the diffusion step (the default), and say so in the key."""
    from myoforge.runtime.muscle.run import load_configuration
    from myoforge.runtime.muscle.simulation import murf_origin

    p = tmp_path / "c.toml"
    settings = []
    for text in ("[murf]\nstimulus_step = \"reaction\"\n", "[murf]\nstimulus_step = \"diffusion\"\n", ""):
        p.write_text(text)
        settings.append(load_configuration(p)[1].murf_settings())
    assert [s.options for s in settings] == [{"stimulus_step": "reaction"}, {"stimulus_step": "diffusion"},
                                             {"stimulus_step": "diffusion"}]
    thesis, diffusion, default = (murf_origin(s, False) for s in settings)
    assert thesis != diffusion and default == diffusion


# -- analysis (5.2, 5.4) ------------------------------------------------------------------------------

def test_sixth_order_fit_and_rms_against_closed_forms(tmp_path):
    t = np.linspace(0.0, 500.0, 501)
    s = t / 500.0
    y = 1 + 2 * s - 3 * s ** 2 + s ** 6
    coef, fit, r2 = polyfit6(t, y)
    assert np.allclose(coef, [1, 2, -3, 0, 0, 0, 1], atol=1e-8) and r2 == pytest.approx(1.0, abs=1e-12)
    noisy = y + np.where(np.arange(501) % 2, 0.1, -0.1)
    _, fit, r2 = polyfit6(t, noisy)
    resid = np.sum((noisy - fit) ** 2)
    assert r2 == pytest.approx(1 - resid / (np.sum(noisy ** 2) - np.sum(noisy) ** 2 / 501))
    assert rms_difference(2 * y, y) == 0.0
    assert rms_difference([1.0, 0.0], [0.0, 1.0], normalise=False) == pytest.approx(1.0)
    write_force_csv(tmp_path / "f.csv", t, np.column_stack([y, 0 * y, 0 * y]))
    back = read_force_csv(tmp_path / "f.csv")
    assert np.array_equal(back["F_N"], np.abs(y))


def test_stored_activation_maxima_are_what_the_simulation_gives():
    for model in ("shorten_fast", "shorten_slow"):
        stored = activation_maxima(model)
        fresh = compute_activation_maxima(model)
        for k in stored:
            assert fresh[k] == pytest.approx(stored[k], rel=1e-6)
    fast, slow = activation_maxima("shorten_fast"), activation_maxima("shorten_slow")
    # thesis Figs. 3.1-3.3: fast A up to ~2 uM, slow up to ~9 uM
    assert 1.0 < fast["razumova/A_2"] < 3.0 and 5.0 < slow["razumova/A_2"] < 12.0


def test_mpi_two_ranks_give_the_serial_result_exactly(tmp_path):
    """mpiexec -n 2: the MURFs split over two ranks, rank 0 maps and solves; force.csv is the serial one."""
    pytest.importorskip("mpi4py")
    import shutil

    from myoforge.runtime.muscle.run import simulate_muscle

    beside = Path(sys.executable).parent / "mpiexec"  # the mpich wheel's launcher, where pip put it
    mpiexec = shutil.which("mpiexec") or (str(beside) if beside.exists() else None)
    if mpiexec is None:
        pytest.skip("mpi4py is installed but no mpiexec is on PATH")
    cfg = _tiny(tmp_path, "m", duration=20.0, t_phys=10.0)
    simulate_muscle(cfg, tmp_path / "serial")
    proc = subprocess.run([mpiexec, "-n", "2", sys.executable, "-m", "myoforge", "simulate-muscle", str(cfg),
                           "--out", str(tmp_path / "mpi"), "--mpi"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "mpi" / "force.csv").read_text() == (tmp_path / "serial" / "force.csv").read_text()


def test_the_pi_controller_against_a_first_order_plant():
    """A plant F = 10 E (N) held over each 10 ms interval: the PI loop settles on the target 6 N with
    no steady error (integral action), E stays in [0, 1], and an unreachable target does not wind up."""
    from myoforge.runtime.muscle.activation import ClosedLoopDrive, TargetTable

    d = ClosedLoopDrive(TargetTable(np.array([0.0]), np.array([6.0])), Kp=0.02, Ki=2.0)
    F = 0.0
    for k in range(300):
        F = 10.0 * d.E(k * 10.0)
        d.update((k + 1) * 10.0, F, 10.0)
    assert F == pytest.approx(6.0, rel=1e-3) and 0.0 <= d.value <= 1.0
    high = ClosedLoopDrive(TargetTable(np.array([0.0]), np.array([50.0])), Kp=0.02, Ki=2.0)
    for k in range(100):
        high.update((k + 1) * 10.0, 10.0 * high.E(k * 10.0), 10.0)
    assert high.value == 1.0 and high.Ki * high.integral < 1.0 + 0.02 * 40  # no wind-up past saturation
    high.target = TargetTable(np.array([0.0]), np.array([5.0]))
    high.update(1010.0, 10.0, 10.0)
    assert high.value < 1.0  # leaves saturation at once when the target drops


def test_closed_loop_run_raises_the_drive_toward_a_target(tmp_path):
    from myoforge.runtime.muscle.run import simulate_muscle

    p = tmp_path / "cl.toml"
    p.write_text(TINY.format(duration=30.0, t_phys=10.0).replace('drive = "ramp"', 'drive = "closed_loop"\n'
                 'target = [[0.0, 50.0], [30.0, 50.0]]\nKp = 0.002\nKi = 0.4').replace("E_start = 0.6\n", "E_start = 0.2\n"))
    simulate_muscle(p, tmp_path / "cl")
    hist = json.loads((tmp_path / "cl" / "run.json").read_text())["drive_history"]  # (t, F, target, next E)
    assert len(hist) == 3 and all(h[1] < h[2] for h in hist)                # the force stays below 50 N
    assert all(b[3] > a[3] for a, b in zip(hist, hist[1:])) and 0.2 < hist[0][3] < hist[-1][3] < 1.0  # E rises


def test_a_short_coupled_run_reproduces_the_stored_trace(tmp_path):
    """Regression (tests/reference/make_whole_muscle_reference.py says how the trace was made and why it
    is not a correctness reference): 3 units, 30 ms, to 1e-6 of the peak force."""
    from myoforge.runtime.muscle.run import simulate_muscle

    ref = read_force_csv(HERE / "reference" / "whole_muscle_small.csv")
    simulate_muscle(_tiny(tmp_path, "s", duration=30.0, t_phys=10.0), tmp_path / "s")
    got = read_force_csv(tmp_path / "s" / "force.csv")
    assert np.array_equal(got["time_ms"], ref["time_ms"])
    scale = np.abs(ref["F_N"]).max()
    for col in ("Fx_N", "Fy_N", "Fz_N", "F_N", "fibre_sum_N"):
        assert np.max(np.abs(got[col] - ref[col])) <= 1e-6 * scale, col


def test_rigid_attachments_transmit_the_fibre_sum():
    """With the aponeurosis and the fibre origins held (rigid, as tendon and bone are ~1000x stiffer than
    muscle), uniformly activated fibres cannot shorten: the tendon-side reaction is the fibres' summed
    force projected on the line of action, D^2 sigma_active f_active(1) sum_f |d_f . line|, to 2 %.
    With only the end faces held (the thesis), the soft matrix lets the fibres shorten and the force is
    a small fraction of it (docs/whole_muscle.md)."""
    s = build_muscle(MuscleConfig.from_dict({}))
    fb = s.fibres
    line = s.muscle.line_of_action()
    d = fb.end - fb.x[fb.offsets[:-1]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    fibre_sum = fb.diameter ** 2 * 0.3 * float(f_active(1.0)[0]) * np.abs(d @ line).sum()
    forces = {}
    for att in ("ends", "aponeurosis_and_origins"):
        wm = WholeMuscle(s, FiringTrains(Recruitment(len(s.units)), ConstantDrive(0.0)), attachments=att)
        wm.mechanics.set_activation(1.0, 1.0)
        sol = wm.mechanics.solve(wm.fixed, load_steps=4)
        forces[att] = float(np.linalg.norm(wm.mechanics.reaction_force(sol.u, sol.p, wm.distal)))
    assert forces["aponeurosis_and_origins"] == pytest.approx(fibre_sum, rel=0.02)
    assert forces["ends"] < 0.1 * fibre_sum


def test_a_compiled_models_maxima_are_computed_once_and_cached(tmp_path, monkeypatch):
    """A kernel module that is not bundled: the 40 Hz maxima are computed on first use, written beside the
    module in its cache entry, and read back after (no second simulation)."""
    from conftest import SHORTEN, SHORTEN_ROLES, compiled

    import myoforge.runtime.muscle.simulation as sim

    m = compiled(SHORTEN, roles=SHORTEN_ROLES)
    cached = Path(m.__file__).parent / "activation_maxima_40Hz.json"
    cached.unlink(missing_ok=True)
    first = activation_maxima(m)
    assert cached.exists() and first == pytest.approx(activation_maxima("shorten_fast"), rel=1e-6)
    monkeypatch.setattr(sim, "compute_activation_maxima", lambda model: pytest.fail("computed again"))
    assert activation_maxima(m) == first


def test_a_cellml_file_per_fibre_type_drives_the_muscle(tmp_path, fresh_cache):
    """[murf] fast_model names a CellML file (compiled in a child process through the cache) with its roles:
    the same Shorten file as the bundled fast model gives the bundled run's force; a model without the
    crossbridge roles is refused, naming the role the fibre stress needs."""
    from conftest import SHORTEN, SHORTEN_ROLES

    from myoforge.runtime.errors import ModelRoleError
    from myoforge.runtime.muscle.run import simulate_muscle

    a, _ = simulate_muscle(_tiny(tmp_path, "bundled", duration=20.0), tmp_path / "a")
    # the same module as test_a_compiled_models_maxima_are_computed_once_and_cached (one compile)
    roles = "fast_roles = { " + ", ".join(f'{r} = "{n}"' for r, n in SHORTEN_ROLES.items()) + " }"
    cfg = _tiny(tmp_path, "file", duration=20.0)
    cfg.write_text(cfg.read_text() + f'fast_model = "{SHORTEN}"\n{roles}\n')
    b, _ = simulate_muscle(cfg, tmp_path / "b")
    assert a.spikes == b.spikes
    assert np.allclose(a.force, b.force, rtol=1e-9, atol=1e-12)
    hh = Path(__file__).parent / "models" / "hh_axon.cellml"
    cfg.write_text(_tiny(tmp_path, "hh").read_text() + f'fast_model = "{hh}"\nfast_roles = {{ voltage = '
                   '"membrane/V", stimulus = "membrane/i_stim" }\n')
    with pytest.raises(ModelRoleError, match="crossbridge_a1"):
        simulate_muscle(cfg, tmp_path / "c")


# -- checkpoints and the MURF cache: other models, other muscles, damage -------------------------------

def _constant_muscle(s, duration, states):
    maxima = {"shorten_fast": {"A_1": 2.0, "A_2": 1.5}, "shorten_slow": {"A_1": 8.0, "A_2": 6.0}}
    wm = WholeMuscle(s, FiringTrains(Recruitment(2), ConstantDrive(0.0)), t_phys=2.0, duration=duration,
                     maxima=maxima, tol=1e-12)
    wm.pool = _ConstantPool([0.9, 3.0], len(wm.pool.x))
    wm.pool.states = states
    return wm


def _folder(path):
    path.mkdir(exist_ok=True)
    return path


def test_a_checkpoint_keeps_murf_states_of_different_lengths(tmp_path):
    """A fast model of 58 states beside a slow one of 56: the checkpoint holds each unit's state as it is
    (it used to stack them into one array and fail)."""
    s = _box_structure(tmp_path)
    wm = _constant_muscle(s, 4.0, [np.arange(58.0), np.arange(56.0) + 0.5])
    first = wm.run(checkpoint=_folder(tmp_path / "run"))
    back = _constant_muscle(s, 4.0, [None, None])
    again = back.run(checkpoint=tmp_path / "run", resume=True)
    assert [len(x) for x in back.pool.states] == [58, 56]
    assert np.array_equal(back.pool.states[0], np.arange(58.0)) and np.array_equal(back.pool.states[1],
                                                                                   np.arange(56.0) + 0.5)
    assert np.array_equal(first.force, again.force)


def test_a_damaged_or_foreign_checkpoint_is_refused_naming_the_file(tmp_path):
    from myoforge.runtime.errors import DamagedFileError

    s = _box_structure(tmp_path)
    _constant_muscle(s, 4.0, [np.zeros(3), np.zeros(3)]).run(checkpoint=_folder(tmp_path / "run"))
    ck = tmp_path / "run" / "checkpoint.npz"
    good = ck.read_bytes()
    for damage in (good[: len(good) // 2], b"", good[:200] + bytes([good[200] ^ 0xFF]) + good[201:]):
        ck.write_bytes(damage)
        with pytest.raises(DamagedFileError, match="checkpoint.npz"):
            _constant_muscle(s, 4.0, [None, None]).run(checkpoint=tmp_path / "run", resume=True)
    # an entry whose values were changed and saved again as a plain .npz (no checksum)
    ck.write_bytes(good)
    with np.load(ck) as z:
        arrays = {k: z[k] for k in z.files if k != "_sha256"}
    arrays["u"] = arrays["u"] + 1.0
    np.savez(ck, **arrays)
    with pytest.raises(DamagedFileError, match="no checksum"):
        _constant_muscle(s, 4.0, [None, None]).run(checkpoint=tmp_path / "run", resume=True)
    # a checkpoint of a longer run (it claims more intervals than this run has)
    _constant_muscle(s, 8.0, [np.zeros(3), np.zeros(3)]).run(checkpoint=_folder(tmp_path / "long"))
    with pytest.raises(ValueError, match="duration: 8.0 in the checkpoint, 4.0 now"):
        _constant_muscle(s, 4.0, [None, None]).run(checkpoint=tmp_path / "long", resume=True)


def test_resume_refuses_the_checkpoint_of_another_muscle_naming_the_key(tmp_path):
    """A checkpoint made with another [motor_units] seed or [fibres] gp_spacing_mm is another muscle."""
    from myoforge.runtime.muscle.run import simulate_muscle

    cfg = _tiny(tmp_path, "first", duration=10.0)
    simulate_muscle(cfg, tmp_path / "run")
    for table, line in (("[motor_units]", "seed = 7"), ("[fibres]", "gp_spacing_mm = 5.0")):
        other = tmp_path / "other.toml"
        other.write_text(cfg.read_text().replace(table, f"{table}\n{line}"))
        key = line.split(" ")[0]
        with pytest.raises(ValueError, match=rf"structure\.\w+\.{key}: .* in the checkpoint"):
            simulate_muscle(other, tmp_path / "run", resume=True)


def test_a_damaged_murf_cache_entry_runs_again_and_a_read_only_cache_is_skipped(tmp_path):
    from myoforge.runtime.muscle.simulation import MurfCache

    cache = MurfCache(tmp_path / "cache")
    entry = (np.ones((2, 3)), np.full((2, 3), 2.0), np.arange(5.0), 1.0)
    cache.put("ab" + "0" * 62, entry)
    path = cache._path("ab" + "0" * 62)
    a1, a2, state, _ = cache.get("ab" + "0" * 62)
    assert np.array_equal(a1, entry[0]) and np.array_equal(state, entry[2])
    good = path.read_bytes()
    for damage in (good[:40], b""):
        path.write_bytes(damage)
        assert cache.get("ab" + "0" * 62) is None
    with np.load(io.BytesIO(good)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["A1"] = arrays["A1"] * 10  # wrong values under the old checksum
    np.savez(path, **arrays)
    assert cache.get("ab" + "0" * 62) is None
    # a cache that cannot be written (a file where its folder should be: mode bits do not stop root)
    blocked = tmp_path / "blocked"
    blocked.write_text("not a folder")
    with pytest.warns(UserWarning, match="without the MURF cache"):
        c = MurfCache(blocked / "murfs")
    c.put("cd" + "0" * 62, entry)
    assert c.get("cd" + "0" * 62) is None


def test_a_fast_model_with_more_states_than_the_slow_one_runs_resumes_and_caches(tmp_path, fresh_cache):
    """docs/own_model.md section 5: a 58-state fast model of the user's own beside the bundled slow model
    (56 states), with the checkpoint, the MURF cache and a resume."""
    from conftest import SHORTEN_ROLES, shorten_with_two_more_states

    from myoforge.runtime.muscle.run import simulate_muscle

    model = shorten_with_two_more_states(tmp_path)
    roles = "fast_roles = { " + ", ".join(f'{r} = "{n}"' for r, n in SHORTEN_ROLES.items()) + " }"
    cfg = _tiny(tmp_path, "mixed", duration=20.0)
    text = cfg.read_text().replace("count = 3", "count = 3\nslow_percent = 40.0")
    cfg.write_text(text + f'fast_model = "{model}"\n{roles}\n')
    a, _ = simulate_muscle(cfg, tmp_path / "a", murf_cache=tmp_path / "murfs")
    assert 0 < a.slow.sum() < len(a.slow)
    with np.load(tmp_path / "a" / "checkpoint.npz") as z:
        sizes = {z[k].size for k in z.files if k.startswith("murf_state_")}
    assert sizes == {33 * 58, 33 * 56}  # 33 nodes of 4 mm at 0.125 mm
    b, _ = simulate_muscle(cfg, tmp_path / "b", murf_cache=tmp_path / "murfs")
    assert b.timings["murf_intervals"]["from_cache"] > 0 and b.timings["murf_intervals"]["run"] == 0
    assert np.array_equal(a.force, b.force)
    c, _ = simulate_muscle(cfg, tmp_path / "a", resume=True)
    assert np.array_equal(a.force, c.force)


def test_murf_options_are_checked_once_and_reach_their_consumer():
    """stimulus_duration is the tissue's (FibreParameters), not a Fibre argument: it used to be passed to
    Fibre(**options) and raise a TypeError; an unknown option is refused when the settings are made."""
    from myoforge.runtime.muscle.simulation import MurfPool, _advance_murf

    with pytest.raises(ValueError, match="'stimulus_length' unknown.*stimulus_duration"):
        MurfSettings(length=4.0, dx=0.125, options={"stimulus_length": 0.2})
    runs = {}
    for width in (0.1, 0.5):
        settings = MurfSettings(length=4.0, dx=0.125, options={"stimulus_duration": width,
                                                               "stimulus_step": "diffusion"})
        assert settings.tissue().stimulus_duration == width and "stimulus_duration" not in settings.fibre_options()
        runs[width] = _advance_murf(("shorten_fast", settings, None, np.array([0.0]), 3.0))
        pool = MurfPool(np.array([False]), settings)
        pool.advance(0.0, 2.0, [np.array([0.0])])  # the pool reads the same width
    assert not np.array_equal(runs[0.1][0], runs[0.5][0])  # a longer pulse: another fibre


def test_compare_force_refuses_unsorted_non_finite_and_zero_traces(tmp_path, capsys):
    """Rows in descending time gave R^2 -0.0000 (0.9970 sorted), NaN/inf/all-zero traces printed nan, all
    with rc 0."""
    from myoforge.cli import main

    t = np.arange(1.0, 41.0)
    F = np.stack([np.sin(t / 13.0), 0.1 * t, 0.5 * t ** 1.5], axis=1)
    good = write_force_csv(tmp_path / "good.csv", t, F, 0.9 * np.linalg.norm(F, axis=1))
    assert main(["compare-force", str(good), str(good)]) == 0
    lines = good.read_text().splitlines()
    cases = {"descending": [lines[0], *lines[:0:-1]],
             "nan": [lines[0], *lines[1:5], lines[5].replace(lines[5].split(",")[4], "nan"), *lines[6:]],
             "inf": [lines[0], *lines[1:3], lines[3].replace(lines[3].split(",")[2], "inf"), *lines[4:]]}
    messages = {"descending": "the times do not increase at row 3", "nan": "row 6 has a value that is not finite",
                "inf": "row 4 has a value that is not finite"}
    for case, rows in cases.items():
        bad = tmp_path / f"{case}.csv"
        bad.write_text("\n".join(rows) + "\n")
        assert main(["compare-force", str(good), str(bad)]) == 2
        assert messages[case] in capsys.readouterr().err, case
    zero = write_force_csv(tmp_path / "zero.csv", t, 0 * F, 0 * t)
    assert main(["compare-force", str(good), str(zero)]) == 2
    assert "zero throughout" in capsys.readouterr().err
    assert read_force_csv(good)["F_N"] == pytest.approx(np.linalg.norm(F, axis=1), rel=1e-12)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_a_fifo_or_a_binary_file_as_configuration_or_mesh_is_refused_not_read(tmp_path):
    """A FIFO as the configuration or as the [mesh] file hung build-muscle (and a binary TOML gave a raw
    codec message)."""
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    mesh_fifo = tmp_path / "mesh.vtu"
    os.mkfifo(mesh_fifo)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[mesh]\nfile = "{mesh_fifo}"\nproximal = "zmax"\ndistal = "zmin"\n')
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    for path, message in ((fifo, "is a FIFO"), (cfg, "is a FIFO"), (binary, "not a TOML text file")):
        run = subprocess.run([sys.executable, "-m", "myoforge", "build-muscle", str(path), "--out",
                              str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
        assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr, run.stderr
    run = subprocess.run([sys.executable, "-m", "myoforge", "compare-force", str(fifo), str(fifo)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "is a FIFO" in run.stderr


def test_the_simulation_tables_defaults_exist_once_and_the_docs_example_shows_them():
    """SimulationConfig.value reads every default from run.DEFAULTS; the module docstring's example
    configuration (what users copy) has the same values, so the two cannot drift apart."""
    from myoforge._toml import tomllib
    from myoforge.runtime.muscle import run as run_mod

    doc = run_mod.__doc__
    example = tomllib.loads(doc[doc.index("[activation]"):doc.index("Every value is checked")])
    shown = 0
    for table, defaults in run_mod.DEFAULTS.items():
        for key, value in defaults.items():
            assert key in run_mod._KEYS[table], (table, key)
            if key in example.get(table, {}):
                assert example[table][key] == value, (table, key)
                shown += 1
    assert shown >= 15
    cfg = run_mod.SimulationConfig.from_dict({})
    assert all(cfg.value(t, k) == v for t, d in run_mod.DEFAULTS.items() for k, v in d.items())
    given = run_mod.SimulationConfig.from_dict({"protocol": {"duration_ms": 40.0, "t_phys_ms": 20.0}})
    assert given.value("protocol", "duration_ms") == 40 and given.value("protocol", "drive") == "step_ramp"
