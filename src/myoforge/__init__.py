"""myoforge: CellML cell models to fast compiled kernels, and muscle simulation on them.

The everyday names are here, loaded on first use (``import myoforge`` itself imports neither sympy,
libcellml nor SciPy)::

    import myoforge
    kernel = myoforge.Kernel("shorten_fast")                       # or myoforge.compile_model("my.cellml")
    result = myoforge.simulate(kernel, 500.0)
    fibre = myoforge.simulate_fibre("shorten_fast", 10.0, length=4.0, dx=0.125)

- :mod:`myoforge.codegen`: CellML -> sympy IR -> C/Cython kernels (compiled and cached).
- :mod:`myoforge.runtime`: integrators and simulations on those kernels.
- :mod:`myoforge.models`: the bundled models' kernels, built with the package.
"""
__version__ = "0.1.0"

# name -> (module, attribute): resolved by __getattr__ on first use
_EVERYDAY = {
    "compile_model": ("myoforge.codegen", "compile_model"),
    "CodegenError": ("myoforge.codegen.errors", "CodegenError"),
    "CellMLError": ("myoforge.codegen.errors", "CellMLError"),
    "CompileError": ("myoforge.codegen.errors", "CompileError"),
    "Kernel": ("myoforge.runtime", "Kernel"),
    "simulate": ("myoforge.runtime", "simulate"),
    "load_result": ("myoforge.runtime", "load_result"),
    "bundled_names": ("myoforge.runtime", "bundled_names"),
    "simulate_fibre": ("myoforge.runtime.fibre", "simulate_fibre"),
    "simulate_muscle": ("myoforge.runtime.muscle.run", "simulate_muscle"),
    "build_muscle": ("myoforge.runtime.muscle", "build_muscle"),
    "IntegrationError": ("myoforge.runtime.errors", "IntegrationError"),
    "ModelRoleError": ("myoforge.runtime.errors", "ModelRoleError"),
    "ModelNotFoundError": ("myoforge.runtime.errors", "ModelNotFoundError"),
}

__all__ = ["__version__", *_EVERYDAY]


def __getattr__(name):
    try:
        module, attribute = _EVERYDAY[name]
    except KeyError:
        raise AttributeError(f"module 'myoforge' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EVERYDAY))
