"""Rewrites for accurate, fast C: ``exp(x) - 1 -> expm1(x)``, ``log(1 + x) -> log1p(x)``,
small integer powers to products.  Uses sympy's own ``sympy.codegen.rewriting``
optimisations rather than hand-written ones.
"""
from __future__ import annotations

import sympy as sp
from sympy.codegen.cfunctions import expm1, log1p
from sympy.codegen.rewriting import FuncMinusOneOptim, ReplaceOptim, create_expand_pow_optimization, optimize

from ..functions import Exp, IfElse


class _MinusOneNoFactor(FuncMinusOneOptim):
    """sympy's ``f(x) - 1 -> fm1(x)`` rewrite without its second try on ``expr.factor()``.

    sympy's ``expm1_opt`` also rewrites the factored expression and keeps the
    cheaper; factoring treats ``exp(1132 - 4*t)`` as a polynomial of huge
    degree in ``exp(t)`` and did not finish in minutes (Cloutier 2009).  The
    IR's terms are as the model wrote them, so the direct rewrite is the one
    that matters.
    """

    def __call__(self, expr):
        return ReplaceOptim.__call__(self, expr)


_u = sp.Wild("u")
OPTIMIZATIONS = [
    _MinusOneNoFactor(Exp, expm1),
    _MinusOneNoFactor(sp.exp, expm1),
    # log(1 + x) -> log1p(x), as sympy's log1p_opt but without its factor() of every log argument
    ReplaceOptim(lambda e: isinstance(e, sp.log), lambda e: e.replace(sp.log(_u + 1), log1p(_u))),
    create_expand_pow_optimization(4),
]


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
        jac = jac.with_values([_opt(e) for e in jac.values], [_opt(e) for e in jac.p_values],
                              [_opt(e) for e in jac.out_values], [(s, _opt(e)) for s, e in jac.derivatives])
    defaults = tuple(_opt(e) for e in ir.input_defaults)
    return ir.replace(assignments=assignments, rates=rates, jacobian=jac, input_defaults=defaults)
