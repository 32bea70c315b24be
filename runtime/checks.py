"""Checks and failure diagnosis shared by the single cell and the fibre.

``check_number`` and ``check_size`` refuse bad arguments before any work, naming the argument or the
option that sets a size; ``culprit`` names what went wrong at a failure point, by re-evaluating the model
there with every intermediate kept (as Myokit does).
"""
from __future__ import annotations

import numpy as np

MAX_RESULT_BYTES = 4 * 2**30  # what one result may hold before we refuse to allocate it


def check_number(name, value, positive=False, nonnegative=False):
    """A finite number (positive / non-negative where asked), else a ValueError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and v <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if nonnegative and v < 0:
        raise ValueError(f"{name} must be zero or positive, got {value!r}")
    return v


def check_size(nbytes, what, option, limit=None):
    """Refuse, before allocating, a result larger than ``limit`` bytes, naming the option that sets its size."""
    limit = MAX_RESULT_BYTES if limit is None else limit
    if nbytes > limit:
        raise ValueError(f"{what} would need {nbytes / 2**30:.3g} GiB (limit {limit / 2**30:.3g} GiB); "
                         f"increase {option}")


def first_bad_intermediate(kernel, t, y, p, u) -> str:
    """', where the first non-finite intermediate is comp/var = nan' (the model re-evaluated at the failure
    point with every intermediate kept, as Myokit does), or '' if the kernel has no debug evaluation."""
    f = getattr(kernel.module, "intermediates", None)
    if f is None:
        return ""
    with np.errstate(all="ignore"):
        values = f(float(t), np.ascontiguousarray(y, dtype=float), np.ascontiguousarray(p, dtype=float),
                   np.ascontiguousarray(u, dtype=float))
    names = kernel.module.INTERMEDIATE_NAMES
    # the model's own variables (component/variable), not the generator's common subexpressions
    bad = [i for i in np.flatnonzero(~np.isfinite(values)) if "/" in names[i]]
    if not bad:
        return ""
    return f", from the first non-finite intermediate {names[bad[0]]} = {float(values[bad[0]])!r}"


def culprit(kernel, t, y, p, u) -> str:
    """What went wrong at (t, y), by name: a non-finite state, the first non-finite rate with the first
    non-finite intermediate behind it, or (none non-finite) the largest rate.  The model is re-evaluated
    there, as Myokit does; the single cell and the fibre's failure reports both use it."""
    y = np.ascontiguousarray(y, dtype=float)
    p = np.ascontiguousarray(p, dtype=float)
    u = np.ascontiguousarray(u, dtype=float)
    if not np.all(np.isfinite(y)):
        return f"the state {kernel.state_names[int(np.argmax(~np.isfinite(y)))]} itself is non-finite"
    with np.errstate(all="ignore"):
        rates = kernel.module.rhs(float(t), y, p, u)
    bad = [kernel.state_names[i] for i in range(kernel.n_states) if not np.isfinite(rates[i])]
    if bad:
        return f"d({bad[0]})/dt" + first_bad_intermediate(kernel, float(t), y, p, u)
    big = int(np.argmax(np.abs(rates)))
    return f"none non-finite; largest rate d({kernel.state_names[big]})/dt = {rates[big]:.3g}"
