"""Constant folding: substitute every non-parameter constant and evaluate.

Computed constants that end up with no free symbols become numbers and are
propagated; assignments that no rate, output or Jacobian needs are dropped.
"""
from __future__ import annotations

import sympy as sp

from ..ir import dependency_order


def fold_constants(ir):
    values = {s: sp.Float(v, 17) if not float(v).is_integer() else sp.Integer(int(v))
              for s, v in ir.constants.items()}
    assignments = []
    for sym, expr in ir.assignments:
        expr = expr.xreplace(values)
        if not expr.free_symbols and expr.is_number:
            values[sym] = sp.Float(expr.evalf(17), 17) if not expr.is_Integer else expr
            continue
        assignments.append((sym, expr))
    rates = tuple(e.xreplace(values) for e in ir.rates)
    defaults = tuple(None if e is None else e.xreplace(values) for e in ir.input_defaults)
    output_syms = [v.symbol for v in ir.outputs]
    outputs_folded = {s: values[s] for s in output_syms if s in values}
    # Outputs folded to numbers stay as trivial assignments so the outputs kernel can return them.
    needed = dependency_order(assignments, list(rates) + output_syms)
    needed += [(s, v) for s, v in outputs_folded.items()]
    order = {s: i for i, (s, _) in enumerate(ir.assignments)}
    needed.sort(key=lambda se: order[se[0]])
    return ir.replace(assignments=tuple(needed), rates=rates, input_defaults=defaults, constants={})
