"""Least-squares fits of a cell model's parameters to target traces, with the sensitivity Jacobian.

The residual of a target variable ``v`` (a state or an output) at its times
``t_i`` is ``(v_model(t_i) - v_target(t_i)) / scale_v``; ``scale_v`` is the
target's range (peak to peak) unless given, so a trace in mV and one in uM
weigh alike.  The Jacobian of the residuals is the forward sensitivity
``d v / d q`` from :func:`myoforge.runtime.cell.simulate` (CVODES, analytic
J and df/dp: no differencing), times ``q`` where the parameter is fitted on a
log scale (the default: conductances are positive and span decades).  SciPy's
``least_squares`` (trust-region reflective, with bounds) does the rest.

The approximate covariance of the estimates is ``s^2 (J^T J)^-1`` with
``s^2 = 2 cost / (m - n)`` (m residuals, n parameters), mapped back from log
to linear scale; it is meaningful only for noisy data near a good fit.
"""
from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .cell import simulate
from .errors import FitError  # noqa: F401 - importable from here too
from .kernels import Kernel


@dataclass
class Target:
    """Target traces: per variable (a state or an output), times and values."""

    traces: dict  # name -> (times, values)

    def times(self) -> np.ndarray:
        return np.unique(np.concatenate([np.asarray(t, float) for t, _ in self.traces.values()]))


def read_target_csv(path, names=None) -> Target:
    """Target traces from a CSV file: a time column, then one column per variable.

    The header names the columns, as ``simulate-cell --save out.csv`` writes them (``name [units]``; the units
    are dropped); the first column is the time.  ``names`` keeps only those variables. Empty cells are skipped
    (traces may have their own times)."""
    from .io import regular_file

    try:
        with open(regular_file(path, "target file"), newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise FitError(f"cannot read the target file {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise FitError(str(exc)) from None
    if len(rows) < 2:
        raise FitError(f"{path}: needs a header and at least one row")
    header = [h.split(" [", 1)[0].strip() for h in rows[0]]
    columns = {h: [] for h in header[1:]}
    times = {h: [] for h in header[1:]}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise FitError(f"{path}, line {line}: {len(row)} cells, the header has {len(header)}")
        try:
            t = float(row[0])
        except ValueError:
            raise FitError(f"{path}, line {line}: the time {row[0]!r} is not a number") from None
        for h, cell in zip(header[1:], row[1:]):
            if cell.strip() == "":
                continue
            try:
                v = float(cell)
            except ValueError:
                raise FitError(f"{path}, line {line}: {h} = {cell!r} is not a number") from None
            if not np.isfinite(v) or not np.isfinite(t):
                raise FitError(f"{path}, line {line}: {h} = {cell!r} at t = {row[0]} is not finite")
            times[h].append(t)
            columns[h].append(v)
    keep = list(names) if names else [h for h in header[1:] if columns[h]]
    missing = [n for n in keep if n not in columns]
    if missing:
        raise FitError(f"{path}: no column {missing[0]!r}; it has {', '.join(header[1:])}")
    return Target({n: (np.array(times[n]), np.array(columns[n])) for n in keep})


@dataclass
class FitResult:
    """The fitted values by name, the final residual, the covariance and the history."""

    names: tuple
    values: dict
    initial: dict
    cost: float
    rms: float
    covariance: np.ndarray
    standard_errors: dict
    iterations: int
    evaluations: int
    seconds: float
    seconds_per_iteration: float
    message: str
    success: bool
    history: list = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"fit: {self.message} after {self.iterations} iterations ({self.evaluations} simulations, "
                 f"{self.seconds:.2f} s); final cost {self.cost:.6g}, RMS scaled residual {self.rms:.3g}"]
        for n in self.names:
            se = self.standard_errors[n]
            lines.append(f"  {n} = {self.values[n]:.10g} (start {self.initial[n]:.6g}; approx. s.e. {se:.3g})")
        return "\n".join(lines)


def fit(kernel, target: Target | Mapping, parameters, *, initial: Mapping | None = None,
        bounds: Mapping | None = None, log_scale=True, scales: Mapping | None = None, t0: float = 0.0,
        t_end: float | None = None, inputs=None, y0=None, fixed_parameters: Mapping | None = None,
        rtol=1e-8, atol=1e-10, max_iterations: int = 50, xtol=1e-12, ftol=1e-12, gtol=1e-12,
        progress=True, stream=None) -> FitResult:
    """Fit ``parameters`` (declared parameters, or states for their initial values) of ``kernel`` to ``target``.

    ``target``: a :class:`Target` or ``{name: (times, values)}``; ``initial``: starting values by name
    (default: the kernel's); ``bounds``: ``{name: (lo, hi)}`` (default: (0, inf) on a log scale, else
    unbounded); ``log_scale``: True, False, or a set of names fitted on a log scale; ``scales``: the residual
    scale per target variable (default: its range); ``fixed_parameters``: other parameters' values.  A progress
    line per iteration goes to ``stream`` (stderr) when ``progress``."""
    from scipy.optimize import least_squares

    if not isinstance(kernel, Kernel):
        kernel = Kernel(kernel)
    target = target if isinstance(target, Target) else Target(dict(target))
    names = [parameters] if isinstance(parameters, str) else list(parameters)
    if not names:
        raise FitError("give at least one parameter to fit")
    for n in names:
        if n not in kernel.parameter_names and n not in kernel.state_names:
            raise FitError(f"{kernel.name}: cannot fit '{n}': neither a parameter nor a state (compile the model "
                           "with it among parameters=[...] or parameters='all')")
    for v in target.traces:
        if v not in kernel.state_names and v not in kernel.output_names:
            raise FitError(f"{kernel.name}: the target '{v}' is neither a state nor an output of the kernel")
    logs = set(names) if log_scale is True else (set() if not log_scale else set(log_scale))
    p_base = kernel.parameters(dict(fixed_parameters or {}))
    y_base = kernel.initial_state(y0 if isinstance(y0, Mapping) else None)
    if isinstance(y0, (np.ndarray, list, tuple)):
        y_base = np.array(y0, dtype=float)

    def default(n):
        return p_base[kernel.parameter_index(n)] if n in kernel.parameter_names else y_base[kernel.state_index(n)]

    q0 = np.array([float((initial or {}).get(n, default(n))) for n in names])
    for n, q in zip(names, q0):
        if n in logs and not q > 0:
            raise FitError(f"'{n}' starts at {q:g}; a log-scaled parameter must be positive (or fit it linearly)")
    lo, hi = [], []
    for n in names:
        b = (bounds or {}).get(n)
        if b is None:
            b = (0.0, np.inf) if n in logs else (-np.inf, np.inf)
        b0, b1 = float(b[0]), float(b[1])
        if not b0 < b1:
            raise FitError(f"bounds of '{n}': the lower {b0:g} must be below the upper {b1:g}")
        if n in logs:
            if b1 <= 0:
                raise FitError(f"bounds of '{n}': a log-scaled parameter needs a positive upper bound")
            b0, b1 = (np.log(b0) if b0 > 0 else -np.inf), np.log(b1)
        lo.append(b0)
        hi.append(b1)
    is_log = np.array([n in logs for n in names])
    x0 = np.where(is_log, np.log(np.where(is_log, q0, 1.0)), q0)
    x0 = np.clip(x0, np.nextafter(np.array(lo), np.inf), np.nextafter(np.array(hi), -np.inf))

    times = target.times()
    n_values = sum(len(values) for _, values in target.traces.values())
    if n_values <= len(names) or len(np.unique(times)) < 2:
        raise FitError(f"the target has {n_values} value(s) at {len(np.unique(times))} time(s): too few to determine "
                       f"{len(names)} parameter(s) (it needs more values than parameters, at two times or more)")
    if times[0] < t0:
        raise FitError(f"the target starts at t = {times[0]:g}, before t0 = {t0:g}")
    t_stop = float(times[-1]) if t_end is None else float(t_end)
    if t_stop < times[-1]:
        raise FitError(f"the target runs to t = {times[-1]:g}, past t_end = {t_stop:g}")
    t_eval = times
    if t_stop <= t0:
        raise FitError("the target's times must extend past t0")
    where = {v: np.searchsorted(times, np.asarray(tv, float)) for v, (tv, _) in target.traces.items()}
    data = {v: np.asarray(values, float) for v, (_, values) in target.traces.items()}
    scale = {}
    for v, d in data.items():
        s = float((scales or {}).get(v, np.ptp(d) if len(d) > 1 else abs(d[0])))
        if not (np.isfinite(s) and s > 0):
            raise FitError(f"the target '{v}' is constant, so it has no range to scale its residual by: give its "
                           f"scale (scales={{'{v}': ...}} in Python), or leave it out of the fit (--fit-variable on "
                           "the command line names the traces to fit)")
        scale[v] = s
    stream = stream or sys.stderr
    state = {"x": None, "result": None, "evals": 0, "iteration": 0}
    history = []

    def values_of(x):
        return np.where(is_log, np.exp(x), x)

    def run(x):
        if state["x"] is not None and np.array_equal(x, state["x"]):
            return state["result"]
        q = values_of(x)
        p = p_base.copy()
        y = y_base.copy()
        for n, v in zip(names, q):
            if n in kernel.parameter_names:
                p[kernel.parameter_index(n)] = v
            else:
                y[kernel.state_index(n)] = v
        res = simulate(kernel, t0=t0, t_end=t_stop, t_eval=t_eval, inputs=inputs, y0=y, parameters=p, rtol=rtol,
                       atol=atol, sensitivities=names)
        state.update(x=np.array(x), result=res, evals=state["evals"] + 1)
        return res

    def residuals(x):
        res = run(x)
        return np.concatenate([(res[v][where[v]] - data[v]) / scale[v] for v in data])

    def jacobian(x):
        res = run(x)
        q = values_of(x)
        blocks = []
        for v in data:
            cols = [res.sensitivity(v, n)[where[v]] * (q[i] if is_log[i] else 1.0) / scale[v]
                    for i, n in enumerate(names)]
            blocks.append(np.column_stack(cols))
        r = residuals(x)
        state["iteration"] += 1
        cost = 0.5 * float(r @ r)
        history.append((state["iteration"], cost, dict(zip(names, q.tolist()))))
        if progress:
            shown = ", ".join(f"{n.rsplit('/', 1)[-1]}={v:.6g}" for n, v in zip(names, q))
            print(f"  iteration {state['iteration']}: cost {cost:.6g}; {shown}", file=stream, flush=True)
        return np.vstack(blocks)

    t_start = time.perf_counter()
    out = least_squares(residuals, x0, jac=jacobian, bounds=(lo, hi), method="trf", x_scale="jac",
                        max_nfev=max_iterations, xtol=xtol, ftol=ftol, gtol=gtol)
    seconds = time.perf_counter() - t_start
    q = values_of(out.x)
    m, k = out.fun.size, len(names)
    jac = out.jac
    try:
        cov_x = np.linalg.pinv(jac.T @ jac) * (2 * out.cost / max(m - k, 1))
    except np.linalg.LinAlgError:
        cov_x = np.full((k, k), np.nan)
    d = np.where(is_log, q, 1.0)
    cov = cov_x * np.outer(d, d)
    iterations = max(state["iteration"], 1)
    return FitResult(
        names=tuple(names), values=dict(zip(names, q.tolist())), initial=dict(zip(names, q0.tolist())),
        cost=float(out.cost), rms=float(np.sqrt(np.mean(out.fun ** 2))), covariance=cov,
        standard_errors=dict(zip(names, np.sqrt(np.abs(np.diag(cov))).tolist())), iterations=iterations,
        evaluations=state["evals"], seconds=seconds, seconds_per_iteration=seconds / iterations,
        message=out.message, success=bool(out.success), history=history)
