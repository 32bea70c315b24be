"""The canonical order of the IR passes (names only; see :mod:`.passes`)."""

DEFAULT_PASSES = (
    "fold_constants",
    "fix_singularities",
    "find_time_breakpoints",
    "build_jacobian",
    "plan_sparse_lu",
    "cse",
    "rewrite_for_c",
)
