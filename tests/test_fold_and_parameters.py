"""Constant folding never leaves the double range, and parameters="all" keeps every constant settable
(own-models issue, item 3 and the folding defect)."""
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from conftest import compiled

from myoforge.codegen import CodegenError
from myoforge.runtime import Kernel, simulate

MODELS = Path(__file__).parent / "models"
HH = MODELS / "hh_axon.cellml"


def test_a_hill_term_with_exponent_85_is_kept_as_one_power(fresh_cache):
    """(y/K)^85 with K = 1e4 at y = 2e4: 2^85 k.  Distributed, K^-85 = 1e-340 underflows and y^85 = 4e365
    overflows (inf * 0 = NaN); kept as pow(y/K, 85) the kernel gives the value and its derivative."""
    m = compiled(MODELS / "hill85.cellml")
    y = np.array([2.0e4])
    assert m.rhs(0.0, y)[0] == pytest.approx(1e-20 * 2.0 ** 85, rel=1e-12)
    assert m.jacobian(0.0, y)[0, 0] == pytest.approx(1e-20 * 85 * 2.0 ** 84 / 1e4, rel=1e-12)


def test_no_number_beyond_double_range_is_printed():
    from myoforge.codegen.passes.fold import out_of_double_range
    from myoforge.codegen.printers.c import CKernelPrinter

    x = sp.Symbol("x")
    assert out_of_double_range(sp.Float("1e400") * x) and out_of_double_range(sp.Float("1e-320") * x)
    assert not out_of_double_range(sp.Float("1e300") * x + 0)
    printer = CKernelPrinter({x: "y[0]"})
    with pytest.raises(CodegenError, match="beyond the range of a C double"):
        printer.doprint(sp.Float("1e400") * x)
    with pytest.raises(CodegenError, match="beyond the range"):
        printer.doprint(sp.Integer(10) ** 400 * x)


def test_all_parameters_are_settable_without_recompiling(tmp_path, fresh_cache):
    """parameters="all": every literal constant is a parameter.  Changing g_K at run time gives the kernel
    of a file with that value written in (folded): the right-hand side and Jacobian agree to 1e-12 at 20
    states along the trace, and the traces to the solver's tolerance."""
    full = Kernel(compiled(HH, parameters="all"))
    assert "membrane/g_K" in full.parameter_names and "stimulus/period" in full.parameter_names
    assert len(full.parameter_names) == 11
    changed = tmp_path / "hh_gk30.cellml"
    changed.write_text(HH.read_text().replace('name="g_K" units="mS_per_cm2" initial_value="36"',
                                              'name="g_K" units="mS_per_cm2" initial_value="30"'))
    folded = Kernel(compiled(changed))
    r = simulate(full, 30.0, dt_out=0.1, parameters={"membrane/g_K": 30.0}, rtol=1e-10, atol=1e-12)
    ref = simulate(folded, 30.0, dt_out=0.1, rtol=1e-10, atol=1e-12)
    p = full.parameters({"membrane/g_K": 30.0})
    u = np.zeros(full.module.N_INPUTS)
    assert full.state_names == folded.state_names
    for y in r.states[::15]:
        a, b = full.module.rhs(5.0, y, p, u), folded.module.rhs(5.0, y)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-14)
        assert np.allclose(full.module.jacobian(5.0, y, p, u), folded.module.jacobian(5.0, y), rtol=1e-12,
                           atol=1e-14)
    assert r["membrane/V"].max() > 30.0
    assert np.allclose(r["membrane/V"], ref["membrane/V"], rtol=0, atol=1e-5)
    # the default is the file's value: a period changed at run time moves the model's own stimulus
    late = simulate(full, 30.0, dt_out=0.1, parameters={"stimulus/start": 20.0})
    assert late["membrane/V"][late.t < 19.0].max() < -50.0 < late["membrane/V"].max()


GHK_LARGE_Z = """<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/1.0#" xmlns:cellml="http://www.cellml.org/cellml/1.0#" name="ghk_large_z">
  <component name="c">
    <variable name="t" units="dimensionless"/>
    <variable name="P" units="dimensionless" initial_value="1e-3"/>
    <variable name="F" units="dimensionless" initial_value="96.48"/>
    <variable name="RT" units="dimensionless" initial_value="2.579"/>
    <variable name="psi_m" units="dimensionless" initial_value="-28.0"/>
    <variable name="psi_c" units="dimensionless" initial_value="-86.4"/>
    <variable name="C_m" units="dimensionless" initial_value="0.03"/>
    <variable name="C_c" units="dimensionless" initial_value="0.02"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>C_c</ci></apply>
        <apply><times/><ci>P</ci>
          <apply><divide/><apply><times/><cn cellml:units="dimensionless">-1</cn><ci>F</ci>
            <apply><minus/><ci>psi_m</ci><ci>psi_c</ci></apply></apply><ci>RT</ci></apply>
          <apply><divide/>
            <apply><minus/><ci>C_m</ci><apply><times/><ci>C_c</ci><apply><exp/>
              <apply><times/><apply><divide/><ci>F</ci><ci>RT</ci></apply>
                <apply><minus/><ci>psi_m</ci><ci>psi_c</ci></apply></apply></apply></apply></apply>
            <apply><minus/><cn cellml:units="dimensionless">1</cn><apply><exp/>
              <apply><times/><apply><divide/><ci>F</ci><ci>RT</ci></apply>
                <apply><minus/><ci>psi_m</ci><ci>psi_c</ci></apply></apply></apply></apply>
          </apply></apply></apply>
    </math>
  </component>
</model>
"""


def test_a_ghk_flux_whose_constant_exponent_overflows_folds_to_its_limit(tmp_path):
    """chang_fujita_b_1999 (corpus): z = F (psi_m - psi_c) / RT = 2184.7 is a constant (its units make it
    1000x too large), so P (-z) (C_m - C_c e^z) / (1 - e^z) folded to numbers beyond double range, was left as
    literals, and e^z = inf made 0 * inf = NaN at the first call.  The exponentials now cancel: the rate is
    -P z C_c to double precision (C_m e^-z is 1e-949 of it), so C_c(t) = C_c(0) exp(-P z t)."""
    f = tmp_path / "ghk_large_z.cellml"
    f.write_text(GHK_LARGE_Z)
    k = Kernel(compiled(f))
    r = simulate(k, 1.0, rtol=1e-10, atol=1e-14)
    z = 96.48 * 58.4 / 2.579
    assert r["c/C_c"][-1] == pytest.approx(0.02 * np.exp(-1e-3 * z), rel=1e-7)
