"""One joint common-subexpression elimination over RHS, Jacobian and outputs.

After this pass ``ir.assignments`` holds every definition (model
intermediates, chain-rule derivatives and CSE temporaries) in dependency
order, the Jacobian's ``derivatives`` are folded into it, and rates and
Jacobian values refer to them.  Each printed kernel takes only the
definitions its results need.
"""
from __future__ import annotations

import sympy as sp

from ..ir import topological_sort


def eliminate_common_subexpressions(ir):
    definitions = list(ir.assignments)
    jac = ir.jacobian
    if jac is not None:
        definitions += list(jac.derivatives)
    n_def = len(definitions)
    exprs = [e for _, e in definitions] + list(ir.rates)
    if jac is not None:
        exprs += list(jac.values) + list(jac.p_values) + list(jac.out_values)
    temps = sp.numbered_symbols("cse", real=True)
    replacements, reduced = sp.cse(exprs, symbols=temps, order="none")
    new_defs = list(replacements) + [(s, reduced[k]) for k, (s, _) in enumerate(definitions)]
    new_defs = topological_sort(new_defs, label=lambda s: s.name)
    rates = tuple(reduced[n_def:n_def + len(ir.rates)])
    if jac is not None:
        k0 = n_def + len(ir.rates)
        k1 = k0 + jac.nnz
        k2 = k1 + jac.p_nnz
        jac = jac.with_values(reduced[k0:k1], reduced[k1:k2], reduced[k2:])
    return ir.replace(assignments=tuple(new_defs), rates=rates, jacobian=jac)
