"""An independent reference: libcellml's own generated Python code for a model.

This path shares nothing with myoforge's generator beyond libcellml's parser
and analyser: the equations are printed by libcellml's Generator (Python
profile) and executed as Python.
"""
from __future__ import annotations

import math
from pathlib import Path

import libcellml
import numpy as np


class LibcellmlModel:
    """Wraps libcellml-generated Python: ``rates(t, y)`` and ``variables(t, y)``."""

    def __init__(self, path, externals=()):
        path = Path(path)
        parser = libcellml.Parser(False)
        model = parser.parseModel(path.read_text())
        analyser = libcellml.Analyser()
        self.externals = list(externals)
        for q in externals:
            comp, var = q.rsplit("/", 1)
            analyser.addExternalVariable(libcellml.AnalyserExternalVariable(_find(model, comp).variable(var)))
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
        init = ns["initialise_arrays"]
        self.has_external = "external_variables" in code and externals
        if self.has_external:
            self.ext = ns["create_external_variables_array"]()
        init(self.states, self.rates_arr, self.constants, self.computed, self.algebraic)
        ns["compute_computed_constants"](*self._args(0.0)) if "compute_computed_constants(voi" in code else ns["compute_computed_constants"](self.constants, self.computed)
        self.y0 = np.array(self.states, dtype=float)

    def _args(self, t):
        return (t, self.states, self.rates_arr, self.constants, self.computed, self.algebraic)

    def rates(self, t, y, external=None):
        self.states[:] = list(y)
        if self.has_external:
            self.ext[:] = list(external)
            self.ns["compute_rates"](t, self.states, self.rates_arr, self.constants, self.computed,
                                     self.algebraic, self.ext, lambda *a: None)
        else:
            self.ns["compute_rates"](*self._args(t))
        return np.array(self.rates_arr, dtype=float)


def _find(model, name):
    def search(parent):
        for i in range(parent.componentCount()):
            c = parent.component(i)
            if c.name() == name:
                return c
            f = search(c)
            if f is not None:
                return f
        return None
    return search(model)
