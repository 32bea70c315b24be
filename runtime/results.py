"""Results of simulations: arrays by variable name, units, solver statistics, I/O."""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class _ByName:
    """Columns by variable name, for results that have ``voi_name``, ``state_names``, ``output_names``,
    ``input_names`` and arrays ``t``, ``states``, ``outputs``, ``inputs``."""

    def names(self) -> list[str]:
        return [self.voi_name, *self.state_names, *self.output_names, *self.input_names]

    def __getitem__(self, name: str) -> np.ndarray:
        if name in (self.voi_name, "t", "time"):
            return self.t
        for names, arr in ((self.state_names, self.states), (self.output_names, self.outputs),
                           (self.input_names, self.inputs)):
            if name in names:
                return arr[:, names.index(name)]
        raise KeyError(f"no variable '{name}' in this result; it has {', '.join(self.names())}")


@dataclass
class CellResult(_ByName):
    """Time, states, outputs and inputs of one cell simulation.

    ``result["wal_environment/vS"]`` gives a column by name (state, output,
    input, or the variable of integration); ``result.units(name)`` its units;
    ``result.stats`` the solver statistics.
    """

    kernel: object
    t: np.ndarray
    states: np.ndarray
    outputs: np.ndarray
    inputs: np.ndarray
    parameters: np.ndarray
    stats: dict = field(default_factory=dict)
    # forward sensitivities (simulate(sensitivities=...)): names of the parameters / states (initial values)
    # and d state / d q at every output time, shape (n_times, n_sensitivities, n_states)
    sensitivity_names: tuple = ()
    state_sensitivities: np.ndarray | None = None

    @property
    def voi_name(self) -> str:
        return self.kernel.voi_name

    def sensitivity(self, name: str, wrt: str) -> np.ndarray:
        """d ``name`` / d ``wrt`` at every output time: ``name`` a state or an output, ``wrt`` one of
        ``sensitivity_names`` (a parameter, or a state for its initial value)."""
        if self.state_sensitivities is None:
            raise KeyError("this result has no sensitivities: run simulate(..., sensitivities=[...])")
        if wrt not in self.sensitivity_names:
            raise KeyError(f"no sensitivity with respect to '{wrt}'; this result has "
                           f"{', '.join(self.sensitivity_names)}")
        i = self.sensitivity_names.index(wrt)
        if name in self.state_names:
            return self.state_sensitivities[:, i, self.state_names.index(name)].copy()
        if name not in self.output_names:
            raise KeyError(f"no state or output named '{name}'; sensitivities are of states and outputs")
        k = self.output_names.index(name)
        mod = self.kernel.module
        q = self.kernel.parameter_names.index(wrt) if wrt in self.kernel.parameter_names else -1
        out = np.empty(len(self.t))
        for m in range(len(self.t)):
            d_dy, d_dp = mod.output_derivatives(float(self.t[m]), self.states[m], self.parameters, self.inputs[m])
            out[m] = d_dy[k] @ self.state_sensitivities[m, i] + (d_dp[k, q] if q >= 0 else 0.0)
        return out

    @property
    def state_names(self) -> tuple:
        return self.kernel.state_names

    @property
    def output_names(self) -> tuple:
        return self.kernel.output_names

    @property
    def input_names(self) -> tuple:
        return self.kernel.input_names

    def units(self, name: str) -> str:
        return self.kernel.units[name]

    def final_state(self) -> np.ndarray:
        return self.states[-1].copy()

    def to_npz(self, path) -> "Path":
        """Write every array by name (atomically: an interrupted write keeps the previous file); returns the path."""
        from .io import atomic_write, checked_target

        k = self.kernel
        arrays = dict(t=self.t, states=self.states, outputs=self.outputs, inputs=self.inputs,
                      parameters=self.parameters,
                      state_names=np.array(k.state_names), output_names=np.array(k.output_names),
                      input_names=np.array(k.input_names), parameter_names=np.array(k.parameter_names),
                      units=np.array([self.units(n) for n in self.names()]), names=np.array(self.names()),
                      model=np.array(k.name), voi_name=np.array(k.voi_name), stats=np.array(json.dumps(self.stats, default=str)))
        if self.state_sensitivities is not None:
            arrays.update(sensitivity_names=np.array(self.sensitivity_names),
                          state_sensitivities=self.state_sensitivities)
        return atomic_write(checked_target(path, (".npz",)), lambda f: np.savez(f, **arrays))

    def to_csv(self, path) -> "Path":
        """One column per variable, headed ``name [units]`` (atomically, as :meth:`to_npz`); returns the path."""
        from .io import atomic_write, checked_target

        names = self.names()
        data = np.column_stack([self.t, self.states, self.outputs, self.inputs])

        def write(f):
            w = csv.writer(f)
            w.writerow([f"{n} [{self.units(n)}]" for n in names])
            for row in data:
                w.writerow([repr(float(x)) for x in row])

        return atomic_write(checked_target(path, (".csv",)), write, text=True)

    def summary(self, voltage: str | None = None, extra: str | None = None) -> str:
        """One line: peak of ``voltage`` (default: the membrane potential, :meth:`Kernel.membrane_potential`,
        else the first state) and its time."""
        k = self.kernel
        names = k.state_names or k.output_names
        chosen, why = (voltage, "") if voltage else k.membrane_potential_choice()
        v = chosen or (names[0] if names else None)
        if v is None:
            line = f"{len(self.t)} output times, no states or outputs"
        else:
            i = int(np.argmax(self[v]))
            line = f"peak {v} = {self[v][i]:.4g} {self.units(v)} at t = {self.t[i]:.4g} {self.units(k.voi_name)}"
            if why:
                line += f" ({why})"
        if extra and extra in self.names():
            line += f"; max {extra} = {np.max(self[extra]):.4g} {self.units(extra)}"
        s = self.stats
        line += (f"; {s.get('backend', '?')}: {s.get('steps', 0)} steps, {s.get('rhs_evaluations', 0)} RHS, "
                 f"{s.get('jacobian_evaluations', 0)} Jacobian evaluations, {s.get('cpu_seconds', 0):.3f} s CPU")
        return line


@dataclass
class SavedResult(_ByName):
    """A cell result read back from ``CellResult.to_npz``: columns by name, units, stats (no kernel needed)."""

    model: str
    voi_name: str
    t: np.ndarray
    states: np.ndarray
    outputs: np.ndarray
    inputs: np.ndarray
    parameters: np.ndarray
    state_names: tuple
    output_names: tuple
    input_names: tuple
    parameter_names: tuple
    unit_of: dict
    stats: dict
    sensitivity_names: tuple = ()
    state_sensitivities: np.ndarray | None = None  # (n_times, n_sensitivities, n_states), if the run had them

    def units(self, name: str) -> str:
        return self.unit_of[name]

    def sensitivity(self, name: str, wrt: str) -> np.ndarray:
        """d state / d ``wrt`` as saved (outputs' sensitivities need the kernel: re-run, or use CellResult)."""
        if self.state_sensitivities is None or wrt not in self.sensitivity_names:
            raise KeyError(f"no saved sensitivity with respect to '{wrt}' (saved: "
                           f"{', '.join(self.sensitivity_names) or 'none'})")
        if name not in self.state_names:
            raise KeyError(f"no state named '{name}' (saved sensitivities are of the states)")
        return self.state_sensitivities[:, self.sensitivity_names.index(wrt), self.state_names.index(name)]


def load_result(path) -> SavedResult:
    """Read a ``.npz`` written by :meth:`CellResult.to_npz` (``myoforge simulate-cell --save out.npz``)."""
    with np.load(path, allow_pickle=False) as z:
        names = [str(n) for n in z["names"]]
        get = (lambda key, default: z[key] if key in z.files else default)
        return SavedResult(
            model=str(get("model", "")), voi_name=str(get("voi_name", names[0])), t=z["t"], states=z["states"],
            outputs=z["outputs"], inputs=z["inputs"], parameters=z["parameters"],
            state_names=tuple(str(n) for n in z["state_names"]), output_names=tuple(str(n) for n in z["output_names"]),
            input_names=tuple(str(n) for n in z["input_names"]),
            parameter_names=tuple(str(n) for n in z["parameter_names"]),
            unit_of=dict(zip(names, (str(u) for u in z["units"]))), stats=json.loads(str(get("stats", "{}"))),
            sensitivity_names=tuple(str(n) for n in get("sensitivity_names", [])),
            state_sensitivities=get("state_sensitivities", None))
