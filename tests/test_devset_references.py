"""CI check on real models: kernels regenerated from 10 devset CellML files reproduce reference
traces made by an independent path (libcellml's generated Python + SciPy Radau 1e-10; see
tests/reference/make_devset_references.py, and the 'how' string in each .npz), compared as
`myoforge verify` compares (myoforge.verify.compare).

myoforge runs at rtol 1e-10, atol 1e-12 here: at 1e-8 the two self-oscillating action-potential
models (DiFrancesco-Noble 1985, Stewart 2009) differ from the reference by 1e-5 to 9e-5 of a
gate's range, a timing error of the upstrokes that tightening the tolerance removes (measured:
1e-6 or less at 1e-10)."""
from pathlib import Path

import numpy as np
import pytest

from myoforge.runtime import Kernel, simulate
from myoforge.verify import Reference, compare
from conftest import compiled, devset_model

REF = Path(__file__).parent / "reference" / "devset"
KEYS = sorted(p.stem for p in REF.glob("*.npz"))


def test_there_are_ten_references():
    assert len(KEYS) >= 10


@pytest.mark.parametrize("backend", ["cvode", "lsoda"])
@pytest.mark.parametrize("key", KEYS)
def test_devset_trace_matches_reference(key, backend):
    from myoforge.runtime.cell import cvode_available

    if backend == "cvode" and not cvode_available():
        pytest.skip("CVODE backend not built")
    ref = Reference.load(REF / f"{key}.npz")
    k = Kernel(compiled(devset_model(key)))
    assert list(k.state_names) == list(ref.state_names)
    r = simulate(k, t_end=ref.duration, t_eval=ref.t, rtol=1e-10, atol=1e-12, backend=backend)
    assert np.max(np.ptp(ref.states, axis=0)) > 0, "a reference that does not move tests nothing"
    # the comparison `myoforge verify` makes, at 1e-5 of each state's range; 1e-10 absolute slack for the
    # states that barely move (several of these models have states whose whole range is below 1e-12)
    c = compare(r.t, k.state_names, r.states, ref, rtol=1e-5, atol=1e-10, model=key, backend=backend)
    name, rel, err, scale, _ = c.worst(1)[0]
    assert c.passed, f"{key}: {name} off by {rel:.3g} of its range ({err:.3g} of {scale:.3g}; {ref.how})"
