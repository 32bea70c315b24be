"""Single-cell runtime: Shorten fast with its built-in stimulus, protocols, statistics, errors,
and the reference-trace check (kernels regenerated from the CellML file)."""
from pathlib import Path

import numpy as np
import pytest

from myoforge.runtime import IntegrationError, Kernel, PulseTimes, PulseTrain, simulate
from myoforge.runtime.cell import cvode_available

REFERENCE = Path(__file__).parent / "reference"
needs_cvode = pytest.mark.skipif(not cvode_available(), reason="CVODE backend not built (no SUNDIALS with KLU)")
BACKEND_PARAMS = ["lsoda", pytest.param("cvode", marks=needs_cvode)]


@pytest.fixture(scope="module")
def kernel(shorten_module):
    return Kernel(shorten_module)


@pytest.fixture(scope="module")
def run500(kernel):
    return simulate(kernel, 500.0, dt_out=0.01, rtol=1e-6, atol=1e-8)


def _upstrokes(result):
    v = result["wal_environment/vS"]
    return result.t[1:][(v[1:] > 0) & (v[:-1] <= 0)]


def test_all_nine_action_potentials_fire(run500):
    ups = _upstrokes(run500)
    assert len(ups) == 9
    np.testing.assert_allclose(ups, 50.0 * np.arange(9) + 0.5, atol=0.2)


def test_first_ap_peak(kernel):
    r = simulate(kernel, 5.0, dt_out=0.001, rtol=1e-8, atol=1e-10)
    v = r["wal_environment/vS"]
    i = int(np.argmax(v))
    # thesis / issue: first AP peak about 35.1 mV near t = 0.66 ms
    assert v[i] == pytest.approx(35.1, abs=0.2)
    assert r.t[i] == pytest.approx(0.66, abs=0.01)


@pytest.mark.parametrize("backend", BACKEND_PARAMS)
def test_protocol_equals_builtin(kernel, backend):
    builtin = simulate(kernel, 500.0, dt_out=0.01, rtol=1e-6, atol=1e-8, backend=backend)
    pulses = PulseTrain(amplitude=150.0, width=0.5, period=50.0, start=0.0, count=9)
    r = simulate(kernel, 500.0, dt_out=0.01, rtol=1e-6, atol=1e-8, inputs={"wal_environment/I_HH": pulses},
                 backend=backend)
    np.testing.assert_allclose(r.states, builtin.states, rtol=1e-9, atol=1e-9)
    assert np.max(r["wal_environment/I_HH"]) == 150.0


def test_explicit_pulse_times_fire_each(kernel):
    times = [3.0, 27.5, 61.0]
    r = simulate(kernel, 80.0, dt_out=0.01, inputs={"wal_environment/I_HH": PulseTimes(times, 150.0, 0.5)})
    np.testing.assert_allclose(_upstrokes(r), np.array(times) + 0.5, atol=0.2)


def test_short_pulse_is_not_stepped_over(kernel):
    """A 0.05 ms pulse (one tenth of the built-in) must still be seen: the span is cut at its edges."""
    r = simulate(kernel, 20.0, dt_out=0.5, inputs={"wal_environment/I_HH": PulseTimes([10.0], 1500.0, 0.05)})
    assert r.stats["segments"] == 3
    assert np.max(r["wal_environment/vS"]) > 0.0


def test_stats_outputs_and_names(run500, kernel, tmp_path):
    s = run500.stats
    for key in ("steps", "rhs_evaluations", "jacobian_evaluations", "lu_factorisations", "segments"):
        assert s[key] > 0
    assert s["segments"] == 18  # 17 stimulus edges inside (0, 500): 0.5, 50, 50.5, ..., 400.5
    assert run500.units("wal_environment/vS") == "millivolt"
    i_ion = run500["wal_environment/I_ionic_s"]
    assert i_ion.shape == run500.t.shape and np.all(np.isfinite(i_ion))
    # output computed from the recorded state must equal the kernel evaluated directly
    k = 1234
    direct = kernel.module.outputs(run500.t[k], run500.states[k], run500.parameters, run500.inputs[k])
    assert i_ion[k] == direct[0]
    run500.to_npz(tmp_path / "r.npz")
    data = np.load(tmp_path / "r.npz")
    assert list(data["state_names"]) == list(kernel.state_names)
    run500.to_csv(tmp_path / "r.csv")
    assert (tmp_path / "r.csv").read_text().splitlines()[0].startswith("cell/time [millisecond]")


def test_error_control_modes(kernel):
    a = simulate(kernel, 2.0, error_control="absolute", atol=1e-8)
    b = simulate(kernel, 2.0, error_control="relative", rtol=1e-7)
    assert np.max(np.abs(a["wal_environment/vS"] - b["wal_environment/vS"])) < 0.1
    with pytest.raises(ValueError, match="error_control"):
        simulate(kernel, 1.0, error_control="bogus")


@pytest.mark.parametrize("backend", BACKEND_PARAMS)
def test_failure_reports_time_state_inputs(kernel, backend):
    with pytest.raises(IntegrationError) as info:
        simulate(kernel, 50.0, parameters={"wal_environment/C_m": -1.0}, max_steps_per_segment=20000,
                 backend=backend)
    msg = str(info.value)
    assert "at t =" in msg and "wal_environment/vS =" in msg and "wal_environment/I_HH" in msg
    assert info.value.state and "wal_environment/vS" in info.value.state


@pytest.mark.parametrize("backend", BACKEND_PARAMS)
@pytest.mark.parametrize("name", ["shorten_fast", "shorten_slow"])
def test_reference_trace(name, backend, shorten_module):
    """CI check: kernels regenerated from the CellML file reproduce the stored independent reference
    (libcellml's Python code + Radau; see tests/reference/make_references.py)."""
    from conftest import ROOT, compiled

    if name == "shorten_fast":
        kernel = Kernel(shorten_module)
    else:
        kernel = Kernel(compiled(ROOT / "cellml_models" / f"{name}.cellml", inputs=["wal_environment/I_HH"]))
    ref = np.load(REFERENCE / f"{name}.npz")
    assert list(ref["state_names"]) == list(kernel.state_names)
    # a step budget per segment (these runs take 8,000-14,000 steps in 18 segments): a run that creeps on in
    # tiny steps fails instead of taking minutes
    r = simulate(kernel, t_end=float(ref["t"][-1]), t_eval=ref["t"], rtol=1e-8, atol=1e-10, backend=backend,
                 max_steps_per_segment=20000)
    assert r.stats["backend"] == backend
    span = np.ptp(ref["states"], axis=0)
    span[span == 0] = 1.0
    err = np.max(np.abs(r.states - ref["states"]), axis=0) / span
    worst = int(np.argmax(err))
    assert err[worst] <= 1e-5, f"{kernel.state_names[worst]}: {err[worst]:.3g} of its range"


def test_docs_table_4_1_error_is_set_by_atol_not_dt(kernel):
    """docs/table_4_1.md: at atol 1e-4 the dt = 0.1 ms trace is within 0.01 mV RMS of the
    dt = 0.0001 ms one (the thesis had 3.4 mV), whether LSODA restarts every step or not."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("table_4_1", Path(__file__).parent.parent / "docs" / "table_4_1.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for restart in (True, False):
        fine = mod.trace(kernel, 0.0001, 1e-4, restart_every_step=restart)
        coarse = mod.trace(kernel, 0.1, 1e-4, restart_every_step=restart)
        assert np.sqrt(np.mean((coarse - fine) ** 2)) < 0.01


def test_protocol_values_match_value_at_every_time(kernel):
    """The vectorised ``values`` used to record inputs equals ``value`` point by point, edges included."""
    from myoforge.runtime.protocols import Builtin, Constant, Function, OpenPulseTrain

    t = np.concatenate([np.linspace(-1.0, 460.0, 4001), 50.0 * np.arange(10), 50.0 * np.arange(10) + 0.5])
    protos = [Constant(2.5), PulseTimes([3.0, 27.5, 61.0], 150.0, 0.5, baseline=-1.0),
              PulseTrain(150.0, 0.5, 50.0, count=9), OpenPulseTrain(10.0, 1.0, 7.0, 2.0),
              Builtin(kernel, 0), Function(np.sin)]
    for pr in protos:
        np.testing.assert_array_equal(pr.values(t), [pr.value(x) for x in t], err_msg=repr(pr))


@needs_cvode
def test_cvode_step_budget_is_per_segment(kernel):
    """``max_steps_per_segment`` bounds a segment's steps, not the steps to each output time (CVODE's own
    mxstep): 300 steps cannot reach the end of the first 49.5 ms rest, though no 0.1 ms output interval
    needs nearly that many."""
    t = np.arange(0.0, 50.01, 0.1)
    ok = simulate(kernel, 50.0, t_eval=t, backend="cvode")
    assert ok.stats["steps"] > 300
    with pytest.raises(IntegrationError, match=r"CV_TOO_MUCH_WORK: 300 steps in the segment \[0.5, 50\] ms"):
        simulate(kernel, 50.0, t_eval=t, backend="cvode", max_steps_per_segment=300)


@needs_cvode
def test_cvode_options(kernel):
    ref = np.load(REFERENCE / "shorten_fast.npz")
    t = ref["t"][ref["t"] <= 100.0]
    base = simulate(kernel, t_end=100.0, t_eval=t, backend="cvode")
    fresh = simulate(kernel, t_end=100.0, t_eval=t, backend="cvode",
                     cvode_options={"jac_eval_frequency": 1, "lsetup_frequency": 5})
    # a Jacobian at (nearly) every set-up: many more evaluations, fewer steps
    assert fresh.stats["jacobian_evaluations"] > 3 * base.stats["jacobian_evaluations"]
    assert fresh.stats["steps"] < base.stats["steps"]
    scale = np.max(np.abs(ref["states"]), axis=0)
    scale[scale == 0] = 1.0
    err = np.max(np.abs(fresh.states - ref["states"][: len(t)]) / scale)
    assert err < 1e-3
    low = simulate(kernel, t_end=100.0, t_eval=t, backend="cvode", cvode_options={"max_order": 2})
    assert low.stats["steps"] > base.stats["steps"]
    with pytest.raises(ValueError, match="unknown cvode_options"):
        simulate(kernel, 1.0, backend="cvode", cvode_options={"maxord": 2})
    with pytest.raises(ValueError, match="backend='cvode' only"):
        simulate(kernel, 1.0, backend="lsoda", cvode_options={"max_order": 2})


def _cvode_against_the_reference(kernel, **options):
    """CVODE with ``cvode_options`` on Shorten fast at rtol 1e-8: asserts every state within 1e-5 of its range
    of the independent reference (libcellml + Radau); returns the run's stats."""
    ref = np.load(REFERENCE / "shorten_fast.npz")
    span = np.ptp(ref["states"], axis=0)
    span[span == 0] = 1.0
    r = simulate(kernel, t_end=float(ref["t"][-1]), t_eval=ref["t"], rtol=1e-8, atol=1e-10, backend="cvode",
                 cvode_options=options)
    assert np.max(np.abs(r.states - ref["states"]) / span) <= 1e-5, options
    return r.stats


@needs_cvode
def test_cvode_newton_systems_on_the_generated_lu_match_klu(kernel):
    """CVODE's Newton systems solved with the kernel's own sparse LU (the default) or with KLU: both within
    1e-5 of each state's range of the independent reference (libcellml + Radau) at rtol 1e-8, with about the
    same work (a wrong factor or solve would show as many more right-hand sides and Newton failures)."""
    lu, klu = (_cvode_against_the_reference(kernel, linear_solver=ls) for ls in ("lu", "klu"))
    assert 0 < lu["jacobian_evaluations"] <= lu["lu_factorisations"]
    assert lu["rhs_evaluations"] < 1.2 * klu["rhs_evaluations"]
    assert lu["nonlinear_convergence_failures"] <= klu["nonlinear_convergence_failures"] + 10
    with pytest.raises(ValueError, match="linear_solver"):
        simulate(kernel, 1.0, backend="cvode", cvode_options={"linear_solver": "dense"})


@needs_cvode
def test_compiled_vector_operations_match_sundials_bit_for_bit():
    """runtime/cvode_vector.c's replacements of the serial vector's operations against SUNDIALS' own, on
    random vectors, over the coefficients and aliasings the serial vector treats specially: the same bits
    everywhere; the WRMS norm (four partial sums) within round-off."""
    from myoforge.runtime import _cvode

    for n in (1, 2, 3, 4, 5, 7, 56, 1001):
        bad, norm_rel = _cvode.vector_ops_check(n, seed=n)
        assert bad == 0, n
        assert norm_rel <= 4e-15, n


@needs_cvode
def test_cvode_with_compiled_or_sundials_vector_operations(kernel):
    """Both sets of vector operations integrate the Shorten cell to within 1e-5 of each state's range of the
    independent reference at rtol 1e-8, with about the same work."""
    work = {ops: _cvode_against_the_reference(kernel, vector_ops=ops)["rhs_evaluations"]
            for ops in ("compiled", "sundials")}
    assert abs(work["compiled"] - work["sundials"]) < 0.1 * work["sundials"]
    with pytest.raises(ValueError, match="vector_ops"):
        simulate(kernel, 1.0, backend="cvode", cvode_options={"vector_ops": "fast"})


@needs_cvode
def test_cvode_retries_with_a_fresh_jacobian_after_convergence_failure():
    """The 0D heart model (valves switching with a 1e-5 s relaxation, no event location) stalls
    CVODE's Newton at t ~ 0.5 s with the default Jacobian reuse (Myokit's CVODES stalls at 0.85 s
    at the same tolerances).  The backend then integrates again with a fresh Jacobian every step
    and says so, in the statistics if that works, in the error if it does not (which of the two
    happens depends on the last bits of libm, so both are accepted; the retry must run)."""
    from conftest import compiled, devset_model

    k = Kernel(compiled(devset_model("a-0d-model-of-the-heart")))
    with pytest.raises(IntegrationError, match="CV_CONV_FAILURE: At t ="):
        simulate(k, 1.0, backend="cvode", cvode_options={"jac_eval_frequency": 51, "lsetup_frequency": 20})
    try:
        r = simulate(k, 1.0, backend="cvode")
    except IntegrationError as exc:
        assert "after a retry with a fresh Jacobian every step" in str(exc)
    else:
        assert "CV_CONV_FAILURE" in r.stats["retried"]
        assert np.all(np.isfinite(r.states))


SINGULAR_AT_ZERO = """<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/1.0#" xmlns:cellml="http://www.cellml.org/cellml/1.0#" name="singular">
  <component name="c">
    <variable name="t" units="dimensionless"/>
    <variable name="x" units="dimensionless" initial_value="0"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>
        <apply><divide/><cn cellml:units="dimensionless">1</cn><ci>t</ci></apply></apply>
    </math>
  </component>
</model>
"""


@pytest.mark.parametrize("backend", ["lsoda", "cvode"])
def test_a_rate_singular_at_the_start_fails_naming_the_variable(tmp_path, backend):
    """x' = 1/t from t = 0: the clipped evaluation inside a segment (1e-9 of it) used to hide the
    singularity, and the run 'succeeded' with x(2) = 21.7 on both backends."""
    from conftest import compiled

    from myoforge.check import check_one

    if backend == "cvode" and not cvode_available():
        pytest.skip("CVODE backend not built")
    f = tmp_path / "singular.cellml"
    f.write_text(SINGULAR_AT_ZERO)
    kernel = Kernel(compiled(f))
    with pytest.raises(IntegrationError, match=r"not finite at the start time t = 0") as info:
        simulate(kernel, 2.0, backend=backend)
    assert "d(c/x)/dt" in str(info.value)
    # from t = 1 the same model is regular: ln 2 at t = 2
    r = simulate(kernel, 1.0, t0=1.0, backend=backend, rtol=1e-8, atol=1e-10)
    assert r["c/x"][-1] == pytest.approx(np.log(2.0), rel=1e-6)
    assert check_one(f)["outcome"] == "simulation_failed"


def test_lsoda_checks_the_rates_only_when_a_segment_fails(monkeypatch):
    """The per-evaluation finiteness check cost 1.8 us of every right-hand side (LSODA 2-2.9x a direct
    odeint call on the same kernels; benchmarks/cell.py prints the ratio): a successful run does a number
    of checks that does not grow with the evaluations, and a failing one still names the rate (the NaN
    test in test_cli_sweep.py)."""
    import myoforge.runtime.cell as cell

    calls = []

    class CountingNumpy:
        def __getattr__(self, name):
            return getattr(np, name)

        @staticmethod
        def isfinite(x, *a, **k):
            calls.append(1)
            return np.isfinite(x, *a, **k)

    monkeypatch.setattr(cell, "np", CountingNumpy())
    r = simulate(Kernel("shorten_fast"), 100.0, backend="lsoda")
    assert r.stats["rhs_evaluations"] > 1000
    assert len(calls) < 100 + 2 * r.stats["segments"], (len(calls), r.stats["rhs_evaluations"])


def test_lsoda_names_the_time_the_rates_failed_not_only_the_spoilt_outputs(tmp_path):
    """x' = sqrt(1 - t) is NaN past t = 1: LSODA's outputs are interpolated from a step beyond it, so the
    outputs turn NaN before t = 1 ('between t = 0.9964 and 0.9965'); the message now gives the first time
    the rates were non-finite."""
    from conftest import compiled

    f = tmp_path / "sqrt_end.cellml"
    f.write_text(SINGULAR_AT_ZERO.replace('name="singular"', 'name="sqrt_end"').replace(
        '<apply><divide/><cn cellml:units="dimensionless">1</cn><ci>t</ci></apply>',
        '<apply><root/><apply><minus/><cn cellml:units="dimensionless">1</cn><ci>t</ci></apply></apply>'))
    with pytest.raises(IntegrationError, match=r"rates were first non-finite at t = 1\.000") as info:
        simulate(Kernel(compiled(f)), 2.0, dt_out=1e-4, backend="lsoda")
    assert 1.0 <= info.value.t < 1.01
