"""Printers: IR -> source text.  One class or function per target; no semantics here."""
from .c import CKernelPrinter, KernelSource, c_identifier, comment_safe
from .cython import metadata, wrapper_source

__all__ = ["CKernelPrinter", "KernelSource", "c_identifier", "comment_safe", "metadata", "wrapper_source"]
