"""IR -> IR passes.  Each is a small function ``pass(ir) -> ir``, switchable by name.

The default order is :data:`DEFAULT_PASSES`; :func:`run_passes` runs a subset
and records which ran (``ir.passes_run``), so a kernel's metadata says how it
was made.
"""
from __future__ import annotations

import time

from .breakpoints import find_time_breakpoints
from .cse import eliminate_common_subexpressions
from .fold import fold_constants
from .jacobian import build_jacobian
from .rewrite import rewrite_for_c
from .sparse_lu import plan_sparse_lu
from .singularities import fix_singularities

PASSES = {
    "fold_constants": fold_constants,
    "fix_singularities": fix_singularities,
    "find_time_breakpoints": find_time_breakpoints,
    "build_jacobian": build_jacobian,
    "plan_sparse_lu": plan_sparse_lu,
    "cse": eliminate_common_subexpressions,
    "rewrite_for_c": rewrite_for_c,
}
from ..pass_order import DEFAULT_PASSES  # noqa: E402

assert tuple(PASSES) == DEFAULT_PASSES


def run_passes(ir, passes=DEFAULT_PASSES, timings: dict | None = None):
    """Run ``passes`` (names, in the canonical order) on ``ir``."""
    unknown = set(passes) - set(PASSES)
    if unknown:
        raise ValueError(f"unknown passes: {sorted(unknown)}; known: {list(PASSES)}")
    for name in DEFAULT_PASSES:
        if name not in passes:
            continue
        t0 = time.perf_counter()
        ir = PASSES[name](ir)
        ir = ir.replace(passes_run=ir.passes_run + (name,))
        if timings is not None:
            timings[name] = time.perf_counter() - t0
    return ir


__all__ = ["PASSES", "DEFAULT_PASSES", "run_passes"] + list(PASSES)
