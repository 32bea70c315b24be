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
