"""myoforge.codegen: CellML -> sympy IR -> C/Cython kernels -> compiled module.

See :mod:`myoforge.codegen.pipeline` for the stages.
"""
from .errors import CellMLError, CodegenError, CompileError, Issue, UnsupportedModelError
from .pipeline import GeneratedSources, compile_model, generate

__all__ = ["CellMLError", "CodegenError", "CompileError", "Issue", "UnsupportedModelError",
           "GeneratedSources", "compile_model", "generate"]
