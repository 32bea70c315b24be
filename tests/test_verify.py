"""`myoforge reference` and `myoforge verify`: a model repository's own CI check."""

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from myoforge.cli import main
from myoforge.verify import Reference, VerifyError, make_reference, verify

HERE = Path(__file__).parent
ELOWITZ = next((HERE / "models" / "devset").glob("*elowitz-leibler*/data/*.cellml"))
EFFICIENCY = 'initial_value="20" name="efficiency"'  # parameters/efficiency of the repressilator

# x' = I(t) - k x, I = A on [1, 1.5) and 0 elsewhere, x(0) = 0: a pulse that a stiff integrator's first step
# from rest would jump over unless the integration is cut at the model's own switch times
PULSE = """<?xml version="1.0" encoding="UTF-8"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="pulse">
  <units name="ms"><unit units="second" prefix="milli"/></units>
  <units name="per_ms"><unit units="ms" exponent="-1"/></units>
  <component name="c">
    <variable name="t" units="ms"/>
    <variable name="x" units="dimensionless" initial_value="0"/>
    <variable name="k" units="per_ms" initial_value="0.5"/>
    <variable name="A" units="per_ms" initial_value="3"/>
    <variable name="I" units="per_ms"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/2.0#">
      <apply><eq/><ci>I</ci>
        <piecewise>
          <piece><ci>A</ci><apply><and/><apply><geq/><ci>t</ci><cn cellml:units="ms">1</cn></apply>
                                  <apply><lt/><ci>t</ci><cn cellml:units="ms">1.5</cn></apply></apply></piece>
          <otherwise><cn cellml:units="per_ms">0</cn></otherwise>
        </piecewise>
      </apply>
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>
        <apply><minus/><ci>I</ci><apply><times/><ci>k</ci><ci>x</ci></apply></apply></apply>
    </math>
  </component>
</model>
"""


def pulse_exact(t, A=3.0, k=0.5):
    t = np.asarray(t, float)
    on = A / k * (1 - np.exp(-k * (np.clip(t, 1.0, 1.5) - 1.0)))
    return np.where(t < 1.0, 0.0, np.where(t < 1.5, on, on * np.exp(-k * (t - 1.5))))


@pytest.fixture(scope="module")
def repressilator(tmp_path_factory):
    """The repressilator, a copy with one constant 1 % off, and the reference of the first (made once)."""
    d = tmp_path_factory.mktemp("verify")
    (d / "models").mkdir()
    model = d / "models" / "repressilator.cellml"
    shutil.copy(ELOWITZ, model)
    text = ELOWITZ.read_text()
    assert text.count(EFFICIENCY) == 1
    perturbed = d / "models" / "repressilator_changed.cellml"
    perturbed.write_text(text.replace(EFFICIENCY, 'initial_value="20.2" name="efficiency"'))
    ref = d / "ref.npz"
    assert main(["reference", str(model), "--duration", "100", "--points", "201", "--out", str(ref)]) == 0
    return d, model, perturbed, ref


def test_reference_cut_at_the_models_switches_matches_the_closed_form(tmp_path):
    model = tmp_path / "pulse.cellml"
    model.write_text(PULSE)
    ref = make_reference(model, 20.0, points=11)   # output every 2 ms: no output time falls inside the pulse
    assert ref.state_names == ["c/x"]
    assert np.allclose(ref.states[:, 0], pulse_exact(ref.t), rtol=1e-8, atol=1e-11)
    assert ref.settings["breakpoints"] == 2
    assert ref.states[1, 0] > 1.0                   # the pulse was seen: x(2) = 3/0.5 (1 - e^-0.25) e^-0.25


def test_reference_with_set_values_follows_the_changed_constant(tmp_path):
    model = tmp_path / "pulse.cellml"
    model.write_text(PULSE)
    ref = make_reference(model, 20.0, points=11, values={"c/A": 1.5, "c/x": 0.25})
    x0 = 0.25 * np.exp(-0.5 * ref.t)               # the initial value decays on top of the pulse's response
    assert np.allclose(ref.states[:, 0], pulse_exact(ref.t, A=1.5) + x0, rtol=1e-8, atol=1e-11)
    assert ref.settings["constants"] == {"c/A": 1.5} and ref.settings["initial"] == {"c/x": 0.25}
    assert verify(model, ref).passed             # myoforge runs the same settings
    with pytest.raises(VerifyError, match="c/nothing: not a constant or a state"):
        make_reference(model, 20.0, values={"c/nothing": 1.0})


def test_reference_is_reproduced_bit_for_bit(repressilator, tmp_path):
    d, model, _, ref = repressilator
    again = tmp_path / "again.npz"
    assert main(["reference", str(model), "--duration", "100", "--points", "201", "--out", str(again)]) == 0
    assert again.read_bytes() == ref.read_bytes()
    r = Reference.load(ref)
    assert r.settings["sha256"] and r.settings["rtol"] == 1e-10 and "libCellML" in r.how
    assert r.states.shape == (201, 6) and np.ptp(r.states, axis=0).min() > 1.0  # every state oscillates


@pytest.mark.parametrize("backend", ["cvode", "lsoda"])
def test_verify_passes_on_the_model_and_fails_on_a_one_percent_change(repressilator, backend, capsys):
    from myoforge.runtime.cell import cvode_available

    if backend == "cvode" and not cvode_available():
        pytest.skip("CVODE backend not built")
    d, model, perturbed, ref = repressilator
    assert main(["verify", str(model), "--reference", str(ref), "--backend", backend]) == 0
    assert "repressilator.cellml: ok" in capsys.readouterr().out
    c = verify(model, ref, backend=backend)
    assert c.passed and c.relative.max() < 1e-6
    assert main(["verify", str(perturbed), "--reference", str(ref), "--backend", backend,
                 "--plot", str(d / f"worst_{backend}.png")]) == 1
    out = capsys.readouterr().out
    bad = verify(perturbed, ref, backend=backend)
    worst = bad.worst(1)[0][0]
    assert not bad.passed and bad.relative.max() > 1e-3 and worst in out and "FAIL" in out and "FAILED" in out
    assert (d / f"worst_{backend}.png").stat().st_size > 10_000


def test_verify_a_folder_against_a_folder_of_references(repressilator, capsys):
    d, model, perturbed, ref = repressilator
    refs = d / "refs"
    refs.mkdir(exist_ok=True)
    shutil.copy(ref, refs / "repressilator.npz")
    shutil.copy(ref, refs / "repressilator_changed.npz")   # the reference of what the model used to be
    assert main(["verify", str(d / "models"), "--references", str(refs)]) == 1
    out = capsys.readouterr().out
    assert "repressilator.cellml: ok" in out and "repressilator_changed.cellml: FAILED" in out
    assert "1 of 2 models within tolerance" in out
    (refs / "repressilator_changed.npz").unlink()
    assert main(["verify", str(d / "models"), "--references", str(refs)]) == 1
    assert "repressilator_changed.npz: no such file" in capsys.readouterr().out


def test_verify_refuses_what_it_cannot_compare(repressilator, tmp_path, capsys):
    d, model, _, ref = repressilator
    assert main(["verify", str(model), "--reference", str(tmp_path / "none.npz")]) == 2
    assert "none.npz: no such file" in capsys.readouterr().err
    pulse = tmp_path / "pulse.cellml"
    pulse.write_text(PULSE)
    assert main(["verify", str(pulse), "--reference", str(ref)]) == 2
    assert "the model's states differ from the reference's" in capsys.readouterr().err
    assert main(["verify", str(model)]) == 2
    assert "give --reference" in capsys.readouterr().err
    assert math.isfinite(Reference.load(ref).duration)


def test_make_reference_reproduces_a_stored_devset_reference():
    """The stored devset reference (libCellML Python + SciPy Radau, made before myoforge.verify existed)."""
    stored = Reference.load(HERE / "reference" / "devset" / "elowitz-leibler.npz")
    again = make_reference(ELOWITZ, stored.duration, points=len(stored.t))
    assert again.state_names == stored.state_names and np.array_equal(again.t, stored.t)
    assert np.max(np.abs(again.states - stored.states) / np.ptp(stored.states, axis=0)) < 1e-9


def test_the_worked_example_in_docs_verify_md_runs_as_written(tmp_path):
    """Every `$ ` command of docs/verify.md's example, in a fresh folder: the exit codes and the verdicts."""
    import re
    import subprocess
    import sys

    doc = (HERE.parent / "docs" / "verify.md").read_text()
    example = doc.split("A worked example", 1)[1].split("```", 2)[1]
    commands = [ln[2:] for ln in example.splitlines() if ln.startswith("$ ")]
    assert len(commands) == 5
    (tmp_path / "cellml_models").mkdir()
    shutil.copy(HERE.parent / "cellml_models" / "shorten_fast.cellml", tmp_path / "cellml_models")
    outputs = []
    for cmd in commands:
        cmd = re.sub(r"(^|; |&& )myoforge ", rf"\1{sys.executable} -m myoforge ", cmd)
        p = subprocess.run(cmd, shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        outputs.append(p.stdout)
        assert p.returncode == 0, (cmd, p.stderr)  # the last one ends in `echo $?`
    assert "shorten_fast.cellml: ok" in outputs[2]
    assert "shorten_fast.cellml: FAILED" in outputs[4] and outputs[4].rstrip().endswith("\n1")
    assert (tmp_path / "worst.png").exists() and (tmp_path / "refs" / "shorten_fast.npz").exists()


def test_a_file_libcellml_analyses_only_after_myoforges_repairs_and_the_fallback_integrator(tmp_path, monkeypatch):
    """An initial value on the time variable (5 corpus files): libCellML parses the file but its analyser
    refuses it; the reference then reads myoforge's repaired text and says so. A segment SciPy's Radau cannot
    integrate goes to LSODA at the same tolerances, named in the settings."""
    import scipy.integrate

    model = tmp_path / "pulse_t0.cellml"
    model.write_text(PULSE.replace('<variable name="t" units="ms"/>', '<variable name="t" units="ms" initial_value="0"/>'))
    real = scipy.integrate.solve_ivp

    def radau_fails_after_1(fun, span, y0, method="RK45", **kw):
        if method == "Radau" and span[0] >= 1.0:
            sol = real(fun, span, y0, method=method, **kw)
            sol.status, sol.message = -1, "Required step size is less than spacing between numbers."
            return sol
        return real(fun, span, y0, method=method, **kw)

    monkeypatch.setattr(scipy.integrate, "solve_ivp", radau_fails_after_1)
    ref = make_reference(model, 20.0, points=11)
    assert "after myoforge's lenient repairs" in ref.how and "Radau failed on 2 segment(s), integrated with LSODA" in ref.how
    assert ref.settings["fallbacks"] == [[1.0, 1.5, "LSODA"], [1.5, 20.0, "LSODA"]]
    assert np.allclose(ref.states[:, 0], pulse_exact(ref.t), rtol=1e-7, atol=1e-10)
    with pytest.raises(VerifyError, match=r"SciPy failed .* \(Radau: Required step size"):
        make_reference(model, 20.0, points=11, fallback=False)


def test_a_model_whose_jacobian_is_infinite_at_its_initial_state_integrates_and_matches_the_reference():
    """Chauhan et al. 2008 (Physiome corpus) starts every state at 0 under a square root: d sqrt(x)/dx is
    infinite there, and CVODE stopped at t = 0 (CV_CONV_FAILURE, h = 1.5e-16, in the census). The
    non-finite Jacobian columns are now forward differences (CVODE in C, LSODA in Python); the trace over
    10 h matches the independent reference (libCellML's Python; Radau meets sqrt of a negative there, so
    LSODA made it) on both backends."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel, simulate

    model = HERE / "models" / "chauhan_2008.cellml"
    k = Kernel(compile_model(model))
    y0 = k.initial_state(None)
    J = k.module.jacobian_values(0.0, y0, k.parameters(), np.zeros(len(k.input_names)))
    assert not np.isfinite(J).all() and np.isfinite(k.module.rhs(0.0, y0, k.parameters(), np.zeros(0))).all()
    r = simulate(k, 1.0, dt_out=0.01, backend="cvode")          # the census' settings (rtol 1e-6, atol 1e-8)
    assert r.stats["steps"] > 0 and np.isfinite(r.states).all()
    ref = make_reference(model, 10.0, points=101)
    assert "integrated with LSODA" in ref.how
    for backend in ("cvode", "lsoda"):
        c = verify(model, ref, rtol=1e-5, backend=backend)
        assert c.passed, c.table()


SQRT_GROWTH = """<?xml version="1.0" encoding="UTF-8"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="sqrt_growth">
  <units name="per_s"><unit units="second" exponent="-1"/></units>
  <component name="c">
    <variable name="t" units="second"/>
    <variable name="x" units="dimensionless" initial_value="0"/>
    <variable name="y" units="dimensionless" initial_value="0"/>
    <variable name="k" units="per_s" initial_value="1"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/2.0#">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>
        <apply><times/><ci>k</ci><apply><minus/><cn cellml:units="dimensionless">1</cn>
          <apply><power/><ci>x</ci><cn cellml:units="dimensionless">0.5</cn></apply></apply></apply></apply>
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>y</ci></apply>
        <apply><times/><ci>k</ci><apply><minus/>
          <apply><power/><ci>x</ci><cn cellml:units="dimensionless">0.5</cn></apply><ci>y</ci></apply></apply></apply>
    </math>
  </component>
</model>
"""


def test_the_repaired_jacobian_column_is_the_forward_difference_in_closed_form(tmp_path):
    """x' = 1 - sqrt(x), y' = sqrt(x) - y at x = y = 0: d/dx is -inf and +inf. The repaired column, with the
    step atol_x, is (-1/sqrt(atol), 1/sqrt(atol)) exactly; the finite column (0, -1) stays analytic."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel
    from myoforge.runtime.cell import _finite_jacobian

    path = tmp_path / "sqrt_growth.cellml"
    path.write_text(SQRT_GROWTH)
    k = Kernel(compile_model(path))
    y, p, u = np.zeros(2), k.parameters(), np.zeros(0)
    J = k.jacobian_sparse(k.module.jacobian_values(0.0, y, p, u)).toarray()
    assert not np.isfinite(J[:, k.state_index("c/x")]).any()
    atol = np.array([1e-8, 1e-6])
    fixed = _finite_jacobian(J.copy(), k.module.rhs, 0.0, y, p, u, atol)
    ix, iy = k.state_index("c/x"), k.state_index("c/y")
    assert fixed[ix, ix] == pytest.approx(-1e4, rel=1e-12) and fixed[iy, ix] == pytest.approx(1e4, rel=1e-12)
    assert fixed[ix, iy] == 0.0 and fixed[iy, iy] == -1.0
    finite = k.jacobian_sparse(k.module.jacobian_values(0.0, np.array([0.25, 0.1]), p, u)).toarray()
    assert _finite_jacobian(finite.copy(), k.module.rhs, 0.0, np.array([0.25, 0.1]), p, u, atol).tolist() == \
        finite.tolist()
