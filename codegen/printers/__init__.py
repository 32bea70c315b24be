"""Printers: IR -> source text.  One class or function per target; no semantics here."""
from .c import CKernelPrinter, KernelSource, c_identifier, comment_safe
from .cython import wrapper_source
from .metadata import metadata, metadata_json

__all__ = ["CKernelPrinter", "KernelSource", "c_identifier", "comment_safe", "metadata", "metadata_json",
           "wrapper_source"]
