"""A model's own stimulus (a switch in time written into its equations) is never stepped over.

The references here share nothing with myoforge's generator: the pass is checked against hand-derived
switch times, and the HH axon's trace against the same equations written by hand in NumPy and
integrated by SciPy's Radau between the known pulse edges."""
import functools
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

from myoforge.codegen.functions import IfElse
from myoforge.codegen.ir import ModelIR, Var
from myoforge.codegen.passes import find_time_breakpoints
from myoforge.runtime import Kernel, simulate
from myoforge.runtime.cell import cvode_available
from conftest import compiled

HERE = Path(__file__).parent
HH = HERE / "models" / "hh_axon.cellml"
BR = HERE / "models" / "beeler_reuter_1977.cellml"
BACKENDS = ["lsoda"] + (["cvode"] if cvode_available() else [])

t, P = sp.Symbol("env/t", real=True), sp.Symbol("stim/period", real=True)


def _ir(expr, parameters=()):
    voi = Var("env/t", "ms", "voi")
    return ModelIR(name="m", source="m.cellml", voi=voi, states=(Var("m/y", "mV", "state", 0.0),),
                   parameters=tuple(parameters), inputs=(), outputs=(), assignments=((sp.Symbol("m/i", real=True), expr),),
                   rates=(sp.Symbol("m/i", real=True),))


def _periodic(ir):
    vals = {v.symbol: v.value for v in ir.parameters}
    return sorted((float(sp.sympify(o).xreplace(vals)) % float(sp.sympify(p).xreplace(vals)),
                   float(sp.sympify(p).xreplace(vals))) for o, p in ir.periodic_breakpoints)


@pytest.mark.parametrize("form", ["floor", "rem", "ceiling"])
def test_periodic_stimulus_forms_give_both_pulse_edges(form):
    """on while t >= 10 and phase(t - 10) < 0.5, period 20: edges at 10 + 20k and 10.5 + 20k."""
    s = t - 10
    phase = {"floor": s - 20 * sp.floor(s / 20), "rem": sp.Mod(s, 20), "ceiling": s - 20 * sp.ceiling(s / 20) + 20}[form]
    expr = IfElse(sp.And(t >= 10, phase < sp.Rational(1, 2)), 40, 0)
    ir = find_time_breakpoints(_ir(expr))
    assert [float(b) for b in ir.breakpoints] == [10.0]
    assert _periodic(ir) == [(10.0, 20.0), (10.5, 20.0)]
    assert not ir.warnings


def test_breakpoints_follow_a_parameter():
    """With the period a parameter, the families are expressions in it, evaluated at run time."""
    phase = (t - 10) - P * sp.floor((t - 10) / P)
    ir = find_time_breakpoints(_ir(IfElse(phase < 1, 1, 0), [Var("stim/period", "ms", "parameter", 20.0)]))
    assert any(P in sp.sympify(per).free_symbols for _, per in ir.periodic_breakpoints)
    assert _periodic(ir) == [(10.0, 20.0), (11.0, 20.0)]


def test_an_unrecognised_time_switch_is_reported_not_dropped():
    ir = find_time_breakpoints(_ir(IfElse(sp.sin(t) > 0, 1, 0)))
    assert ir.breakpoints == () and ir.periodic_breakpoints == ()
    assert any("not recognised" in w for w in ir.warnings)


def test_a_switch_on_a_state_is_not_a_time_breakpoint():
    y = sp.Symbol("m/y", real=True)
    ir = find_time_breakpoints(_ir(IfElse(y + t > 3, 1, 0)))
    assert ir.breakpoints == () and not ir.warnings


# -- the HH axon with its own periodic stimulus -------------------------------------------------------

def _hh_rates(tt, y, on):
    V, m, h, n = y
    am = 0.1 * (V + 40) / (1 - np.exp(-(V + 40) / 10))
    bm = 4 * np.exp(-(V + 65) / 18)
    ah = 0.07 * np.exp(-(V + 65) / 20)
    bh = 1 / (1 + np.exp(-(V + 35) / 10))
    an = 0.01 * (V + 55) / (1 - np.exp(-(V + 55) / 10))
    bn = 0.125 * np.exp(-(V + 65) / 80)
    i_ion = 120 * m**3 * h * (V - 50) + 36 * n**4 * (V + 77) + 0.3 * (V + 54.387)
    return [(40.0 * on - i_ion) / 1.0, am * (1 - m) - bm * m, ah * (1 - h) - bh * h, an * (1 - n) - bn * n]


def _hh_reference(t_out, pulses, width=0.5):
    """Radau 1e-10 between the known pulse edges: V at ``t_out`` (memoised: several tests share one)."""
    return _hh_reference_cached(tuple(np.asarray(t_out, dtype=float)), tuple(pulses), width).copy()


@functools.lru_cache(maxsize=None)
def _hh_reference_cached(t_out, pulses, width):
    t_out = np.asarray(t_out)
    edges = sorted({0.0, float(t_out[-1])} | {e for p in pulses for e in (p, p + width) if e < t_out[-1]})
    y = np.array([-65.0, 0.05293, 0.59612, 0.31768])
    V = np.empty(len(t_out))
    for a, b in zip(edges[:-1], edges[1:]):
        on = any(p <= 0.5 * (a + b) < p + width for p in pulses)
        sel = (t_out >= a) & (t_out <= b)
        sol = solve_ivp(_hh_rates, (a, b), y, method="Radau", rtol=1e-10, atol=1e-12, t_eval=t_out[sel], args=(on,))
        V[sel] = sol.y[0]
        y = solve_ivp(_hh_rates, (a, b), y, method="Radau", rtol=1e-10, atol=1e-12, args=(on,)).y[:, -1]
    return V


def _variant(tmp_path, stimulus_math, name):
    text = HH.read_text()
    head, rest = text.split("<!--STIMULUS-->")
    _, tail = rest.split("<!--/STIMULUS-->")
    path = tmp_path / f"{name}.cellml"
    path.write_text(head + stimulus_math + tail)
    return path


SINGLE_PULSE = """<apply><eq/><ci>i_stim</ci><piecewise>
  <piece><ci>amplitude</ci><apply><and/><apply><geq/><ci>time</ci><cn cellml:units="ms">10</cn></apply>
    <apply><lt/><ci>time</ci><cn cellml:units="ms">10.5</cn></apply></apply></piece>
  <otherwise><cn cellml:units="uA_per_cm2">0</cn></otherwise></piecewise></apply>"""

REM_FORM = """<apply><eq/><ci>i_stim</ci><piecewise>
  <piece><ci>amplitude</ci><apply><and/><apply><geq/><ci>time</ci><ci>start</ci></apply>
    <apply><lt/><apply><rem/><apply><minus/><ci>time</ci><ci>start</ci></apply><ci>period</ci></apply><ci>duration</ci></apply></apply></piece>
  <otherwise><cn cellml:units="uA_per_cm2">0</cn></otherwise></piecewise></apply>"""


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_half_millisecond_pulse_in_the_equations_fires_at_loose_tolerance(tmp_path, backend):
    """The simplest form of the defect: at rtol 1e-4 CVODE stepped over a 0.5 ms pulse at 10 ms."""
    k = Kernel(compiled(_variant(tmp_path, SINGLE_PULSE, "hh_single_pulse")))
    assert k.module.TIME_BREAKPOINTS == (10.0, 10.5)
    r = simulate(k, 30.0, rtol=1e-4, atol=1e-6, backend=backend)
    V = r.states[:, k.state_index("membrane/V")]
    ref = _hh_reference(r.t, [10.0])
    assert ref.max() > 30.0  # the reference fires
    assert V.max() > 30.0, f"{backend}: no action potential (max V {V.max():.1f} mV)"
    assert abs(r.t[np.argmax(V)] - r.t[np.argmax(ref)]) <= 0.1


@pytest.mark.parametrize("variant", ["floor", "rem"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_periodic_stimulus_trace_matches_an_independent_reference(tmp_path, variant, backend):
    """Five APs in 100 ms (pulses at 10, 30, ..., 90 ms) on both backends, against the hand-written HH."""
    path = HH if variant == "floor" else _variant(tmp_path, REM_FORM, "hh_rem")
    k = Kernel(compiled(path))
    r = simulate(k, 100.0, dt_out=0.05, rtol=1e-9, atol=1e-10, backend=backend)
    V = r.states[:, k.state_index("membrane/V")]
    ref = _hh_reference(r.t, [10.0, 30.0, 50.0, 70.0, 90.0])
    upstrokes = np.flatnonzero((V[1:] > 0) & (V[:-1] <= 0))
    assert len(upstrokes) == 5
    assert np.max(np.abs(V - ref)) < 0.05, f"max |V - ref| = {np.max(np.abs(V - ref)):.3g} mV"


@pytest.mark.parametrize("backend", BACKENDS)
def test_periodic_stimulus_moves_with_a_parameter(backend):
    """The period declared a parameter: changing it at run time moves the pulses (no recompile)."""
    k = Kernel(compiled(HH, parameters=["stimulus/period"]))
    r = simulate(k, 100.0, dt_out=0.05, parameters={"stimulus/period": 40.0}, rtol=1e-9, atol=1e-10, backend=backend)
    V = r.states[:, k.state_index("membrane/V")]
    ref = _hh_reference(r.t, [10.0, 50.0, 90.0])
    assert len(np.flatnonzero((V[1:] > 0) & (V[:-1] <= 0))) == 3
    assert np.max(np.abs(V - ref)) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_beeler_reuter_fires_on_its_own_stimulus(backend):
    """Beeler-Reuter 1977 (stimulus with floor, 1 ms pulses every 1000 ms from 10 ms): an AP at ~12 ms and
    another at ~1012 ms on the default solver; before the fix CVODE gave -84.6 mV and no AP."""
    k = Kernel(compiled(BR))
    r = simulate(k, 1500.0, dt_out=0.05, backend=backend)
    V = r.states[:, k.state_index("membrane/V")]
    up = r.t[1:][(V[1:] > 0) & (V[:-1] <= 0)]
    assert len(up) == 2
    assert 10.0 < up[0] < 13.0 and 1010.0 < up[1] < 1013.0
    assert 25.0 < V.max() < 40.0


def test_too_many_breakpoints_are_refused_with_the_period():
    k = Kernel(compiled(HH, parameters=["stimulus/period"]))
    with pytest.raises(ValueError, match="switches every 1e-05"):
        simulate(k, 100.0, parameters={"stimulus/period": 1e-5})


def test_an_unrecognised_switch_warns_when_the_kernel_is_used(tmp_path):
    odd = """<apply><eq/><ci>i_stim</ci><piecewise>
  <piece><ci>amplitude</ci><apply><gt/><apply><sin/><ci>time</ci></apply><cn cellml:units="dimensionless">0.99</cn></apply></piece>
  <otherwise><cn cellml:units="uA_per_cm2">0</cn></otherwise></piecewise></apply>"""
    m = compiled(_variant(tmp_path, odd, "hh_sin"))
    with pytest.warns(UserWarning, match="not recognised"):
        Kernel(m)
