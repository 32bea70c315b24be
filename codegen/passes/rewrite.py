"""Rewrites for accurate, fast C: ``exp(x) - 1 -> expm1(x)``, ``log(1 + x) -> log1p(x)``,
small integer powers to products.  Uses sympy's own ``sympy.codegen.rewriting``
optimisations rather than hand-written ones.
"""
from __future__ import annotations

import sympy as sp
from sympy.codegen.rewriting import create_expand_pow_optimization, expm1_opt, log1p_opt, optimize

from ..functions import IfElse

OPTIMIZATIONS = [expm1_opt, log1p_opt, create_expand_pow_optimization(4)]


def _opt(e):
    """Optimise arithmetic subtrees; rebuild around conditions, which sympy's rewrites do not take."""
    if e is None or e.is_Atom:
        return e
    if isinstance(e, sp.core.relational.Relational):
        return type(e)(_opt(e.lhs), _opt(e.rhs), evaluate=False)
    if isinstance(e, sp.logic.boolalg.BooleanFunction):
        return e.func(*[_opt(a) for a in e.args])
    if e.has(IfElse) or e.atoms(sp.core.relational.Relational):
        return e.func(*[_opt(a) for a in e.args], evaluate=False) if e.is_Add or e.is_Mul else e.func(*[_opt(a) for a in e.args])
    return optimize(e, OPTIMIZATIONS)


def rewrite_for_c(ir):
    assignments = tuple((s, _opt(e)) for s, e in ir.assignments)
    rates = tuple(_opt(e) for e in ir.rates)
    jac = ir.jacobian
    if jac is not None:
        jac = jac.__class__(tuple((s, _opt(e)) for s, e in jac.derivatives), jac.rows, jac.cols,
                            tuple(_opt(e) for e in jac.values))
    defaults = tuple(_opt(e) for e in ir.input_defaults)
    return ir.replace(assignments=assignments, rates=rates, jacobian=jac, input_defaults=defaults)
