"""Generated RHS against libcellml's own generated Python code (an independent printer)."""
import numpy as np
import pytest
from conftest import SHORTEN, compiled, devset_model
from libcellml_reference import LibcellmlModel

# (devset key, CellML version or reason it is here)
DEVSET = [
    "elowitz-leibler",          # 1.0, clean
    "sneyd-tsaneva",            # 1.0, IP3/Ca
    "warren-tawhai",            # 1.0
    "butera-rinzel",            # 1.0, bursting neuron
    "ciliberto-novak",          # 1.0, 19 states
    "razumova-bukatina",        # 1.0, crossbridge model
    "intracellular-ph",         # 1.1
    "bond-graph-cellml-2-0",    # 2.0
    "grandi-et-al-2011",        # derivative used in another equation (libcellml orders it wrongly)
    "hund-rudy",                # 29 states, many piecewise
]


def _compare(module, ref, rng, n=50, spread=0.05, inputs=None):
    y0 = module.initial_state()
    assert np.allclose(y0, ref.y0, rtol=0, atol=0), "initial states differ"
    ours, theirs = [], []
    for k in range(n + 1):
        # multiplicative perturbation; states that start at 0 get a small positive value
        y = y0 if k == 0 else y0 * (1 + spread * rng.standard_normal(len(y0))) + (y0 == 0) * 1e-4 * np.abs(rng.standard_normal(len(y0)))
        t = float(rng.uniform(0, 1))
        u = module.inputs_default(t) if module.N_INPUTS else np.zeros(0)
        ours.append(module.rhs(t, y, module.default_parameters(), u))
        ref.rates(t, y)  # libcellml's code can read rates[j] before setting it: call twice
        theirs.append(ref.rates(t, y))
    ours, theirs = np.array(ours), np.array(theirs)
    # relative to each rate's magnitude over the samples (rates that vanish at rest have no own scale)
    scale = np.max(np.abs(theirs), axis=0)
    scale[scale == 0] = 1.0
    return np.max(np.abs(ours - theirs) / scale)


def test_shorten_rhs_matches_libcellml():
    module = compiled(SHORTEN, inputs=["wal_environment/I_HH"])
    ref = LibcellmlModel(SHORTEN)
    assert _compare(module, ref, np.random.default_rng(0)) <= 1e-12


@pytest.mark.parametrize("key", DEVSET)
def test_devset_rhs_matches_libcellml(key):
    path = devset_model(key)
    module = compiled(path)
    ref = LibcellmlModel(path)
    assert _compare(module, ref, np.random.default_rng(1)) <= 1e-12


def test_libcellml_rate_ordering_bug_is_real():
    """The Grandi model is in the list because libcellml's code needs two calls: check that."""
    path = devset_model("grandi-et-al-2011")
    module = compiled(path)
    ref = LibcellmlModel(path)
    y = module.initial_state() * 1.01
    ref.rates(0.0, np.zeros_like(y))
    first = ref.rates(0.3, y)
    second = ref.rates(0.3, y)
    ours = module.rhs(0.3, y)
    assert not np.allclose(first, second)  # libcellml's single call is stale
    np.testing.assert_allclose(ours, second, rtol=1e-12, atol=1e-14)
