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
