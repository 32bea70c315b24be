"""Kernels too long for the C compiler are emitted in parts (issue 14 item 8, issue 15's cc1 crash).

The parts must compute exactly what the one-function kernels compute: here the
thresholds are lowered so that Beeler-Reuter 1977 (8 states, an algebraic
piecewise stimulus) is split everywhere (scalar parts with a stack scratch,
batch parts with the per-thread scratch, the LU plan as tables), and every
kernel is compared with the same model printed the ordinary way, bit for bit
where the arithmetic is the same statement for statement.
"""
from pathlib import Path

import numpy as np
import pytest

from myoforge.codegen import build, generate
from myoforge.codegen.printers import c as cprinter

HERE = Path(__file__).parent
MODEL = HERE / "models" / "beeler_reuter_1977.cellml"
OPTIONS = dict(parameters="all",  # every constant a parameter: df/dp non-empty too
               outputs=["time_independent_outward_current/i_K1", "sodium_current/i_Na"])


def _build(tmp: Path, name: str):
    src = generate(MODEL, module_name=name, **OPTIONS)
    folder = tmp / name
    kernel_c, wrapper = src.write(folder)
    return build.import_extension(name, build.compile_extension(folder, name, kernel_c, wrapper)), src


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("split")
    whole, whole_src = _build(tmp, "br_whole")
    with pytest.MonkeyPatch.context() as mp:
        for attr, value in (("SPLIT_SCALAR", 12), ("PART_SCALAR", 5), ("SPLIT_BATCH", 12),
                            ("PART_BATCH", 5), ("SPLIT_LU", 10)):
            mp.setattr(cprinter, attr, value)
        split, split_src = _build(tmp, "br_split")
    return whole, whole_src, split, split_src


def test_the_split_source_is_split(pair):
    _, whole_src, _, split_src = pair
    text = split_src.kernel_c
    for name in ("rhs", "jac", "rhs_batch", "jac_batch", "intermediates", "dfdp", "dfdp_batch",
                 "output_derivatives"):
        assert f"/* {name}: " in text and f"_{name}_part1(" in text, name
    assert "LU plan as tables" in text
    assert "_part0(" not in whole_src.kernel_c and "LU plan as tables" not in whole_src.kernel_c


def _states(m, n, seed=1):
    rng = np.random.default_rng(seed)
    y0 = np.asarray(m.initial_state())
    return y0 * (1.0 + 0.05 * rng.standard_normal((n, y0.size)))


def test_scalar_kernels_agree_bit_for_bit(pair):
    whole, _, split, _ = pair
    p = np.asarray(whole.default_parameters())
    u = np.zeros(whole.N_INPUTS)
    for t, y in zip((0.0, 3.0, 50.0), _states(whole, 3)):
        np.testing.assert_array_equal(split.rhs(t, y, p, u), whole.rhs(t, y, p, u))
        np.testing.assert_array_equal(split.jacobian_values(t, y, p, u), whole.jacobian_values(t, y, p, u))
        np.testing.assert_array_equal(split.intermediates(t, y, p, u), whole.intermediates(t, y, p, u))
        np.testing.assert_array_equal(split.dfdp_values(t, y, p, u), whole.dfdp_values(t, y, p, u))
        for a, b in zip(split.output_derivatives(t, y, p, u), whole.output_derivatives(t, y, p, u)):
            np.testing.assert_array_equal(a, b)


def test_batch_kernels_agree(pair):
    """Batch kernels against the scalar ones, cell by cell; the split LU against the straight-line LU."""
    whole, _, split, _ = pair
    n = 37  # not a multiple of any vector width
    ys = _states(whole, n, seed=2)
    p1 = np.asarray(whole.default_parameters())
    ps = np.repeat(p1[None, :], n, axis=0) * (1.0 + 0.01 * np.random.default_rng(3).standard_normal((n, p1.size)))
    us = np.zeros((n, whole.N_INPUTS))
    y_soa, p_soa, u_soa = (np.ascontiguousarray(a.T) for a in (ys, ps, us))
    t = 2.0
    for m in (whole, split):
        f = m.rhs_batch(t, y_soa, p_soa, u_soa)
        jv = m.jacobian_batch(t, y_soa, p_soa, u_soa)
        dv = m.dfdp_batch(t, y_soa, p_soa, u_soa)
        for c in range(n):
            ref = whole.rhs(t, ys[c], ps[c], us[c])
            np.testing.assert_allclose(f[:, c], ref, rtol=1e-13, atol=1e-300)
            np.testing.assert_allclose(jv[:, c], whole.jacobian_values(t, ys[c], ps[c], us[c]), rtol=1e-13,
                                       atol=1e-300)
            np.testing.assert_allclose(dv[:, c], whole.dfdp_values(t, ys[c], ps[c], us[c]), rtol=1e-13,
                                       atol=1e-300)
    jv = whole.jacobian_batch(t, y_soa, p_soa, u_soa)
    gamma = np.linspace(0.001, 0.5, n)
    lu_whole, lu_split = whole.lu_factor_batch(gamma, jv), split.lu_factor_batch(gamma, jv)
    np.testing.assert_array_equal(lu_split, lu_whole)  # the same operations in the same order
    rhs = np.random.default_rng(4).standard_normal((whole.N_STATES, n))
    x_whole, x_split = rhs.copy(), rhs.copy()
    whole.lu_solve_batch(lu_whole, x_whole)
    split.lu_solve_batch(lu_split, x_split)
    np.testing.assert_array_equal(x_split, x_whole)
    # and the solve is a solve: (I - gamma J) x = rhs, with J assembled from the CSR values
    indptr, indices = np.asarray(whole.JAC_INDPTR), np.asarray(whole.JAC_INDICES)
    for c in (0, n - 1):
        J = np.zeros((whole.N_STATES, whole.N_STATES))
        for i in range(whole.N_STATES):
            J[i, indices[indptr[i]:indptr[i + 1]]] = jv[indptr[i]:indptr[i + 1], c]
        A = np.eye(whole.N_STATES) - gamma[c] * J
        np.testing.assert_allclose(A @ x_split[:, c], rhs[:, c], rtol=1e-9, atol=1e-9)


def test_a_compiler_crash_names_the_function_and_its_size(tmp_path, monkeypatch):
    """Issue 15: 'if gcc still fails, say which function and how large it was' (a stand-in compiler that
    crashes the way cc1 did, naming the generated rhs)."""
    from myoforge.codegen import CompileError, compile_model

    cc = tmp_path / "crashing-cc"
    cc.write_text('#!/bin/sh\nfor a in "$@"; do case "$a" in *_kernel.c) f="$a";; esac; done\n'
                  'if [ -n "$f" ]; then n=$(grep -o "mf_[A-Za-z0-9_]*_rhs(" "$f" | head -1 | tr -d "(")\n'
                  "  printf '%s: In function \\342\\200\\230%s\\342\\200\\231:\\n' \"$f\" \"$n\"\n"
                  '  echo "$f:9:1: internal compiler error: Segmentation fault"; exit 1; fi\n'
                  'exec gcc "$@"\n')
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(CompileError) as info:
        compile_model(HERE / "models" / "hh_small.cellml")
    first = str(info.value).splitlines()[0]
    assert "crashed" in first and "_rhs, " in first and " lines of C" in first, first
