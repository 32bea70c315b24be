"""The kernel module's metadata: what the runtime reads of a model besides its C functions.

Names, units and defaults of the states, parameters, inputs and outputs, the
sparsity patterns, time breakpoints, LU order and roles, as one JSON object.
The C printer embeds it in the kernel source as the string that
``<prefix>_metadata()`` returns (ASCII, so no name in a CellML file reaches any
source as code), and ``myoforge.codegen._binding.install`` reads it at import.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..passes.breakpoints import evaluate_breakpoints


def metadata_json(ir, generator: str) -> str:
    return json.dumps(metadata(ir, generator), ensure_ascii=True, sort_keys=True)


def metadata(ir, generator: str) -> dict:
    jac = ir.jacobian
    indptr = jac.indptr(ir.n_states) if jac is not None else [0] * (ir.n_states + 1)
    finite, periodic = evaluate_breakpoints(ir)
    return {
        "model": ir.name,
        "source": Path(ir.source).name,
        "generator": generator,
        "voi": {"name": ir.voi.qname, "units": ir.voi.units},
        "states": [{"name": v.qname, "units": v.units, "initial": v.value} for v in ir.states],
        "parameters": [{"name": v.qname, "units": v.units, "default": v.value} for v in ir.parameters],
        "inputs": [{"name": v.qname, "units": v.units, "builtin": d is not None, "default": v.value}
                   for v, d in zip(ir.inputs, ir.input_defaults)],
        "outputs": [{"name": v.qname, "units": v.units} for v in ir.outputs],
        "jac_indptr": indptr,
        "jac_indices": list(jac.cols) if jac is not None else [],
        "dfdp_indptr": jac.pointers(jac.p_cols, len(ir.parameters)) if jac is not None else [0] * (len(ir.parameters) + 1),
        "dfdp_indices": list(jac.p_rows) if jac is not None else [],
        "dout_indptr": jac.pointers(jac.out_rows, len(ir.outputs)) if jac is not None else [0] * (len(ir.outputs) + 1),
        "dout_indices": list(jac.out_cols) if jac is not None else [],
        # of the model's own switches (owner -1); an input's switches go with its built-in equation below
        "parameters_in_breakpoints": _parameters_in(
            ir, [b for b, o in zip(ir.breakpoints, ir.breakpoint_owners) if o == -1]
            + [e for pair, o in zip(ir.periodic_breakpoints, ir.periodic_owners) if o == -1 for e in pair]),
        "parameters_in_input_defaults": {v.qname: _parameters_in(ir, [d]) for v, d in zip(ir.inputs, ir.input_defaults)
                                         if d is not None and _parameters_in(ir, [d])},
        "time_breakpoints": finite,
        "periodic_time_breakpoints": [list(x) for x in periodic],
        "time_breakpoint_owners": list(ir.breakpoint_owners),
        "periodic_breakpoint_owners": list(ir.periodic_owners),
        "unrecognised_time_switches": list(ir.unrecognised_switches),
        "intermediates": [sym.name for sym, _ in ir.assignments],
        "lu_order": list(ir.lu.order) if ir.lu is not None else [],
        "lu_nnz": ir.lu.nnz if ir.lu is not None else 0,
        "passes": list(ir.passes_run),
        "roles": ir.roles,
        "role_candidates": {k: [list(c) for c in v] for k, v in ir.role_candidates.items()},
        "role_notes": list(ir.role_notes),
    }


def _parameters_in(ir, exprs) -> list:
    """The declared parameters that appear in ``exprs`` (sympy expressions or numbers)."""
    import sympy as sp

    found = set()
    for e in exprs:
        found |= sp.sympify(e).free_symbols
    return [v.qname for v in ir.parameters if v.symbol in found]
