"""Printers: IR -> source text.  One class or function per target; no semantics here.

The names below are loaded on first use, so that importing :mod:`.cython` or :mod:`.text` (the wrapper, which
a build prints before anything else) does not import sympy with :mod:`.c`."""
import importlib

_WHERE = {"CKernelPrinter": "c", "KernelSource": "c", "c_identifier": "c", "comment_safe": "text",
          "c_string_literals": "text", "metadata": "metadata", "metadata_json": "metadata",
          "wrapper_source": "cython"}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
