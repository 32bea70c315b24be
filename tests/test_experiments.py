"""Studies of the whole muscle (runtime/muscle/study.py, docs/experiments.py): the experiment files, the
MURF sharing and cache, and reduced variants of two chapter-5 experiments that assert the direction of
the thesis' effect, not a stored number."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from myoforge.runtime.muscle.config import ConfigError, _toml
from myoforge.runtime.muscle.study import (dump_toml, fluctuation, inflection_times, load_study, onset_time,
                                           read_record, run_study)

HERE = Path(__file__).parent
ROOT = HERE.parent

# A small muscle: 4000 um fibres (124 of them), 4 mm MURFs at 0.125 mm.
BASE = """[fibres]
diameter_um = 4000.0
[motor_units]
count = 3
seed = 1
[activation]
seed = 3
[protocol]
duration_ms = 100.0
t_phys_ms = 50.0
drive = "ramp"
E_start = 0.6
E_end = 1.0
vtu_every_ms = 0.0
[murf]
length_mm = 4.0
dx_mm = 0.125
"""


def _study(tmp_path, body: str, base: str = BASE) -> Path:
    (tmp_path / "base.toml").write_text(base)
    p = tmp_path / "study.toml"
    p.write_text('[experiment]\nsection = "x"\ntitle = "t"\nbase = "base.toml"\n' + body)
    return p


def test_every_bundled_experiment_file_loads_and_its_runs_are_valid_configurations():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import experiments
    finally:
        sys.path.pop(0)
    studies = experiments.studies()
    assert {s.section for s in studies} == {"5.2.1", "5.2.2", "5.2.3", "5.3.1", "5.3.2", "5.3.3", "5.3.4", "5.3.5",
                                            "5.4"}
    table = next(s for s in studies if s.section == "5.4")
    cfg = table.configuration(next(r for r in table.runs if r.label == "Inv. Norm."), 1)
    assert cfg["activation"]["mode"] == "fes" and cfg["protocol"]["table"][1] == [100.0, 0.5, 50.0]
    assert "E_start" not in cfg["protocol"] and cfg["motor_units"]["count"] == 50


def test_a_run_sets_and_unsets_keys_and_takes_the_seed(tmp_path):
    s = load_study(_study(tmp_path, 'seeds = [4, 5]\n[[runs]]\nlabel = "a b"\nset = { "motor_units.count" = 6 }\n'
                                    'unset = ["protocol.E_end"]\n'))
    cfg = s.configuration(s.runs[0], 5)
    assert cfg["motor_units"] == {"count": 6, "seed": 5} and "E_end" not in cfg["protocol"]
    assert s.runs[0].slug == "a_b"
    assert _toml().loads(dump_toml(cfg)) == cfg  # the run's file reads back as the same configuration


@pytest.mark.parametrize("body, words", [
    ('[[runs]]\nlabel = "a"\nset = { "motor_units.count" = -2 }\n', ["[[runs]] 'a'", "count"]),
    ('[[runs]]\nlabel = "a"\nunset = ["protocol.nothing"]\n', ["'a'", "protocol.nothing"]),
    ('[[runs]]\nlabel = "a"\nsett = {}\n', ["'a'", "sett"]),
    ('seeds = [1.5]\n[[runs]]\nlabel = "a"\n', ["seeds"]),
])
def test_a_bad_experiment_file_is_refused_before_anything_runs(tmp_path, body, words):
    with pytest.raises(ConfigError) as exc:
        load_study(_study(tmp_path, body))
    msg = str(exc.value)
    assert "study.toml" in msg and all(w in msg for w in words), msg


def test_shared_and_cached_murfs_give_the_same_force_bit_for_bit(tmp_path):
    """Units with one firing history share a MURF; a second run reads every MURF interval from the cache;
    the force is the same, bit for bit, as a run that computes every MURF of every unit."""
    from myoforge.runtime.muscle.run import simulate_muscle

    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE.replace("duration_ms = 100.0", "duration_ms = 30.0").replace("t_phys_ms = 50.0",
                                                                                      "t_phys_ms = 10.0"))
    plain, _ = simulate_muscle(cfg, tmp_path / "plain")
    cold, _ = simulate_muscle(cfg, tmp_path / "cold", murf_cache=tmp_path / "cache")
    warm, _ = simulate_muscle(cfg, tmp_path / "warm", murf_cache=tmp_path / "cache")
    assert np.array_equal(plain.force, cold.force) and np.array_equal(plain.force, warm.force)
    c, w = cold.timings["murf_intervals"], warm.timings["murf_intervals"]
    assert c["run"] + c["shared"] == 3 * 3 and c["from_cache"] == 0
    assert w == {"run": 0, "shared": c["shared"], "from_cache": c["run"]}
    # a damaged entry is run again, not read
    entry = next((tmp_path / "cache").rglob("*.npz"))
    entry.write_bytes(b"not an npz")
    again, _ = simulate_muscle(cfg, tmp_path / "again", murf_cache=tmp_path / "cache")
    assert np.array_equal(plain.force, again.force) and again.timings["murf_intervals"]["run"] == 1


def test_reduced_5_2_3_more_units_give_a_smoother_and_larger_force(tmp_path):
    """Thesis 5.2.3 (10 / 30 / 50 units), reduced to 3 and 6 units over 100 ms on two muscles (seeds): with
    the same fibres in more, smaller units, the ripple of the force falls and the final force rises."""
    s = load_study(_study(tmp_path, 'seeds = [1, 2]\n[[runs]]\nlabel = "3 units"\nset = { "motor_units.count" = 3 }\n'
                                    '[[runs]]\nlabel = "6 units"\nset = { "motor_units.count" = 6 }\n'))
    rec = run_study(s, tmp_path / "out", log=lambda *a: None)
    for seed in (1, 2):
        few, many = rec["3 units"][seed], rec["6 units"][seed]
        assert few.info["fibres"] == many.info["fibres"]
        assert fluctuation(many.t, many.force, 20.0) < fluctuation(few.t, few.force, 20.0)
        assert many.force[-1] > few.force[-1]
    # the second muscle reused the first one's MURFs (same units, same trains)
    assert rec["6 units"][2].info["timings_s"]["murf_intervals"]["run"] == 0
    # finished runs are read, not run again
    again = run_study(s, tmp_path / "out", log=lambda *a: pytest.fail("ran again: " + " ".join(map(str, a))))
    assert np.array_equal(again["3 units"][1].force, rec["3 units"][1].force)


def test_reduced_5_3_5_fes_starts_later_than_physiological_recruitment(tmp_path):
    """Thesis 5.3.5: under FES (eq. 4.23) the largest units come first, once E(t) passes 1 - RTE_n, so the
    force starts later than under physiological recruitment, which takes the smallest unit at once."""
    base = BASE.replace("E_start = 0.6", "E_start = 0.0")
    s = load_study(_study(tmp_path, '[[runs]]\nlabel = "physiological"\n'
                                    '[[runs]]\nlabel = "FES 40 Hz"\nset = { "activation.mode" = "fes", '
                                    '"protocol.frequency_hz" = 40.0 }\n', base=base))
    rec = run_study(s, tmp_path / "out", log=lambda *a: None)
    phys, fes = rec["physiological"][1], rec["FES 40 Hz"][1]
    from myoforge.runtime.muscle.activation import Recruitment

    threshold = 1.0 - Recruitment(3).thresholds[-1]          # E at which FES recruits the largest unit
    assert 0.2 < threshold < 0.5
    assert onset_time(fes.t, fes.force) > threshold * 100.0   # the ramp reaches it at threshold * 100 ms
    assert onset_time(phys.t, phys.force) < onset_time(fes.t, fes.force)


def test_trace_measures_on_closed_forms():
    t = np.linspace(0.0, 500.0, 501)
    sig = 1.0 / (1.0 + np.exp(-(t - 250.0) / 40.0))
    assert inflection_times(t, sig) == pytest.approx([250.0], abs=5.0)
    assert inflection_times(t, t ** 2) == []
    assert inflection_times(t, (t - 250.0) ** 3 + 1e5 * t) == []   # rising, but concave to convex
    assert fluctuation(t, 1.0 + 0.0 * t) == pytest.approx(0.0, abs=1e-12)
    # a sine of amplitude a about 1, period 10 ms, under a 50 ms window: RMS a / sqrt(2)
    assert fluctuation(t, 1.0 + 0.1 * np.sin(2 * np.pi * t / 10.0)) == pytest.approx(0.1 / np.sqrt(2), rel=0.05)
    step = np.where(t < 100.0, 1.0, 2.0)
    assert onset_time(t, step) == 100.0


def test_the_report_says_what_has_not_run(tmp_path):
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import experiments
        from experiments_report import write_report
    finally:
        sys.path.pop(0)
    report = tmp_path / "experiments.md"
    write_report(experiments.studies(), tmp_path / "none", report, tmp_path)
    text = report.read_text()
    assert text.count("**Ours.** Not run yet.") == 9 and "## 5.3.4 Constant excitatory drive" in text


def test_fes_design_recovers_the_protocol_that_made_its_target(tmp_path):
    """A twin experiment: the target is the force of a known FES table; with that table's rows among the
    candidates, the greedy design chooses them, interval by interval, and matches the target exactly."""
    from myoforge.runtime.muscle.run import simulate_muscle
    from myoforge.runtime.muscle.study import design_fes, read_record

    base = _toml().loads(BASE)
    base["motor_units"]["count"] = 4
    base["protocol"].update(duration_ms=40.0, t_phys_ms=20.0, drive="table", table=[[0.0, 1.0, 50.0],
                                                                                 [20.0, 0.6, 50.0]])
    for key in ("E_start", "E_end"):
        base["protocol"].pop(key)
    base["activation"]["mode"] = "fes"
    (tmp_path / "target.toml").write_text(dump_toml(base))
    simulate_muscle(tmp_path / "target.toml", tmp_path / "target", murf_cache=tmp_path / "cache")
    target = read_record(tmp_path / "target")
    res = design_fes(base, target.t, target.force, tmp_path / "design", E_choices=(0.0, 0.6, 1.0),
                     hz_choices=(50.0,), interval_ms=20.0, murf_cache=tmp_path / "cache", log=lambda *a: None)
    assert res["table"] == [[0.0, 1.0, 50.0], [20.0, 0.6, 50.0]]
    assert res["rms"] == 0.0 and np.array_equal(res["force"], target.force)


def test_a_branch_must_share_the_history_before_its_checkpoint(tmp_path):
    from myoforge.runtime.muscle.run import simulate_muscle

    base = _toml().loads(BASE)
    base["protocol"].update(duration_ms=20.0, t_phys_ms=10.0, drive="table", table=[[0.0, 1.0, 50.0]])
    for key in ("E_start", "E_end"):
        base["protocol"].pop(key)
    base["activation"]["mode"] = "fes"
    (tmp_path / "a.toml").write_text(dump_toml(base))
    simulate_muscle(tmp_path / "a.toml", tmp_path / "a")
    base["protocol"].update(duration_ms=30.0, table=[[0.0, 0.5, 50.0], [20.0, 1.0, 50.0]])
    (tmp_path / "b.toml").write_text(dump_toml(base))
    with pytest.raises(ValueError, match="differs before its checkpoint"):
        simulate_muscle(tmp_path / "b.toml", tmp_path / "b", branch_from=tmp_path / "a")


def test_a_shared_murf_is_the_murf_each_unit_would_run_alone():
    """The pool's sharing against an independent reference: each unit's MURF run in a pool of its own."""
    from myoforge.runtime.muscle.simulation import MurfPool, MurfSettings

    settings = MurfSettings(length=4.0, dx=0.125)
    slow = np.array([True, True, True, False])
    first = [[], [3.0], [], [3.0]]                      # units 0 and 2 alike; 1 has a pulse; 3 is fast
    second = [[12.0], [3.0], [], [3.0]]                 # now unit 0 fires and unit 2 does not
    pool = MurfPool(slow, settings)
    together = [pool.advance(0.0, 10.0, first), pool.advance(10.0, 20.0, second)]
    assert pool.counts == {"run": 3 + 4, "shared": 1, "from_cache": 0}
    for u in range(4):
        alone = MurfPool(slow[u:u + 1], settings)
        for (A1, A2), t0, spikes in zip(together, (0.0, 10.0), (first, second)):
            a1, a2 = alone.advance(t0, t0 + 10.0, [spikes[u]])
            assert np.array_equal(a1[0], A1[u]) and np.array_equal(a2[0], A2[u]), (u, t0)
    assert not np.array_equal(together[1][1][0], together[1][1][2])   # the pulse at 12 ms made a difference


def test_study_command_runs_an_experiment_file_and_reads_finished_runs_back(tmp_path, capsys):
    from myoforge.cli import main

    base = BASE.replace("duration_ms = 100.0", "duration_ms = 20.0").replace("t_phys_ms = 50.0", "t_phys_ms = 10.0")
    path = _study(tmp_path, '[[runs]]\nlabel = "3 units"\n[[runs]]\nlabel = "4 units"\n'
                            'set = { "motor_units.count" = 4 }\n', base)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--only", "4 units", "-q"]) == 0
    text = capsys.readouterr().out
    assert "4 units, seed 1: running" in text and "not run (--only): 3 units seed 1" in text
    assert main(["study", str(path), "--out", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "4 units, seed 1: running" not in text and "3 units, seed 1: running" in text   # finished: read back
    rows = {ln.split()[0] + " " + ln.split()[1]: ln.split() for ln in text.splitlines() if " units " in ln
            and ln.split()[2] == "1"}
    for label in ("3 units", "4 units"):
        rec = read_record(out / label.replace(" ", "_") / "seed1")
        assert float(rows[label][3]) == pytest.approx(rec.force.max(), rel=1e-3)
    assert main(["study", str(path), "--out", str(out), "--only", "5 units"]) == 2
    assert "--only '5 units'" in capsys.readouterr().err
