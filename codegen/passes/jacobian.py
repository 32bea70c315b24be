"""The analytic Jacobian df/dy by the chain rule through the intermediates.

Forward mode over the assignment list: for each intermediate ``a_k = g_k``
(in dependency order) and each state ``y_j`` it depends on,

    d a_k/d y_j = dg_k/dy_j + sum_m dg_k/da_m * d a_m/d y_j

is a new named assignment, and ``J_ij`` of rate ``f_i`` is built the same way.
Nothing is substituted into anything, so expressions stay as small as the
model's own equations (substituting every intermediate into the RHS first is
what makes other tools slow and produces inf/NaN from huge expressions).  The
sparsity pattern is the set of entries whose expression is not identically 0.

The declared parameters are columns of the same forward pass, so df/dp (for
forward sensitivities, :mod:`myoforge.runtime.sensitivity`) shares every
intermediate derivative with the Jacobian, and so do the derivatives of the
declared outputs with respect to states and parameters.
"""
from __future__ import annotations

import sympy as sp

from ..ir import Jacobian


def _sanitise(name: str) -> str:
    return name.replace("/", ".")


class _Power(sp.Function):
    """b**e with a constant, non-integer e, differentiated as e*b**(e - 1) (see :func:`_diff`)."""

    nargs = 2

    def fdiff(self, argindex=1):
        if argindex != 1:
            raise sp.ArgumentIndexError(self, argindex)
        b, e = self.args
        return e * _Power(b, e - 1)


def _is_constant_power(e) -> bool:
    return e.is_Pow and e.exp.is_number and not e.exp.is_integer


_STEPS = (sp.floor, sp.ceiling)


def _is_step_derivative(e) -> bool:
    return ((isinstance(e, sp.Subs) and isinstance(e.expr, sp.Derivative) and isinstance(e.expr.expr, _STEPS))
            or (isinstance(e, sp.Derivative) and isinstance(e.expr, _STEPS)))


def _diff(expr, s):
    """d expr/d s, with powers b**e (constant, non-integer e) differentiated as e*b**(e-1)*db.

    sympy writes d/dy (a y)**2.5 as 2.5 (a y)**2.5 / y, which is 0 * inf = NaN at y = 0 where the
    function and its derivative are finite (a metabolic state starting at 0 then fails under CVODE).

    floor, ceiling and sign are piecewise constant: their derivative is 0 between their jumps (sympy leaves
    an unprintable ``Derivative(floor(x), x)`` or a DiracDelta), and ``Mod(a, b)`` is differentiated as
    ``a - b*floor(a/b)``.  They meet a parameter in a periodic stimulus, ``floor(t/period)``: the run cuts at
    those jumps, and a parameter that moves them is refused for sensitivities by the runtime."""
    if expr.has(sp.Mod, *_STEPS, sp.sign):
        masked = expr.replace(sp.Mod, lambda a, b: a - b * sp.floor(a / b)) if expr.has(sp.Mod) else expr
        d = _diff_powers(masked, s)
        d = d.replace(_is_step_derivative, lambda e: sp.Integer(0))
        d = d.replace(lambda e: isinstance(e, sp.Subs) and e.expr == 0, lambda e: sp.Integer(0))
        return d.replace(sp.DiracDelta, lambda *args: sp.Integer(0))
    return _diff_powers(expr, s)


def _diff_powers(expr, s):
    if not expr.has(sp.Pow) or not any(_is_constant_power(p) for p in expr.atoms(sp.Pow)):
        return sp.diff(expr, s)
    masked = expr.replace(_is_constant_power, lambda p: _Power(p.base, p.exp))
    d = sp.diff(masked, s)
    return d.replace(lambda e: isinstance(e, _Power), lambda e: sp.Pow(e.args[0], e.args[1]))


def _gradient(expr, grads, sidx, states, make_symbol):
    """Sparse gradient {j: expr} of ``expr`` w.r.t. the columns ``states`` (states, then parameters)."""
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
            term += _diff(expr, states[j])
        for s in fs:
            g = grads.get(s)
            if g is None or j not in g:
                continue
            if s not in partial_cache:
                partial_cache[s] = _diff(expr, s)
            if partial_cache[s] != 0:
                term += partial_cache[s] * g[j]
        if term != 0:
            out[j] = make_symbol(j, term)
    return out


def build_jacobian(ir):
    states = ir.state_symbols
    n = len(states)
    columns = states + [v.symbol for v in ir.parameters]
    cidx = {s: i for i, s in enumerate(columns)}
    grads: dict = {}
    derivatives = []

    for sym, expr in ir.assignments:
        def make(j, term, sym=sym):
            if term.is_Atom:
                return term
            d = sp.Symbol(f"d[{_sanitise(sym.name)}]/d[{_sanitise(columns[j].name)}]", real=True)
            derivatives.append((d, term))
            return d

        g = _gradient(expr, grads, cidx, columns, make)
        if g:
            grads[sym] = g

    rows, cols, values = [], [], []
    p_entries = []
    for i, rate in enumerate(ir.rates):
        g = _gradient(rate, grads, cidx, columns, lambda j, term: term)
        for j in sorted(g):
            if j < n:
                rows.append(i)
                cols.append(j)
                values.append(g[j])
            else:
                p_entries.append((j - n, i, g[j]))
    p_entries.sort(key=lambda e: (e[0], e[1]))
    out_rows, out_cols, out_values = [], [], []
    for k, v in enumerate(ir.outputs):
        s = v.symbol
        g = {cidx[s]: sp.Integer(1)} if s in cidx else grads.get(s, {})
        for j in sorted(g):
            out_rows.append(k)
            out_cols.append(j)
            out_values.append(g[j])
    jac = Jacobian(tuple(derivatives), tuple(rows), tuple(cols), tuple(values),
                   tuple(e[1] for e in p_entries), tuple(e[0] for e in p_entries), tuple(e[2] for e in p_entries),
                   tuple(out_rows), tuple(out_cols), tuple(out_values))
    return ir.replace(jacobian=jac)
