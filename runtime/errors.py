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


class ModelRoleError(RuntimeErrorBase, ValueError):
    """A simulation needs a model role (membrane potential, stimulus, ...) the kernel module does not declare.

    Roles are declared when the kernels are generated: ``--role voltage=comp/var`` on the command
    line, ``roles={"voltage": "comp/var"}`` in :func:`myoforge.codegen.compile_model`, a ``[roles]``
    table in the parameter file, or the file's own oxmeta annotations.  Nothing is guessed from names.
    """

    def __init__(self, model: str, role: str, candidates=None, needed_for: str = "", notes=()):
        self.model, self.role, self.candidates = model, role, list(candidates or [])
        why = f" (needed for {needed_for})" if needed_for else ""
        lines = [f"{model}: the kernel module declares no '{role}' role{why}; declare it when generating: "
                 f"--role {role}=component/variable, roles={{'{role}': ...}} in compile_model, or a [roles] "
                 "table in the parameter file"]
        if self.candidates:
            shown = ", ".join(f"{n} [{u}]" for n, u in self.candidates[:12])
            more = f" and {len(self.candidates) - 12} more" if len(self.candidates) > 12 else ""
            lines.append(f"  candidates (units that convert): {shown}{more}")
        elif candidates is not None:
            lines.append("  no variable of the model has units that convert for this role")
        lines += [f"  note: {n}" for n in notes]
        super().__init__("\n".join(lines))


class DamagedFileError(RuntimeErrorBase, ValueError):
    """A checkpoint or MURF-cache file cannot be read back as it was written.

    Likely causes: the file was cut short (a full disk, a copy interrupted), changed on disk (its checksum
    no longer matches), or is not a file myoforge wrote.  A damaged MURF-cache entry is run again; a damaged
    checkpoint must be removed (run without ``--resume``, or delete it).
    """


class SeriesError(IntegrationError):
    """A step of :meth:`.mechanics.Mechanics.quasi_static_series` failed; ``forces`` and ``solution`` hold
    the steps before it, ``step`` is the one that failed."""

    def __init__(self, message, forces, solution, step):
        super().__init__(message)
        self.forces, self.solution, self.step = forces, solution, step


class FitError(RuntimeErrorBase, ValueError):
    """A fit that cannot be set up as asked; the message names the option or variable."""


class SensitivityError(RuntimeErrorBase, ValueError):
    """A sensitivity that cannot be computed as asked; the message says which and why."""


class ConfigError(RuntimeErrorBase, ValueError):
    """A muscle configuration (TOML) that cannot be used as written; the message names the file, the key
    and the reason."""


class FibreGrowthError(RuntimeErrorBase, ValueError):
    """The muscle's fibres cannot be grown as configured (seeds outside the mesh, a growth that does not
    reach the ends); the message says which fibre and why."""
