"""All exception classes of :mod:`myoforge.codegen`.

Each class lists the usual causes in its docstring, so a user who sees the
name knows where to look.
"""
from __future__ import annotations

from dataclasses import dataclass


class CodegenError(Exception):
    """Base class of every error raised by the code generator."""


@dataclass(frozen=True)
class Issue:
    """One diagnostic about a model: level, where, and what to do about it."""

    level: str  # "error" or "warning"
    message: str
    file: str = ""
    component: str = ""
    variable: str = ""
    line: int | None = None

    def __str__(self) -> str:
        return self.describe()

    def describe(self, omit_file: bool = False) -> str:
        """``level: file:line: component 'c', variable 'v': message`` (``omit_file``: without the file,
        where the summary above it names it already)."""
        where = "" if omit_file else (self.file or "<model>")
        if self.line:
            where += f":{self.line}" if where else f"line {self.line}"
        if self.component:
            where += f"{': ' if where else ''}component '{self.component}'"
        if self.variable:
            where += f", variable '{self.variable}'"
        return f"{self.level}: {where}: {self.message}" if where else f"{self.level}: {self.message}"


class CellMLError(CodegenError):
    """The CellML model cannot be turned into kernels.

    Likely causes: the file is missing or not XML; it is not CellML; an
    imported file is absent; a variable is used in an ODE but has no initial
    value; the model is over- or under-constrained; a variable named as an
    input, parameter or output does not exist.  The message lists every issue
    with file, component and variable.
    """

    #: issues shown in the message; the rest are counted (a 50 MB file of broken siblings printed 4.77 M lines)
    SHOWN = 25

    def __init__(self, summary: str, issues: list[Issue] | tuple[Issue, ...] = ()):
        self.summary = summary
        self.issues = tuple(issues)
        # an issue in the file the summary names is shown without the path again
        lines = [summary] + ["  " + i.describe(omit_file=bool(i.file) and summary.startswith(f"{i.file}:"))
                             for i in self.issues[:self.SHOWN]]
        if len(self.issues) > self.SHOWN:
            kinds: dict = {}
            for i in self.issues[self.SHOWN:]:
                key = i.message[:60]
                kinds[key] = kinds.get(key, 0) + 1
            common = sorted(kinds.items(), key=lambda kv: -kv[1])[:3]
            lines.append(f"  ... and {len(self.issues) - self.SHOWN} more issues (all in .issues), most often: "
                         + "; ".join(f"{n} x '{k}...'" for k, n in common))
        super().__init__("\n".join(lines))


class UnsupportedModelError(CellMLError):
    """The model is valid CellML but of a kind this generator does not handle.

    Likely causes: the analyser classified it as DAE or NLA (algebraic loops),
    or it uses a MathML construct without a C translation.
    """


class CompileError(CodegenError):
    """The C compiler or Cython failed on generated code.

    Likely causes: no C compiler on PATH, Python headers missing, or a bug in
    the generator.  ``command`` and ``output`` carry what was run and what it
    printed.
    """

    def __init__(self, message: str, command: list[str] | str = "", output: str = ""):
        self.command = command
        self.output = output
        cmd = command if isinstance(command, str) else " ".join(command)
        super().__init__(f"{message}\ncommand: {cmd}\noutput:\n{output}")


class CacheError(CodegenError):
    """The kernel cache cannot be used for a build.

    Likely causes: the cache folder is read-only (a shared or packaged cache) or its disk is full.  A
    read-only cache still serves the models it holds; to build new ones, point ``MYOFORGE_CACHE_DIR`` to a
    writable folder.
    """


class MissingRoleError(CodegenError):
    """A role that the caller needs (the fibre's voltage and stimulus, the muscle's crossbridges) is not
    declared for the model, found before its kernels are compiled.

    Likely causes: no ``--role ROLE=component/variable`` (``roles={...}``), no ``[roles]`` table in the
    parameter file and no oxmeta annotation in the file; the message lists the candidates.
    """
