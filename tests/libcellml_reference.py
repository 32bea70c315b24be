"""An independent reference: libcellml's own generated Python code for a model.

This path shares nothing with myoforge's generator beyond libcellml's parser
and analyser: the equations are printed by libcellml's Generator (Python
profile) and executed as Python.
"""
from __future__ import annotations

import math
import sys
import types
from pathlib import Path

import libcellml
import numpy as np


def _nla_solve(objective, u, n, data):
    """libcellml's generated code imports ``nla_solve`` from a module ``nlasolver`` the user supplies:
    here MINPACK's hybrid method (scipy.optimize.root) to 1e-14, from the generated guess (0 if NaN)."""
    from scipy.optimize import root

    x0 = [0.0 if math.isnan(v) else v for v in u]

    def residual(x):
        f = [0.0] * n
        objective(list(x), f, data)
        return f

    sol = root(residual, x0, method="hybr", tol=1e-14)
    return list(sol.x)


_nlasolver = types.ModuleType("nlasolver")
_nlasolver.nla_solve = _nla_solve
sys.modules.setdefault("nlasolver", _nlasolver)


class LibcellmlModel:
    """Wraps libcellml-generated Python: ``rates(t, y)`` and ``variables(t, y)``."""

    def __init__(self, path):
        path = Path(path)
        parser = libcellml.Parser(False)
        model = parser.parseModel(path.read_text())
        analyser = libcellml.Analyser()
        analyser.analyseModel(model)
        am = analyser.analyserModel()
        assert analyser.errorCount() == 0, [analyser.error(i).description() for i in range(analyser.errorCount())]
        self.analyser_model = am
        profile = libcellml.GeneratorProfile(libcellml.GeneratorProfile.Profile.PYTHON)
        code = libcellml.Generator().implementationCode(am, profile)
        self.code = code
        ns: dict = {"__name__": "libcellml_generated"}
        exec(compile(code, f"<libcellml:{path.name}>", "exec"), ns)
        self.ns = ns
        self.n = am.stateCount()
        self.state_names = [f"{am.state(i).variable().parent().name()}/{am.state(i).variable().name()}" for i in range(self.n)]
        self.states = ns["create_states_array"]()
        self.rates_arr = ns["create_states_array"]()
        self.constants = ns["create_constants_array"]()
        self.computed = ns["create_computed_constants_array"]()
        self.algebraic = ns["create_algebraic_variables_array"]()
        ns["initialise_arrays"](self.states, self.rates_arr, self.constants, self.computed, self.algebraic)
        ns["compute_computed_constants"](*self._args(0.0))
        self.y0 = np.array(self.states, dtype=float)

    def _args(self, t):
        return (t, self.states, self.rates_arr, self.constants, self.computed, self.algebraic)

    def rates(self, t, y):
        self.states[:] = list(y)
        self.ns["compute_rates"](*self._args(t))
        return np.array(self.rates_arr, dtype=float)
