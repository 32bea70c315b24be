"""All exception classes of :mod:`myoforge.runtime`."""
from __future__ import annotations


class RuntimeErrorBase(Exception):
    """Base class of every error raised by the runtime."""


class ModelNotFoundError(RuntimeErrorBase, LookupError):
    """A bundled model name is unknown, or its compiled kernels are missing.

    Likely causes: a typo in the name; the package was installed without
    building its extensions (reinstall with ``pip install .``).
    """


class IntegrationError(RuntimeErrorBase):
    """The integrator failed: step size underflow, too much work, or NaN.

    Likely causes: a parameter set that makes the model blow up (e.g. a
    negative capacitance), tolerances far too tight, or an input far outside
    the model's range.  The message gives the time, the last state by
    variable name, the inputs, and which equation first produced a NaN/inf.
    """

    def __init__(self, message, t=None, state=None, inputs=None, culprit=None):
        self.t = t
        self.state = state or {}
        self.inputs = inputs or {}
        self.culprit = culprit
        lines = [message]
        if t is not None:
            lines.append(f"  at t = {t!r}")
        if culprit:
            lines.append(f"  first non-finite rate: {culprit}")
        if self.inputs:
            lines.append("  inputs: " + ", ".join(f"{k} = {v:.6g}" for k, v in self.inputs.items()))
        if self.state:
            lines.append("  last state:")
            lines += [f"    {k} = {v:.10g}" for k, v in self.state.items()]
        super().__init__("\n".join(lines))
