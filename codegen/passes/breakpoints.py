"""Find the times at which piecewise expressions in the variable of integration switch.

A relational ``g(t) op h(t)`` whose difference is linear in ``t`` with numeric
coefficients gives one breakpoint.  The runtime stops and restarts the
integrator there, so no step straddles a stimulus edge.
"""
from __future__ import annotations

import sympy as sp


def _collect(expr, t, out):
    for rel in expr.atoms(sp.core.relational.Relational):
        diff = rel.lhs - rel.rhs
        if diff.free_symbols != {t}:
            continue
        a = sp.diff(diff, t)
        if not a.is_number or a == 0:
            continue
        root = -(diff.subs(t, 0)) / a
        if root.is_number:
            out.add(float(root))


def find_time_breakpoints(ir):
    t = ir.voi.symbol
    found: set[float] = set()
    for _, e in ir.assignments:
        _collect(e, t, found)
    for e in ir.rates:
        _collect(e, t, found)
    for e in ir.input_defaults:
        if e is not None:
            _collect(e, t, found)
    return ir.replace(breakpoints=tuple(sorted(found)))
