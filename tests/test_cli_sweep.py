"""Every command with each bad value of each option: exit status 2, one line on stderr naming the option,
no traceback (hardening issue, items 5 and 7); saved results are never destroyed (item 4); a dead MURF
worker does not hang the run; bad mechanics inputs are refused."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from myoforge.cli import main

HERE = Path(__file__).parent
SMALL = str(HERE / "models" / "hh_small.cellml")

CELL = ["simulate-cell", "shorten_fast", "--duration", "5"]
FIBRE = ["simulate-fibre", "--duration", "1", "--length", "2"]
FIT = ["fit", "shorten_fast", "--target", "t.csv", "--parameter", "wal_environment/g_K_bar"]
BAD = [
    (CELL, "--atol", "inf"), (CELL, "--atol", "-1"), (CELL, "--atol", "x"), (CELL, "--rtol", "nan"),
    (CELL, "--rtol", "0"), (CELL, "--dt-out", "-1"), (CELL, "--dt-out", "0"), (CELL, "--dt-out", "1e-12"),
    (CELL, "--max-step", "-1"), (CELL, "--max-step", "nan"), (CELL, "--duration", "inf"),
    (CELL, "--duration", "-5"), (CELL, "--duration", "1e999"), (CELL, "--protocol", "pulses:150,0.0000001,0.0000002"),
    (CELL, "--protocol", "pulses:nan,1,2"), (CELL, "--protocol", "times:1,1,"), (CELL, "--protocol", "nonsense"),
    (CELL, "--save", "."), (CELL, "--save", "out.txt"), (CELL, "--plot", "out.txt"),
    (FIBRE, "--dx", "0"), (FIBRE, "--dx", "-0.1"), (FIBRE, "--length", "1e9"), (FIBRE, "--length", "nan"),
    (FIBRE, "--duration", "inf"), (FIBRE, "--dt", "0"), (FIBRE, "--firing-times", "nan"),
    (FIBRE, "--firing-times", "-1"), (FIBRE, "--firing-times", ","), (FIBRE, "--dt-record", "-1"),
    (FIBRE, "--stimulus", "x"), (FIBRE, "--save", "out.csv"),
    (["check", "."], "--duration", "-1"), (["check", "."], "--timeout", "0"), (["check", "."], "--jobs", "0"),
    (["check", "."], "--jobs", "1.5"),
    (CELL, "--sensitivity", "wal_environment/g_IR_bar"), (FIT, "--bound", "x"),
    (FIT, "--bound", "wal_environment/g_K_bar=5:1"), (FIT, "--max-iterations", "0"), (FIT, "--rtol", "nan"),
    (FIT, "--atol", "-1"),
]


@pytest.mark.parametrize("cmd,option,value", BAD, ids=[f"{c[0]} {o} {v}" for c, o, v in BAD])
def test_bad_option_values_give_one_line_naming_the_option(cmd, option, value, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main([*cmd, option, value])
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("myoforge: error:")
    words = {"--protocol": ("protocol", "pulse"), "--save": ("--save",), "--plot": ("--plot",)}.get(
        option, (option, option.lstrip("-").replace("-", "_")))
    assert any(w in lines[0] for w in words), lines[0]


def test_save_names_the_file_it_wrote(capsys, tmp_path):
    out = tmp_path / "run.npz"
    assert main([*CELL, "--save", str(out)]) == 0
    assert f"saved {out}" in capsys.readouterr().out
    from myoforge.runtime import load_result

    r = load_result(out)
    assert r.model and len(r["wal_environment/vS"]) == len(r.t) and r.units("wal_environment/vS") == "millivolt"


def test_an_interrupted_save_keeps_the_previous_file(tmp_path):
    """Ctrl-C in the middle of writing: the old file is intact and no partial file is left."""
    from myoforge.runtime.io import atomic_write

    target = tmp_path / "good.csv"
    target.write_text("the previous, good result\n")

    def write(f):
        f.write("half a line")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, write, text=True)
    assert target.read_text() == "the previous, good result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.csv"]


def test_a_killed_save_keeps_the_previous_file(tmp_path):
    """kill -9 while a slow writer is half way: the previous file survives whole."""
    target = tmp_path / "good.npz"
    np.savez(target, x=np.arange(3))
    code = (f"import time\nfrom myoforge.runtime.io import atomic_write\n"
            f"def w(f):\n    f.write(b'x' * 1000); f.flush(); print('writing', flush=True); time.sleep(60)\n"
            f"atomic_write({str(target)!r}, w)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    with np.load(target) as z:
        assert list(z["x"]) == [0, 1, 2]


def test_a_dead_murf_worker_is_reported_not_waited_for():
    from murf_helpers import DyingMURF, QuickMURF

    from myoforge.runtime.errors import IntegrationError
    from myoforge.runtime.fibre import run_murfs

    assert run_murfs([QuickMURF(value=1), QuickMURF(value=2)], processes=2, progress=False) == [1, 2]
    t0 = time.perf_counter()
    with pytest.raises(IntegrationError, match="worker process died") as info:
        run_murfs([QuickMURF(value=1), DyingMURF(model="the dying one")], processes=2, progress=False)
    assert time.perf_counter() - t0 < 60
    assert "1" in str(info.value).split("while MURFs")[1]


def test_bad_mechanics_inputs_are_refused():
    from myoforge.runtime.mechanics import Mechanics, MuscleMaterial, box_mesh

    mech = Mechanics(box_mesh(shape=(1, 1, 1)), MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0))
    left = mech.nodes_where(lambda X: X[:, 0] < 1e-12)
    with pytest.raises(ValueError, match="load_steps"):
        mech.solve([(left, 0, 0.0)], load_steps=0)
    with pytest.raises(ValueError, match="component must be 0, 1 or 2"):
        mech.solve([(left, 5, 0.0)])
    with pytest.raises(ValueError, match="finite"):
        mech.solve([(left, 0, float("nan"))])
    mech.set_activation(np.full_like(mech.A1, np.nan), mech.A2)
    with pytest.raises(ValueError, match="non-finite"):
        mech.solve([(left, 0, 0.0)])


def test_a_failed_series_step_returns_the_steps_before_it(monkeypatch):
    from myoforge.runtime.errors import IntegrationError
    from myoforge.runtime.mechanics import Mechanics, MuscleMaterial, SeriesError, box_mesh

    mech = Mechanics(box_mesh(shape=(1, 1, 1)), MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0))
    left = mech.nodes_where(lambda X: X[:, 0] < 1e-12)
    right = mech.nodes_where(lambda X: X[:, 0] > 1 - 1e-12)
    fixed = [(left, c, 0.0) for c in range(3)] + [(right, c, 0.0) for c in range(3)]
    acts = [(mech.A1 * 0, mech.A2 * 0 + s) for s in (0.1, 0.2, 0.3)]
    real = Mechanics.solve
    calls = []

    def flaky(self, *a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise IntegrationError("Newton did not converge (injected)")
        return real(self, *a, **k)

    monkeypatch.setattr(Mechanics, "solve", flaky)
    with pytest.raises(SeriesError) as info:
        mech.quasi_static_series(acts, fixed, right)
    assert info.value.step == 2 and info.value.forces.shape == (2, 3) and info.value.solution is not None
    # a non-finite activation (a ValueError) at step 2 used to lose the two solved steps too
    monkeypatch.setattr(Mechanics, "solve", real)
    acts[2] = (mech.A1 * 0, mech.A2 * np.nan)
    with pytest.raises(SeriesError, match="step 2 of 3") as info:
        mech.quasi_static_series(acts, fixed, right)
    assert info.value.forces.shape == (2, 3)


def test_a_singular_tangent_is_named_not_superlus_message(monkeypatch):
    """SuperLU's 'Factor is exactly singular' (a RuntimeError out of the solve) is reported as a singular
    tangent, an IntegrationError that says what to check."""
    import myoforge.runtime.mechanics as mechanics
    from myoforge.runtime.errors import IntegrationError
    from myoforge.runtime.mechanics import Mechanics, MuscleMaterial, box_mesh

    def singular(*args, **kwargs):
        raise RuntimeError("Factor is exactly singular")

    mech = Mechanics(box_mesh(shape=(1, 1, 1)), MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0))
    right = mech.nodes_where(lambda X: X[:, 0] > 1 - 1e-12)
    monkeypatch.setattr(mechanics, "splu", singular)
    with pytest.raises(IntegrationError, match="tangent of load step 1 is singular.*rigid motion"):
        mech.solve([(right, c, 0.1 * (c == 0)) for c in range(3)])


def test_a_nan_in_a_parameter_file_is_refused_naming_the_entry(tmp_path):
    from myoforge.codegen import CellMLError
    from myoforge.codegen.pipeline import load_parameter_file

    f = tmp_path / "values.toml"
    f.write_text('"membrane/g" = nan\n')
    with pytest.raises(CellMLError, match="'membrane/g' must be a finite number"):
        load_parameter_file(f)


def test_lsoda_reports_the_time_it_failed_at_not_zero(tmp_path):
    """dx/dt = x^2 from x(0) = 1 blows up at t = 1: LSODA's failure names a time near 1."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import IntegrationError, Kernel, simulate

    f = tmp_path / "blowup.cellml"
    f.write_text('''<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="blowup">
  <component name="main">
    <variable name="t" units="dimensionless"/>
    <variable name="x" units="dimensionless" initial_value="1"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply><apply><times/><ci>x</ci><ci>x</ci></apply></apply>
    </math>
  </component>
</model>''')
    k = Kernel(compile_model(f))
    with pytest.raises(IntegrationError) as info:
        simulate(k, 2.0, dt_out=2.0, backend="lsoda")
    assert 0.9 < info.value.t <= 1.0 + 1e-6, info.value.t


def test_info_takes_a_bundled_name_and_names_the_outputs(capsys):
    assert main(["info", "shorten_fast"]) == 0
    out = capsys.readouterr().out
    assert "shorten_fast.cellml" in out and "possible outputs): " in out and "wal_environment/I_ionic_s" in out


def test_generate_takes_a_bundled_name_with_its_build_options(tmp_path, capsys):
    """``generate shorten_fast`` said "CellML file not found"; it prints what the package build prints."""
    assert main(["generate", "shorten_fast", "-o", str(tmp_path)]) == 0
    header = (tmp_path / "shorten_fast_kernel.h").read_text()
    assert "MF_SHORTEN_FAST_N_STATES 56" in header and "MF_SHORTEN_FAST_N_INPUTS 1" in header  # I_HH, models.toml
    assert "wal_environment/I_HH" in (tmp_path / "shorten_fast_kernel.c").read_text()  # the metadata


def test_roles_for_a_bundled_model_are_refused_not_ignored(capsys):
    rc = main([*CELL, "--output", "wal_environment/I_T"])
    err = capsys.readouterr().err
    assert rc == 2 and "bundled shorten_fast was built with" in err and "shorten_fast.cellml" in err


def test_auto_backend_falls_back_to_lsoda_and_says_so(monkeypatch):
    from myoforge.runtime import IntegrationError, Kernel, simulate
    from myoforge.runtime import cell

    if not cell.cvode_available():
        pytest.skip("CVODE backend not built")

    def failing(*a, **k):
        raise IntegrationError("shorten_fast: CVODE failed: CV_CONV_FAILURE (injected)", 1.0)

    monkeypatch.setattr(cell, "_integrate_cvode", failing)
    with pytest.warns(UserWarning, match="integrated with LSODA instead"):
        r = simulate(Kernel("shorten_fast"), 2.0)
    assert r.stats["backend"] == "lsoda" and "CV_CONV_FAILURE" in r.stats["fallback"]
    with pytest.raises(IntegrationError):
        simulate(Kernel("shorten_fast"), 2.0, backend="cvode")  # asked for by name: no fallback


@pytest.mark.parametrize("backend", ["lsoda", "cvode"])
def test_a_nan_is_traced_to_the_state_rate_and_intermediate_that_made_it(tmp_path, backend):
    """y' = -1 from y = 1, z' = s with s = sqrt(y): s becomes NaN after t = 1.  The failure names the time,
    the rate d(main/z)/dt and the intermediate main/s (both backends said 'none non-finite' before, and
    CVODE 'tout too far back')."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import IntegrationError, Kernel, simulate
    from myoforge.runtime.cell import cvode_available

    if backend == "cvode" and not cvode_available():
        pytest.skip("CVODE backend not built")
    f = tmp_path / "sqrt.cellml"
    f.write_text('''<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="sqrtneg">
  <component name="main">
    <variable name="t" units="dimensionless"/>
    <variable name="y" units="dimensionless" initial_value="1"/>
    <variable name="z" units="dimensionless" initial_value="0"/>
    <variable name="s" units="dimensionless"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/2.0#">
      <apply><eq/><ci>s</ci><apply><root/><ci>y</ci></apply></apply>
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>y</ci></apply><cn cellml:units="dimensionless">-1</cn></apply>
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>z</ci></apply><ci>s</ci></apply>
    </math>
  </component>
</model>''')
    k = Kernel(compile_model(f, outputs=["main/s"]))
    with pytest.raises(IntegrationError) as info:
        simulate(k, 2.0, dt_out=0.5, backend=backend)
    msg = str(info.value)
    assert "d(main/z)/dt" in msg and "intermediate main/s = nan" in msg, msg
    assert 0.99 < info.value.t < 1.6, info.value.t


def test_ctrl_c_ends_a_command_with_one_line_and_status_130(tmp_path):
    """SIGINT in the middle of a run: no traceback, one line, exit 130 (the shell's status for SIGINT)."""
    import time

    proc = subprocess.Popen([sys.executable, "-m", "myoforge", "simulate-cell", "shorten_fast", "--duration",
                             "1000000", "--protocol", "pulses:150,0.5,10,0,100000", "--backend", "lsoda"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            # as at a terminal: a runner started in the background (nohup, CI) may ignore SIGINT,
                            # and a child inherits that, so Python would install no KeyboardInterrupt handler
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(4.0)  # the import and the start of the integration
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip() == "myoforge: interrupted" and "Traceback" not in err


HH = Path(__file__).parent / "models" / "hh_axon.cellml"


def test_set_changes_a_constant_at_run_time_on_cell_and_fibre(capsys, tmp_path):
    """--set C/V=VALUE: the CellML file is compiled with the constant as a run-time parameter (so a second
    value needs no rebuild) and the run takes the value; a bundled model takes its declared parameters."""
    from myoforge.cli import main
    from myoforge.runtime import load_result

    peaks = {}
    for g in (120.0, 60.0):
        out = tmp_path / f"hh_{g:g}.npz"
        assert main(["simulate-cell", str(HH), "--duration", "30", "--set", f"membrane/g_Na={g}",
                     "--save", str(out)]) == 0
        peaks[g] = float(np.max(load_result(out)["membrane/V"]))
    capsys.readouterr()
    assert peaks[120.0] > 30.0 and peaks[60.0] < peaks[120.0] - 5.0, peaks
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--set", "wal_environment/g_Na_bar=0"]) == 0
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--set", "razumova/k_0=1"]) == 2
    assert "--set razumova/k_0: shorten_fast takes at run time only its declared parameters" in capsys.readouterr().err
    # the fibre: a squid axon's tissue (--am, --sigma-i, --sigma-e) and a halved g_Na, which conducts more slowly
    cv = {}
    squid = ["--am", "125", "--sigma-i", "3.33", "--sigma-e", "20"]
    for case, extra in (("squid", squid), ("squid, g_Na 60", [*squid, "--set", "membrane/g_Na=60"]),
                        ("thesis' tissue", [])):
        assert main(["simulate-fibre", "--model", str(HH), "--length", "20", "--dx", "0.1", "--duration", "8",
                     "--role", "voltage=membrane/V", "--role", "stimulus=stimulus/i_stim", "--role",
                     "capacitance=membrane/Cm", "--firing-times", "0", "--stimulus-current", "20000", *extra]) == 0
        out = capsys.readouterr().out
        # the model has its own 20 ms stimulus: the fibre says that --firing-times drives it instead (item 9)
        assert "note: the stimulus stimulus/i_stim follows --firing-times (0 ms)" in out
        line = [ln for ln in out.splitlines() if ln.startswith("conduction velocity")][0]
        cv[case] = float(line.split(" = ")[1].split()[0])
    assert 0.5 * cv["squid"] < cv["squid, g_Na 60"] < 0.9 * cv["squid"], cv
    assert abs(cv["thesis' tissue"] / cv["squid"] - 1.0) > 0.1, cv


def test_errors_name_the_fix_in_the_interface_in_use(capsys, tmp_path):
    """A parameter the kernel was not compiled with names compile_model's parameters= and the command line's
    --parameter; a stimulus per capacitance names --capacitance as well as the Python call."""
    from conftest import compiled

    from myoforge.runtime import Kernel, simulate

    k = Kernel(compiled(HH))
    with pytest.raises(KeyError, match=r"compile_model\(\.\.\., parameters=\['membrane/g_Na'\]\).*--parameter "
                                       r"membrane/g_Na"):
        simulate(k, 1.0, parameters={"membrane/g_Na": 60.0})
    small = Path(__file__).parent / "models" / "hh_small.cellml"  # its stimulus is in mV/ms (A/F)
    from myoforge.cli import main

    assert main(["simulate-fibre", "--model", str(small), "--length", "2", "--dx", "0.1", "--duration", "1",
                 "--role", "voltage=membrane/V", "--role", "stimulus=membrane/i_stim"]) == 2
    err = capsys.readouterr().err
    assert "with --capacitance 1.0 on the command line" in err and "capacitance_value=1.0) in Python" in err
    assert main(["simulate-fibre", "--model", str(small), "--length", "2", "--dx", "0.1", "--duration", "1",
                 "--role", "voltage=membrane/V", "--role", "stimulus=membrane/i_stim", "--capacitance", "1.0",
                 "--stimulus-current", "50"]) == 0


def test_a_tiny_fibre_step_is_refused_with_its_estimate_before_the_run(capsys):
    """8e9 steps used to start (a day of CPU): refused with the estimate, as the output-size checks do."""
    from myoforge.cli import main

    assert main(["simulate-fibre", "--dt", "1e-9", "--duration", "8", "--length", "4", "--dx", "0.125"]) == 2
    from myoforge.runtime.fibre import MAX_FIBRE_STEPS, check_step_count

    assert MAX_FIBRE_STEPS == 10**8
    check_step_count(8.0, 8.0 / (0.99 * MAX_FIBRE_STEPS), 33)  # just under the bound: allowed
    with pytest.raises(ValueError, match=r"1\.01e\+08 splitting steps of 33 nodes \(about 0\.37 CPU hours\)"):
        check_step_count(8.0, 8.0 / (1.01 * MAX_FIBRE_STEPS), 33)  # just over it; 1.01e8 x 33 x 0.4 us
    assert "8e+09 splitting steps of 33 nodes (about" in capsys.readouterr().err


def test_a_parameter_file_that_replaces_a_models_value_says_so_on_every_load(tmp_path):
    """[values] fill values a model leaves out; one that replaces the file's own g_Na (120 -> 60) used to do
    it silently.  Now a warning names the variable, the two values and the file, on the build and on every
    cache hit after it."""
    from myoforge.codegen import build, compile_model

    pf = tmp_path / "values.toml"
    pf.write_text('[values]\n"membrane/g_Na" = 60.0\n')
    for _ in range(2):
        with pytest.warns(UserWarning, match=r"variable 'g_Na': set \(parameter-file\): initial value 120 replaced "
                                             r"by 60.0 from .*values.toml.*--set"):
            compile_model(HH, parameter_file=pf)
        build._loaded.clear()  # the second load as a new process makes it: from the cache
    plain = tmp_path / "plain.toml"
    plain.write_text('[values]\n')
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compile_model(HH, parameter_file=plain)


def test_a_missing_fibre_role_is_refused_before_the_c_compile(tmp_path, capsys, monkeypatch):
    """A fibre on a CellML file without the voltage and stimulus roles used to compile for 9 s (58 states)
    and only then fail: the roles are checked as soon as the model is lifted, and nothing is compiled."""
    from conftest import shorten_with_two_more_states

    from myoforge.cli import main
    from myoforge.codegen import build

    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("MYOFORGE_NO_CRASH_GUARD", "1")  # one generation, in this process
    build._loaded.clear()

    def compiled(*args, **kwargs):
        raise AssertionError("the C compile ran")

    monkeypatch.setattr(build, "compile_extension", compiled)
    model = shorten_with_two_more_states(tmp_path)
    assert main(["simulate-fibre", "--model", str(model), "--duration", "1", "--length", "2", "--dx", "0.125"]) == 2
    err = capsys.readouterr().err
    assert "declares no 'voltage' role" in err and "wal_environment/vS [millivolt]" in err
    assert not list((tmp_path / "cache").glob("*/*.so"))


def test_save_into_a_folder_that_cannot_be_written_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    """--save into an unwritable folder ran the whole simulation and then named the hidden .part file."""
    import errno
    import tempfile

    from myoforge.cli import main
    from myoforge.runtime import cell

    real = tempfile.mkstemp

    def read_only(*args, dir=None, **kwargs):
        if dir is not None and str(dir).startswith(str(tmp_path)):
            raise OSError(errno.EROFS, "Read-only file system")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    ran = []
    monkeypatch.setattr(cell, "_integrate_lsoda", lambda *a, **k: ran.append(1))
    monkeypatch.setattr(cell, "_integrate_cvode", lambda *a, **k: ran.append(1))
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--save", str(tmp_path / "out.npz")]) == 2
    err = capsys.readouterr().err
    assert f"--save {tmp_path / 'out.npz'}: the folder {tmp_path} cannot be written (Read-only file system)" in err
    assert not ran
    from myoforge.runtime.io import atomic_write

    with pytest.raises(OSError, match=r"cannot write .*out.csv \(Read-only file system\)"):
        atomic_write(tmp_path / "out.csv", lambda f: f.write(b"x"))


def test_own_stimulus_takes_the_models_pulse_times_in_a_fibre(tmp_path, capsys):
    """HH's own stimulus (0.5 ms every 20 ms from 10 ms) gave one AP in a fibre, silently replaced by
    --firing-times 0: --own-stimulus drives the fibre with the model's pulse times and width."""
    from myoforge.cli import main
    from myoforge.runtime.protocols import PulseTrain, pulse_times

    starts, width = pulse_times(PulseTrain(40.0, 0.5, 20.0, 10.0, count=3), 0.0, 60.0)
    assert list(starts) == [10.0, 30.0, 50.0] and width == 0.5
    base = ["simulate-fibre", "--model", str(HH), "--role", "voltage=membrane/V", "--role",
            "stimulus=stimulus/i_stim", "--role", "capacitance=membrane/Cm", "--duration", "60", "--length", "4",
            "--dx", "0.1"]
    aps = {}
    for case, extra in (("firing-times 0", []), ("own", ["--own-stimulus"])):
        out = tmp_path / f"{case}.npz"
        assert main([*base, *extra, "--save", str(out)]) == 0
        with np.load(out) as z:
            v = z["V"][:, -1]  # the far end
            aps[case] = int(((v[1:] > 0) & (v[:-1] <= 0)).sum())
            if case == "own":
                assert list(z["stimulus_times"]) == [10.0, 30.0, 50.0]
    assert aps == {"firing-times 0": 1, "own": 3}
    assert "the model's own stimulus: 3 pulse(s) of 0.5 ms from t = 10 ms" in capsys.readouterr().out


def test_the_package_top_level_gives_the_everyday_names_without_heavy_imports():
    """`import myoforge` exported only __version__: now the everyday names (loaded on first use), with neither
    sympy, libcellml nor SciPy imported by the package itself; `myoforge --version`; one TOML fallback."""
    code = ("import sys, myoforge; heavy = [m for m in ('sympy', 'libcellml', 'scipy') if m in sys.modules]; "
            "r = myoforge.simulate(myoforge.Kernel('shorten_fast'), 5.0); "
            "print(heavy, r['wal_environment/vS'].max() > 20, callable(myoforge.simulate_fibre), "
            "issubclass(myoforge.IntegrationError, Exception), callable(myoforge.compile_model))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["[]", "True", "True", "True", "True"]
    version = subprocess.run([sys.executable, "-m", "myoforge", "--version"], capture_output=True, text=True)
    import myoforge

    assert version.returncode == 0 and version.stdout.strip() == f"myoforge {myoforge.__version__}"
    with pytest.raises(AttributeError, match="no attribute 'simulate_cell'"):
        myoforge.simulate_cell  # noqa: B018
    root = Path(__file__).resolve().parent.parent
    fallbacks = [str(p.relative_to(root)) for d in ("codegen", "runtime", "src") for p in (root / d).rglob("*.py")
                 if "import tomli as tomllib" in p.read_text()]
    assert fallbacks == ["src/myoforge/_toml.py"], fallbacks
