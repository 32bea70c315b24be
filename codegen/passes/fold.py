"""Constant folding: substitute every non-parameter constant and evaluate.

Computed constants that end up with no free symbols become numbers and are
propagated; assignments that no rate, output or Jacobian needs are dropped.
"""
from __future__ import annotations

import sympy as sp

from ..errors import CodegenError
from ..ir import dependency_order


DOUBLE_MAX = 1.7976931348623157e308
DOUBLE_TINY = 2.2250738585072014e-308  # smallest normal double


def out_of_double_range(expr) -> list:
    """The numbers in ``expr`` that a C double cannot hold (overflow to inf, or underflow below normal)."""
    bad = []
    for a in expr.atoms(sp.Number):
        if a.is_zero or not a.is_finite:
            continue
        m = abs(sp.Float(a, 17))
        if m > DOUBLE_MAX or m < DOUBLE_TINY:
            bad.append(a)
    return bad


EXP_OVERFLOW = 709.0  # exp(x) overflows a double above 709.78; exp(-x) is then below 1e-308 of 1


def _without_overflowing_exponentials(expr, values):
    """``expr`` folded where exponentials of constant arguments beyond double range cancel analytically, else
    None.  A GHK flux P z (c_i - c_o e^z) / (1 - e^z) with a constant z = 2184.7 (a model whose units make z
    1000x too large) holds e^z in numerator and denominator: folded, the numbers are 1e948 and 1e-945 and the
    C code computes inf/inf.  Here each such e^z is 1/W (e^-z = W) with W -> 0: the rational function in W is
    cancelled and evaluated at W = 0, which is the value to double precision (W < 1e-308 of every term it is
    added to); P z c_o in the example.  Where W = 0 leaves a 0/0, or numbers beyond double range remain, None."""
    small, by_argument = {}, {}
    for e in expr.atoms(sp.exp):  # sp.exp and its subclasses (the IR's Exp): one W per argument's value
        arg = e.args[0].xreplace(values)
        if not arg.is_number or not arg.is_real:
            continue
        a = float(arg)
        if abs(a) > EXP_OVERFLOW:
            w = by_argument.setdefault(abs(a), sp.Dummy("W"))
            small[e] = (1 / w) if a > 0 else w
    if not small:
        return None
    ws = list(by_argument.values())
    try:
        rational = sp.cancel(sp.together(expr.xreplace(small)), *ws)
        num, den = sp.fraction(rational)
        limit_num, limit_den = num.subs({w: 0 for w in ws}), den.subs({w: 0 for w in ws})
    except (sp.PolynomialError, TypeError, ValueError):
        return None
    if limit_den == 0 or limit_den.is_zero:
        return None
    folded = (limit_num / limit_den).xreplace(values)
    if out_of_double_range(folded) or folded.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
        return None
    return folded


def fold_constants(ir):
    """Substitute the constants and evaluate; an expression whose folded form would hold a number beyond
    double range (sympy distributes (y/K)**85 into K**-85 * y**85) keeps its constants as named values
    (``ir.constants``, printed as literals), so nothing folds to inf or to a silent 0."""
    values = {s: sp.Float(v, 17) if not float(v).is_integer() else sp.Integer(int(v))
              for s, v in ir.constants.items()}
    kept: dict = {}

    def fold(sym_name, expr):
        folded = expr.xreplace(values)
        if not out_of_double_range(folded):
            return folded
        rescued = _without_overflowing_exponentials(expr, values)
        if rescued is not None:
            return rescued
        # keep every constant of this expression a named value: no numeric coefficient is formed
        for s in expr.free_symbols & values.keys():
            if out_of_double_range(values[s]):
                raise CodegenError(f"{sym_name}: the constant {s.name} = {values[s]} is beyond the range of a "
                                   "C double")
            kept[s] = float(values[s])
        return expr

    assignments = []
    for sym, expr in ir.assignments:
        expr = fold(sym.name, expr)
        if not expr.free_symbols and expr.is_number:
            values[sym] = sp.Float(expr.evalf(17), 17) if not expr.is_Integer else expr
            if out_of_double_range(values[sym]):
                raise CodegenError(f"{sym.name} evaluates to {values[sym]}, beyond the range of a C double")
            continue
        assignments.append((sym, expr))
    rates = tuple(fold(f"the rate of {v.qname}", e) for v, e in zip(ir.states, ir.rates))
    defaults = tuple(None if e is None else fold("an input default", e) for e in ir.input_defaults)
    output_syms = [v.symbol for v in ir.outputs]
    outputs_folded = {s: values[s] for s in output_syms if s in values}
    # Outputs folded to numbers stay as trivial assignments so the outputs kernel can return them.
    needed = dependency_order(assignments, list(rates) + output_syms)
    needed += [(s, v) for s, v in outputs_folded.items()]
    order = {s: i for i, (s, _) in enumerate(ir.assignments)}
    needed.sort(key=lambda se: order[se[0]])
    return ir.replace(assignments=tuple(needed), rates=rates, input_defaults=defaults, constants=kept)
