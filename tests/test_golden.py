"""Golden files for a small model: any change to the generated code shows up as a diff.

Regenerate on purpose with:  MYOFORGE_REGEN_GOLDEN=1 python3 -m pytest tests/test_golden.py
"""
import os
from pathlib import Path

import pytest

from myoforge.codegen import generate

HERE = Path(__file__).parent
MODEL = HERE / "models" / "hh_small.cellml"
GOLDEN = HERE / "golden"
ROLES = dict(inputs=["membrane/i_stim"], parameters=["membrane/g"], outputs=["membrane/i_K"])


@pytest.fixture(scope="module")
def sources():
    return generate(MODEL, module_name="hh_small", **ROLES)


@pytest.mark.parametrize("attr,name", [("kernel_c", "hh_small_kernel.c.golden"),
                                       ("kernel_h", "hh_small_kernel.h.golden"),
                                       ("wrapper_pyx", "hh_small.pyx.golden")])
def test_golden(sources, attr, name):
    text = getattr(sources, attr)
    path = GOLDEN / name
    if os.environ.get("MYOFORGE_REGEN_GOLDEN") == "1":
        path.write_text(text)
        pytest.skip(f"regenerated {path}")
    assert path.exists(), f"{path} missing: run with MYOFORGE_REGEN_GOLDEN=1"
    assert text == path.read_text(), f"generated {attr} differs from {path}; regenerate if intended"


def test_golden_model_semantics(sources):
    """The golden model's kernel, compiled, gives the hand-derived values."""
    import math

    import numpy as np
    from conftest import compiled

    m = compiled(MODEL, **ROLES)
    y = np.array([-65.0, 0.3])
    g = 0.36
    dv = 5.0 - g * 0.3**4 * (-65.0 + 77.0)
    an = 0.01 * (-65 + 55) / (1 - math.exp(-(-65 + 55) / 10))
    bn = 0.125 * math.exp(-(-65 + 65) / 80)
    f = m.rhs(0.0, y, np.array([g]), np.array([5.0]))
    assert f[0] == pytest.approx(dv, rel=1e-14)
    assert f[1] == pytest.approx(an * 0.7 - bn * 0.3, rel=1e-14)
    assert m.inputs_default(1.5)[0] == 20.0 and m.inputs_default(2.0)[0] == 0.0
    assert m.TIME_BREAKPOINTS == (1.0, 2.0)
    assert m.outputs(0.0, y, np.array([g]), np.array([0.0]))[0] == pytest.approx(g * 0.3**4 * 12.0, rel=1e-14)
    # df/dp and the output derivatives, by hand: dV/dt = i_stim - g n^4 (V - E), i_K = g n^4 (V - E)
    assert m.dfdp(0.0, y, np.array([g]), np.array([0.0]))[:, 0] == pytest.approx([-0.3**4 * 12.0, 0.0], rel=1e-14)
    d_dy, d_dp = m.output_derivatives(0.0, y, np.array([g]), np.array([0.0]))
    assert d_dy[0] == pytest.approx([g * 0.3**4, 4 * g * 0.3**3 * 12.0], rel=1e-14)
    assert d_dp[0, 0] == pytest.approx(0.3**4 * 12.0, rel=1e-14)
    # at the alpha_n singularity V = -55 the limit is 0.01*10 = 0.1
    f = m.rhs(0.0, np.array([-55.0, 0.0]), np.array([g]), np.array([0.0]))
    assert f[1] == pytest.approx(0.1, rel=1e-14)
