"""The analytic Jacobian df/dy by the chain rule through the intermediates.

Forward mode over the assignment list: for each intermediate ``a_k = g_k``
(in dependency order) and each state ``y_j`` it depends on,

    d a_k/d y_j = dg_k/dy_j + sum_m dg_k/da_m * d a_m/d y_j

is a new named assignment, and ``J_ij`` of rate ``f_i`` is built the same way.
Nothing is substituted into anything, so expressions stay as small as the
model's own equations (substituting every intermediate into the RHS first is
what makes other tools slow and produces inf/NaN from huge expressions).  The
sparsity pattern is the set of entries whose expression is not identically 0.
"""
from __future__ import annotations

import sympy as sp

from ..ir import Jacobian


def _sanitise(name: str) -> str:
    return name.replace("/", ".")


def _gradient(expr, own_states, grads, sidx, states, make_symbol):
    """Sparse gradient {j: expr} of ``expr`` w.r.t. the states."""
    fs = expr.free_symbols
    partial_cache = {}
    cols: set[int] = set()
    for s in fs:
        if s in sidx:
            cols.add(sidx[s])
        elif s in grads:
            cols |= grads[s].keys()
    out = {}
    for j in sorted(cols):
        term = sp.Integer(0)
        if states[j] in fs:
            term += sp.diff(expr, states[j])
        for s in fs:
            g = grads.get(s)
            if g is None or j not in g:
                continue
            if s not in partial_cache:
                partial_cache[s] = sp.diff(expr, s)
            if partial_cache[s] != 0:
                term += partial_cache[s] * g[j]
        if term != 0:
            out[j] = make_symbol(j, term)
    return out


def build_jacobian(ir):
    states = ir.state_symbols
    sidx = {s: i for i, s in enumerate(states)}
    grads: dict = {}
    derivatives = []

    for sym, expr in ir.assignments:
        def make(j, term, sym=sym):
            if term.is_Atom:
                return term
            d = sp.Symbol(f"d[{_sanitise(sym.name)}]/d[{_sanitise(states[j].name)}]", real=True)
            derivatives.append((d, term))
            return d

        g = _gradient(expr, states, grads, sidx, states, make)
        if g:
            grads[sym] = g

    rows, cols, values = [], [], []
    for i, rate in enumerate(ir.rates):
        g = _gradient(rate, states, grads, sidx, states, lambda j, term: term)
        for j in sorted(g):
            rows.append(i)
            cols.append(j)
            values.append(g[j])
    jac = Jacobian(tuple(derivatives), tuple(rows), tuple(cols), tuple(values))
    return ir.replace(jacobian=jac)
