"""myoforge.runtime: simulations on compiled kernel modules.

Never imports sympy or libcellml; kernels come from :mod:`myoforge.models`
(bundled) or from :func:`myoforge.codegen.compile_model`.
"""
from .cell import simulate
from .errors import IntegrationError, ModelNotFoundError
from .kernels import Kernel, bundled_names, load_bundled
from .protocols import Builtin, Constant, Function, OpenPulseTrain, PulseTimes, PulseTrain, parse_protocol
from .results import CellResult, SavedResult, load_result

__all__ = ["simulate", "IntegrationError", "ModelNotFoundError", "Kernel", "bundled_names", "load_bundled",
           "Builtin", "Constant", "Function", "OpenPulseTrain", "PulseTimes", "PulseTrain", "parse_protocol",
           "CellResult"]
