"""myoforge: CellML cell models to fast compiled kernels, and muscle simulation on them.

- :mod:`myoforge.codegen`: CellML -> sympy IR -> C/Cython kernels (compiled and cached).
- :mod:`myoforge.runtime`: integrators and simulations on those kernels.
- :mod:`myoforge.models`: the bundled models' kernels, built with the package.
"""
__version__ = "0.1.0"
