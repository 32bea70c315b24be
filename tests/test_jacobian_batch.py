"""Analytic Jacobian against central finite differences; batch kernels against scalar ones."""
import numpy as np
import pytest
from conftest import devset_model, compiled


def _random_states(module, rng, n):
    y0 = module.initial_state()
    for _ in range(n):
        yield y0 * (1 + 0.05 * rng.standard_normal(len(y0))) + (y0 == 0) * 1e-4 * np.abs(rng.standard_normal(len(y0)))


def _fd_jacobian(module, t, y, p, u):
    n = len(y)
    J = np.empty((n, n))
    for j in range(n):
        h = 1e-6 * max(abs(y[j]), 1e-3)
        yp, ym = y.copy(), y.copy()
        yp[j] += h
        ym[j] -= h
        J[:, j] = (module.rhs(t, yp, p, u) - module.rhs(t, ym, p, u)) / (2 * h)
    return J


@pytest.mark.parametrize("which", ["shorten", "hund-rudy", "ciliberto-novak"])
def test_jacobian_matches_finite_differences(which, shorten_module):
    module = shorten_module if which == "shorten" else compiled(devset_model(which))
    rng = np.random.default_rng(2)
    p = module.default_parameters()
    seen_nonzero = np.zeros((module.N_STATES, module.N_STATES), bool)
    pattern = np.zeros_like(seen_nonzero)
    for i in range(module.N_STATES):
        pattern[i, module.JAC_INDICES[module.JAC_INDPTR[i]:module.JAC_INDPTR[i + 1]]] = True
    for y in _random_states(module, rng, 20):
        t = float(rng.uniform(0.1, 0.4))
        u = module.inputs_default(t, p) if module.N_INPUTS else np.zeros(0)
        J = module.jacobian(t, y, p, u)
        F = _fd_jacobian(module, t, y, p, u)
        # scale column j by |y_j| (state magnitude) and row i by the row's largest entry
        ys = np.maximum(np.abs(y), 1e-3)
        Js, Fs = J * ys, F * ys
        row_scale = np.maximum(np.max(np.abs(Fs), axis=1, keepdims=True), 1e-300)
        err = np.abs(Js - Fs) / row_scale
        assert err.max() <= 1e-6, f"max scaled error {err.max():.3g} at {np.unravel_index(err.argmax(), err.shape)}"
        seen_nonzero |= np.abs(F) > 1e-10 * row_scale / ys
    missing = seen_nonzero & ~pattern
    assert not missing.any(), f"pattern misses entries {np.argwhere(missing)[:5]}"


def test_shorten_pattern_size(shorten_module):
    # 282 of 3136 entries, as measured independently by the issue author on the same model
    assert shorten_module.JAC_NNZ == 282
    assert shorten_module.JAC_INDPTR[-1] == 282


def test_batch_equals_scalar(shorten_module):
    m = shorten_module
    rng = np.random.default_rng(3)
    ys = np.array(list(_random_states(m, rng, 37))).T.copy()  # (N_STATES, n): structure of arrays
    n = ys.shape[1]
    p = np.tile(m.default_parameters()[:, None], (1, n))
    p[0] *= 1 + 0.1 * rng.standard_normal(n)
    u = rng.choice([0.0, 150.0], size=(m.N_INPUTS, n))
    t = 0.25
    F = m.rhs_batch(t, ys, p, u)
    J = m.jacobian_batch(t, ys, p, u)
    for c in range(n):
        f = m.rhs(t, ys[:, c].copy(), p[:, c].copy(), u[:, c].copy())
        j = m.jacobian_values(t, ys[:, c].copy(), p[:, c].copy(), u[:, c].copy())
        np.testing.assert_allclose(F[:, c], f, rtol=1e-12, atol=1e-12 * np.abs(f).max())
        np.testing.assert_allclose(J[:, c], j, rtol=1e-12, atol=1e-12 * np.abs(j).max())


def test_out_argument_is_used_without_allocation(shorten_module):
    m = shorten_module
    out = np.empty(m.N_STATES)
    res = m.rhs(0.0, m.initial_state(), m.default_parameters(), np.zeros(m.N_INPUTS), out)
    assert res is out
    with pytest.raises(ValueError, match="length"):
        m.rhs(0.0, np.zeros(3))
