"""Forward sensitivities of a single cell: dy/dq for parameters and initial values, on CVODES.

For a parameter ``q = p_k`` the sensitivity ``s = dy/dq`` obeys

    ds/dt = J(t, y) s + df/dp_k(t, y),        s(t0) = 0,

and for the initial value of state ``j``, ``ds/dt = J s`` with ``s(t0) = e_j``.
``J`` is the kernel's analytic sparse Jacobian and ``df/dp`` its generated
sparse parameter derivative (one chain rule and one CSE with the Jacobian,
:mod:`myoforge.codegen.passes.jacobian`), so nothing is differenced.  CVODES
integrates all sensitivities with the states (simultaneous or staggered
corrector, error-controlled by default), restarted at every protocol edge and
time breakpoint as the plain run is: the edges are fixed times, so the
sensitivities are continuous across them.

What is refused, and why:

- a parameter that moves one of the model's own time breakpoints (a stimulus
  period written into the equations): the trajectory's derivative then has a
  jump at the moving edge that forward sensitivities do not carry;
- a parameter of an input's built-in equation while the input follows it (the
  generated df/dp is of the rates for fixed inputs);
- a constant the kernel folded: it is not a parameter (compile with
  ``parameters=[...]`` or ``"all"``).

``CellResult.sensitivity(var, wrt)`` adds the output derivatives
(d out/dy s + d out/dp) for outputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import SensitivityError  # noqa: F401 - importable from here too
from .protocols import Builtin

METHODS = ("simultaneous", "staggered")


def sensitivities_available() -> bool:
    """Whether the CVODE backend was built against CVODES (forward sensitivities)."""
    try:
        from . import _cvode
    except ImportError:
        return False
    return bool(getattr(_cvode, "HAS_SENSITIVITIES", False))


@dataclass
class SensitivityPlan:
    """What the C solver needs: per sensitivity a parameter index (-1: an initial value), its scale and s0."""

    names: tuple
    param: np.ndarray
    pbar: np.ndarray
    s0: np.ndarray
    method: str
    error_control: bool
    s_out: np.ndarray | None = None

    def arguments(self, n_out: int) -> dict:
        """Fresh arrays for one solve (the solver overwrites ``s0`` and fills ``s_out``)."""
        self.s_out = np.zeros((n_out, len(self.names), self.s0.shape[1]))
        return {"param": self.param, "pbar": self.pbar, "s0": self.s0.copy(), "s_out": self.s_out,
                "staggered": self.method == "staggered", "error_control": self.error_control}


def plan_sensitivities(kernel, names, p, y0, proto_list, backend="auto", method="simultaneous",
                       error_control=True) -> SensitivityPlan:
    """Check and resolve ``names`` (parameters, or states for their initial values) for ``kernel``."""
    mod = kernel.module
    if isinstance(names, str):
        names = [names]
    names = list(names)
    if not names:
        raise SensitivityError("sensitivities: give at least one parameter or state name")
    if len(set(names)) != len(names):
        raise SensitivityError(f"sensitivities: a name is given twice in {names}")
    if method not in METHODS:
        raise SensitivityError(f"sensitivity_method must be one of {METHODS}, got {method!r}")
    if backend not in ("auto", "cvode"):
        raise SensitivityError(f"sensitivities are integrated by CVODES; backend={backend!r} cannot (use 'auto' "
                               "or 'cvode')")
    if not sensitivities_available():
        raise SensitivityError("sensitivities need the CVODE backend built against SUNDIALS' CVODES (Debian: "
                               "apt-get install libsundials-dev, then reinstall myoforge); this build has none")
    if not hasattr(mod, "DFDP_INDPTR"):
        raise SensitivityError(f"{kernel.name}: this kernel module was generated without df/dp (an older "
                               "generator); compile the model again")
    builtin_inputs = {kernel.input_names[k] for k, pr in enumerate(proto_list) if isinstance(pr, Builtin)}
    moves = set(getattr(mod, "PARAMETERS_IN_BREAKPOINTS", ()))
    in_defaults = getattr(mod, "PARAMETERS_IN_INPUT_DEFAULTS", {})
    param, pbar = [], []
    s0 = np.zeros((len(names), kernel.n_states))
    for i, name in enumerate(names):
        if name in kernel.parameter_names:
            k = kernel.parameter_names.index(name)
            if name in moves:
                raise SensitivityError(f"{kernel.name}: the parameter '{name}' moves a time breakpoint of the "
                                       "model's own equations (a switch in time); forward sensitivities do not "
                                       "carry the jump that moving edge makes")
            drives = [inp for inp, params in in_defaults.items() if name in params and inp in builtin_inputs]
            if drives:
                raise SensitivityError(f"{kernel.name}: the parameter '{name}' enters the built-in equation of "
                                       f"the input {drives[0]}, which this run follows; its sensitivity through "
                                       "that input is not generated: drive the input by a protocol instead")
            param.append(k)
            pbar.append(abs(p[k]) or 1.0)
        elif name in kernel.state_names:
            j = kernel.state_names.index(name)
            param.append(-1)
            pbar.append(abs(y0[j]) or 1.0)
            s0[i, j] = 1.0
        else:
            hint = ""
            if "/" in name:
                hint = (" (a constant the generator folded: compile the model with it among parameters=[...], "
                        "or parameters='all' / --all-parameters)")
            raise SensitivityError(f"{kernel.name}: no sensitivity to '{name}': neither a parameter nor a state "
                                   "of this kernel"
                                   f"{hint}; parameters: {', '.join(kernel.parameter_names) or 'none'}")
    return SensitivityPlan(tuple(names), np.array(param, dtype=np.int32), np.array(pbar, dtype=float), s0,
                           method, bool(error_control))
