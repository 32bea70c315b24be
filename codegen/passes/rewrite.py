"""Rewrites for accurate, fast C: ``exp(x) - 1 -> expm1(x)``, ``log(1 + x) -> log1p(x)``,
small integer powers to products.  Uses sympy's own ``sympy.codegen.rewriting``
optimisations rather than hand-written ones.
"""
from __future__ import annotations

from sympy.codegen.rewriting import create_expand_pow_optimization, expm1_opt, log1p_opt, optimize

OPTIMIZATIONS = [expm1_opt, log1p_opt, create_expand_pow_optimization(4)]


def _opt(e):
    if e is None or e.is_Atom:
        return e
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
