"""Single-cell simulation: LSODA-style stiff integration on compiled kernels.

The backend is ODEPACK's LSODA (``scipy.integrate.odeint``), which switches
automatically between non-stiff Adams and stiff BDF, as the thesis did
(Sections 3.2.1 and 4.1.1), here with the generated analytic Jacobian.  The
span is cut at every protocol edge and every time breakpoint of the model's
own equations (finite ones, and periodic stimuli written with floor/rem: see
``codegen/passes/breakpoints.py``), and the integrator (LSODA or CVODE) is
restarted on each segment, so no step straddles a stimulus edge.  Inside a
segment, the model and its inputs are evaluated at times clipped strictly
into the segment's interior (by 1e-9 of its length), so the value on a
segment is the value the switch has there, whatever the integrator probes.
"""
from __future__ import annotations

import math
import time as _time
import warnings
from typing import Mapping

import numpy as np
from scipy.integrate import ODEintWarning, odeint

from .checks import MAX_RESULT_BYTES, culprit  # noqa: F401 - MAX_RESULT_BYTES and culprit importable from here too
from .checks import check_number as _check_number
from .checks import check_size as _check_size
from .errors import IntegrationError
from .kernels import Kernel
from .progress import Progress
from .protocols import Builtin, Constant, Protocol
from .results import CellResult

ERROR_CONTROLS = ("mixed", "absolute", "relative")
BACKENDS = ("auto", "lsoda", "cvode")
CVODE_OPTIONS = ("max_order", "jac_eval_frequency", "lsetup_frequency", "linear_solver", "vector_ops")
LINEAR_SOLVERS = ("lu", "klu")
VECTOR_OPS = ("compiled", "sundials")


def default_inputs(kernel: Kernel, parameters=None) -> dict:
    """The model's built-in input equations where it has them, else constants at the default."""
    out = {}
    for k, name in enumerate(kernel.input_names):
        if kernel.input_has_default[k]:
            out[name] = Builtin(kernel, k, parameters)
        else:
            out[name] = Constant(0.0)
    return out


def _tolerances(kernel, rtol, atol, error_control):
    if error_control not in ERROR_CONTROLS:
        raise ValueError(f"error_control must be one of {ERROR_CONTROLS}, got {error_control!r}")
    if isinstance(atol, Mapping):
        a = np.full(kernel.n_states, 1e-8)
        for name, v in atol.items():
            a[kernel.state_index(name)] = v
        atol = a
    atol = np.broadcast_to(np.asarray(atol, dtype=float), (kernel.n_states,)).copy()
    rtol = np.broadcast_to(np.asarray(rtol, dtype=float), (kernel.n_states,)).copy()
    if error_control == "absolute":
        rtol[:] = 0.0
    elif error_control == "relative":
        atol[:] = 1e-20  # LSODA needs a positive weight (states can be 0); relative control otherwise
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if not np.all(np.isfinite(tol)):
            raise ValueError(f"{name} must be finite, got {tol[~np.isfinite(tol)][0]!r}")
    if np.any(rtol < 0) or np.any(atol < 0):
        raise ValueError("tolerances must be non-negative")
    return rtol, atol


def _segments(kernel, p, t0, t1, protocols, t_eval):
    """Protocol edges and the model's own time breakpoints in [t0, t1], sorted.

    Edges closer than round-off (1e-12 of the span's scale) are merged, and an
    edge that close to an output time is moved onto it: otherwise a segment
    would start a few ulps before its first output time, which CVODE refuses
    (CV_TOO_CLOSE) and which records nothing useful."""
    edges = {t0, t1}
    for pr in protocols:
        edges.update(pr.edges(t0, t1))
    edges.update(kernel.breakpoints(t0, t1, p))
    e = np.array(sorted(edges))
    tol = 1e-12 * max(abs(t0), abs(t1), 1.0)
    keep = np.concatenate([[True], np.diff(e) > tol])
    keep[-1] = True
    e = e[keep]
    if len(e) > 2 and e[-1] - e[-2] <= tol:
        e = np.delete(e, -2)
    if len(e) > 2 and len(t_eval):
        inner = e[1:-1]
        k = np.clip(np.searchsorted(t_eval, inner), 1, len(t_eval) - 1)
        nearest = np.where(np.abs(t_eval[k - 1] - inner) <= np.abs(t_eval[k] - inner), t_eval[k - 1], t_eval[k])
        close = np.abs(nearest - inner) <= tol
        inner[close] = nearest[close]
        e = np.unique(np.concatenate([[t0], inner, [t1]]))
    return e


def simulate(
    kernel,
    duration: float | None = None,
    *,
    t0: float = 0.0,
    t_end: float | None = None,
    dt_out: float | None = None,
    t_eval=None,
    inputs: Mapping[str, Protocol] | None = None,
    y0=None,
    parameters=None,
    rtol=1e-6,
    atol=1e-8,
    error_control: str = "mixed",
    max_step: float = 0.0,
    max_steps_per_segment: int = 500000,
    backend: str = "auto",
    cvode_options: Mapping[str, int] | None = None,
    progress: bool = False,
    sensitivities=None,
    sensitivity_method: str = "simultaneous",
    sensitivity_error_control: bool = True,
    pre: int = 0,
    limit_cycle: float | bool = False,
    pre_period: float | None = None,
) -> CellResult:
    """Integrate one cell of ``kernel`` (a :class:`Kernel`, module or bundled name).

    Parameters
    ----------
    duration, t0, t_end:
        The span is ``[t0, t0 + duration]`` (or ``[t0, t_end]``), in the
        model's time units.
    dt_out, t_eval:
        Output times: every ``dt_out``, or the given array (default: 1000 points).
    inputs:
        ``{input name: Protocol}``; unnamed inputs use the model's built-in
        equation if it has one, else 0.
    y0, parameters:
        Arrays, or dicts of overrides by name.
    rtol, atol, error_control:
        Scalars or per-state arrays (``atol`` also a dict by state name);
        ``error_control`` is ``"mixed"`` (LSODA's weight rtol*|y| + atol),
        ``"absolute"`` (rtol = 0) or ``"relative"`` (atol = 1e-20, as LSODA needs
        a positive weight for states that are 0).
    max_step:
        Largest step (0: no limit).
    max_steps_per_segment:
        The step budget: a run that needs more stops with an IntegrationError
        instead of creeping on (a model stuck in tiny steps).  CVODE counts the
        steps of each segment between protocol edges; LSODA (ODEPACK's
        ``mxstep``) those to each output time.
    backend:
        ``"lsoda"`` (ODEPACK LSODA via SciPy: Adams/BDF switching as in the
        thesis, always available, the RHS called from Python), ``"cvode"``
        (SUNDIALS CVODE BDF on the sparse analytic Jacobian and LU, all in C;
        built when SUNDIALS is found) or ``"auto"`` (CVODE where it is built
        and the inputs allow it, else LSODA).  ``benchmarks/cell.py`` compares them.
    cvode_options:
        CVODE settings, for ``backend="cvode"``: ``max_order`` (BDF order, default
        5), ``jac_eval_frequency`` (steps between Jacobian evaluations, default
        51) and ``lsetup_frequency`` (steps between set-ups of the iteration
        matrix, default 20).  The defaults are CVODE's (and Myokit's).  The
        analytic Jacobian is cheap, so ``{"jac_eval_frequency": 1,
        "lsetup_frequency": 5}`` takes about 40 % fewer steps on the Shorten
        model, but its global error at the same rtol is about twice as large;
        ``benchmarks/cell.py`` prints the work-precision comparison.
        ``linear_solver``: ``"lu"`` (default: the kernel's own generated sparse
        LU of I - gamma J, made afresh for each gamma, the Jacobian kept as
        CVODE says) or ``"klu"`` (SUNDIALS' KLU on the assembled matrix);
        kernels without an LU plan use KLU.
        ``vector_ops``: ``"compiled"`` (default: the serial vector's hot
        operations, the WRMS norm and the linear sums, compiled with the
        kernels' flags; the same values as SUNDIALS' except the norm's sum,
        which differs in round-off) or ``"sundials"`` (the library's own).
    sensitivities:
        Names of declared parameters and of states (for their initial values)
        whose forward sensitivities to integrate with the states, on CVODES
        with the analytic Jacobian and the generated df/dp (see
        :mod:`myoforge.runtime.sensitivity`); then ``result.sensitivity(var,
        wrt)`` gives d var / d wrt for a state or output.  A constant that is
        not a declared parameter must be made one at compile time
        (``parameters=[...]`` or ``"all"``).
    sensitivity_method, sensitivity_error_control:
        CVODES' corrector for the sensitivities, ``"simultaneous"`` or
        ``"staggered"``, and whether they take part in the local error test
        (default yes: their accuracy is then controlled as the states' is).
    pre, limit_cycle, pre_period:
        Pre-pacing (Myokit's ``pre``): before the recorded run, the protocol's first period
        ``[t0, t0 + P]`` is run ``pre`` times, each from the previous one's final state, and the recorded
        run starts from the last (time is not advanced). ``P`` is ``pre_period``, or the period of the
        inputs' protocols and the model's own periodic switches (an open pulse train, a stimulus written
        with ``floor``/``rem``); a run whose protocols are not periodic needs ``pre_period``.
        ``limit_cycle=True`` (or a tolerance, default 1e-6) repeats the period until every state changes
        over one period by at most ``tol * |y| + atol``, at most ``pre`` periods (default 1000); a cycle
        not reached in that many warns. ``result.stats["pre_pacing"]`` says how many periods were run,
        their length and the last period's largest change relative to each state's tolerance.
    """
    if not isinstance(kernel, Kernel):
        kernel = Kernel(kernel)
    mod = kernel.module
    _check_number("t0", t0)
    if t_end is None:
        if duration is None:
            raise ValueError("give duration or t_end")
        _check_number("duration", duration, positive=True)
        t_end = t0 + duration
    _check_number("t_end", t_end)
    if not t_end > t0:
        raise ValueError(f"the end time {t_end} must be after the start time {t0}")
    _check_number("max_step", max_step, nonnegative=True)
    if t_eval is None:
        if dt_out is None:
            dt_out = (t_end - t0) / 1000.0
        _check_number("dt_out", dt_out, positive=True)
        n_out = int(np.floor((t_end - t0) / dt_out + 1e-9)) + 1
        _check_size(n_out * (kernel.n_states + len(kernel.output_names) + len(kernel.input_names) + 1) * 8,
                    f"{n_out} output times (duration / dt_out)", "dt_out (--dt-out)")
        t_eval = t0 + dt_out * np.arange(n_out)
        if abs(t_eval[-1] - t_end) <= 1e-9 * dt_out:
            t_eval[-1] = t_end  # n * dt_out may round past t_end (0.03 / 1e-5)
        if t_eval[-1] < t_end - 1e-12 * abs(t_end):
            t_eval = np.append(t_eval, t_end)
    t_eval = np.asarray(t_eval, dtype=float)
    if np.any(np.diff(t_eval) <= 0) or t_eval[0] < t0 or t_eval[-1] > t_end:
        raise ValueError("t_eval must be increasing and inside the span")

    p = parameters if isinstance(parameters, np.ndarray) else kernel.parameters(parameters)
    y = np.array(y0, dtype=float) if isinstance(y0, (np.ndarray, list, tuple)) else kernel.initial_state(y0)
    if y.shape != (kernel.n_states,):
        raise ValueError(f"y0 must have {kernel.n_states} entries")
    protos = default_inputs(kernel, p)
    for name, proto in (inputs or {}).items():
        kernel.input_index(name)
        protos[name] = proto
    proto_list = [protos[n] for n in kernel.input_names]
    rtol_v, atol_v = _tolerances(kernel, rtol, atol, error_control)

    edges = _segments(kernel, p, t0, t_end, proto_list, t_eval)
    _check_start(kernel, t0, y, p, proto_list)
    pacing = None
    if pre or limit_cycle:
        if sensitivities is not None:
            raise ValueError("sensitivities with pre-pacing would leave out how the pre-paced state depends on the "
                             "parameters: pre-pace first (simulate(..., pre=N)) and start from its final state")
        y, pacing = _pre_pace(kernel, y, p, inputs, t0, pre, limit_cycle, pre_period, proto_list, atol_v,
                              dict(rtol=rtol, atol=atol, error_control=error_control, max_step=max_step,
                                   max_steps_per_segment=max_steps_per_segment, backend=backend,
                                   cvode_options=cvode_options))
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    sens = None
    if sensitivities is not None:
        from .sensitivity import plan_sensitivities

        sens = plan_sensitivities(kernel, sensitivities, p, y, proto_list, backend, sensitivity_method,
                                  sensitivity_error_control)
        backend = "cvode"
    if kernel.n_states == 0:
        backend = "none"  # an algebraic model: nothing to integrate, outputs below
    chosen = backend == "auto" and sens is None
    if backend == "auto":
        uniform_rtol = bool(np.all(rtol_v == rtol_v[0]))
        backend = "cvode" if cvode_available() and _cvode_inputs(proto_list) and uniform_rtol else "lsoda"
    wall0 = _time.perf_counter()
    cpu0 = _time.process_time()
    options = dict(cvode_options or {})
    unknown = set(options) - set(CVODE_OPTIONS)
    if unknown:
        raise ValueError(f"unknown cvode_options {sorted(unknown)}; known: {list(CVODE_OPTIONS)}")
    if options and backend != "cvode":
        raise ValueError("cvode_options apply to backend='cvode' only")
    for key, value in options.items():
        if key == "linear_solver":
            if value not in LINEAR_SOLVERS:
                raise ValueError(f"cvode_options['linear_solver'] must be one of {list(LINEAR_SOLVERS)}, got {value!r}")
        elif key == "vector_ops":
            if value not in VECTOR_OPS:
                raise ValueError(f"cvode_options['vector_ops'] must be one of {list(VECTOR_OPS)}, got {value!r}")
        elif isinstance(value, str) or int(value) != value or value < 0:
            raise ValueError(f"cvode_options[{key!r}] must be a non-negative integer, got {value!r}")
    with Progress(kernel.name, float(edges[-1]) - float(edges[0]), kernel.units.get(kernel.voi_name, ""),
                  enabled=progress) as reporter:
        states_out, stats, backend = _integrate(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step,
                                                max_steps_per_segment, reporter, options, sens, backend, chosen)
    stats["backend"] = backend
    if pacing is not None:
        stats["pre_pacing"] = pacing
    stats["cpu_seconds"] = _time.process_time() - cpu0
    stats["wall_seconds"] = _time.perf_counter() - wall0

    inputs_out = np.empty((len(t_eval), len(proto_list)))
    for k, pr in enumerate(proto_list):
        inputs_out[:, k] = pr.values(t_eval)
    outputs_out = mod.outputs_trajectory(t_eval, np.ascontiguousarray(states_out), p, inputs_out)
    result = CellResult(kernel, t_eval, states_out, outputs_out, inputs_out, p.copy(), stats)
    if sens is not None:
        result.sensitivity_names = sens.names
        result.state_sensitivities = sens.s_out
    return result


MAX_PRE_PERIODS = 1000
"""The most periods ``limit_cycle`` runs when ``pre`` does not say."""


def pacing_period(kernel, proto_list, p) -> float:
    """The period of a run's protocols: every input's (an open pulse train's period, a built-in equation's
    periodic switches) and the model's own periodic switches, which must agree; ValueError where none is
    periodic, or where they differ."""
    from .protocols import OpenPulseTrain

    periods, aperiodic = [], []
    _, periodic = kernel.module.time_breakpoints(np.ascontiguousarray(p, float))
    owners = np.asarray(kernel.module.PERIODIC_BREAKPOINT_OWNERS, dtype=int)
    finite_owners = np.asarray(kernel.module.TIME_BREAKPOINT_OWNERS, dtype=int)
    sources = [(-1, "the model's own equations")] + [(k, kernel.input_names[k]) for k in range(len(proto_list))]
    for owner, what in sources:
        pr = proto_list[owner] if owner >= 0 else None
        if pr is not None and not isinstance(pr, Builtin):
            if isinstance(pr, OpenPulseTrain):
                periods.append((float(pr.period), f"{what}'s pulse train"))
            elif not isinstance(pr, Constant):
                aperiodic.append(f"{what} ({type(pr).__name__})")
            continue
        periods += [(float(per), f"{what}'s periodic switch") for off, per in periodic[owners == owner]]
        if np.any(finite_owners == owner):
            aperiodic.append(f"{what} (switches at fixed times)")
    if aperiodic:
        raise ValueError(f"{kernel.name}: pre-pacing needs a periodic protocol, and {', '.join(aperiodic)} is not: "
                         "give the period (pre_period=..., --pace-period) to repeat [t0, t0 + period] as it is")
    if not periods:
        raise ValueError(f"{kernel.name}: nothing in this run is periodic (no pulse train, no periodic switch): "
                         "give the period to pre-pace over (pre_period=..., --pace-period)")
    first = periods[0][0]
    for per, what in periods[1:]:
        if abs(per - first) > 1e-12 * max(abs(first), 1.0):
            raise ValueError(f"{kernel.name}: the protocols' periods differ ({periods[0][1]} {first:g}, {what} "
                             f"{per:g}): give the period to pre-pace over (pre_period=..., --pace-period)")
    return first


def _pre_pace(kernel, y, p, inputs, t0, pre, limit_cycle, pre_period, proto_list, atol_v, options):
    """Run ``[t0, t0 + P]`` repeatedly from ``y``; returns the final state and what was done."""
    if isinstance(pre, bool) or int(pre) != pre or pre < 0:
        raise ValueError(f"pre must be a whole number of periods >= 0, got {pre!r}")
    tol = None
    if limit_cycle is not False and limit_cycle is not None:
        tol = 1e-6 if limit_cycle is True else float(limit_cycle)
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"limit_cycle must be True or a positive tolerance, got {limit_cycle!r}")
    if pre_period is not None:
        _check_number("pre_period", pre_period, positive=True)
        period = float(pre_period)
    else:
        period = pacing_period(kernel, proto_list, p)
    n_max = int(pre) if pre else (MAX_PRE_PERIODS if tol is not None else 0)
    change, k = None, 0
    for k in range(1, n_max + 1):
        r = simulate(kernel, t0=t0, t_end=t0 + period, t_eval=[t0, t0 + period], inputs=inputs, y0=y,
                     parameters=p, **options)
        y_new = r.states[-1].copy()
        if tol is not None:
            # the largest change over the period, in units of each state's tolerance (<= 1: converged)
            change = float(np.max(np.abs(y_new - y) / (tol * np.abs(y_new) + atol_v)))
        y = y_new
        if change is not None and change <= 1.0:
            break
    converged = None if tol is None else bool(change is not None and change <= 1.0)
    if converged is False:
        warnings.warn(f"{kernel.name}: no limit cycle within {n_max} periods of {period:g} "
                      f"{kernel.units.get(kernel.voi_name, '')} (the last period changed a state by {change:.3g} "
                      f"of its tolerance {tol:g} * |y| + atol); the run starts from the last state",
                      stacklevel=3)
    return y, {"periods": k, "period": period, "tolerance": tol, "converged": converged,
               "last_change": change}


def _check_start(kernel, t0, y, p, proto_list):
    """Refuse a right-hand side that is not finite at the start (x' = 1/t from t = 0), naming the rate.

    Inside a segment the model is evaluated at times clipped 1e-9 of the segment into its interior (the
    module's docstring says why), so neither integrator ever sees the start time itself: a rate singular
    there would be integrated from t0 + 1e-9 (b - a) on, and the run would "succeed"."""
    if kernel.n_states == 0:
        return
    u = np.array([pr.value(t0) for pr in proto_list], dtype=float)
    with np.errstate(all="ignore"):
        rates = kernel.module.rhs(float(t0), np.ascontiguousarray(y, dtype=float), p, u)
    if np.isfinite(rates).all():
        return
    state = dict(zip(kernel.state_names, y))
    raise IntegrationError(f"{kernel.name}: the right-hand side is not finite at the start time t = {t0:g} (a "
                           "singularity of the model there, or an initial value or parameter that makes one)",
                           t0, state, dict(zip(kernel.input_names, u)), culprit(kernel, t0, y, p, u))


def _integrate(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step, max_steps, progress, options,
               sens, backend, chosen):
    """The chosen backend's states at ``t_eval``, its statistics, and the backend that gave them."""
    if backend == "none":
        states_out = np.empty((len(t_eval), 0))
        stats = {"steps": 0, "rhs_evaluations": 0, "jacobian_evaluations": 0, "lu_factorisations": 0,
                 "segments": 0, "method_switches": 0}
    elif backend == "cvode":
        try:
            states_out, stats = _integrate_cvode(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step,
                                                 max_steps, progress, options, sens)
        except IntegrationError as exc:
            if not chosen:
                raise
            # backend="auto": LSODA (Adams/BDF switching, dense Jacobian) succeeds on some models where CVODE's
            # BDF does not; try it, and say so.  If it fails too, both failures are reported.
            first = str(exc).splitlines()[0]
            try:
                states_out, stats = _integrate_lsoda(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v,
                                                     max_step, max_steps, progress)
            except IntegrationError as exc2:
                # both failed: report CVODE's failure (its state and culprit), and that LSODA failed too
                raise IntegrationError(f"{first} (backend auto: LSODA was tried next and failed too: "
                                       f"{str(exc2).splitlines()[0].split(': ', 1)[-1]})",
                                       exc.t, exc.state, exc.inputs, exc.culprit) from None
            backend = "lsoda"
            stats["fallback"] = f"CVODE failed ({first}); integrated with LSODA instead"
            warnings.warn(f"{kernel.name}: {stats['fallback']}", stacklevel=3)
    else:
        states_out, stats = _integrate_lsoda(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step,
                                             max_steps, progress)
    return states_out, stats, backend


def _integrate_lsoda(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step, max_steps, progress):
    """ODEPACK LSODA (scipy odeint), restarted on every segment; the RHS is a Python callable."""
    mod = kernel.module
    n = kernel.n_states
    u = np.zeros(len(proto_list))
    dydt = np.empty(n)
    jac = np.zeros((n, n))
    rhs_k, jac_k = mod.rhs, mod.jacobian
    states_out = np.empty((len(t_eval), n))
    stats = {"steps": 0, "rhs_evaluations": 0, "jacobian_evaluations": 0, "lu_factorisations": 0,
             "segments": 0, "method_switches": 0}
    last_seen = [edges[0], y]
    first_bad = []  # (t, state) of the first finite state whose right-hand side is not finite

    def _watch(t, yy, rates):
        if not first_bad and not np.isfinite(rates).all() and np.isfinite(yy).all():
            first_bad.extend((t, yy.copy()))
        return rates
    out_k = 0
    if t_eval[0] == edges[0]:
        states_out[0] = y
        out_k = 1
    constant_inputs = all(pr.piecewise_constant for pr in proto_list)
    for s in range(len(edges) - 1):
        a, b = float(edges[s]), float(edges[s + 1])
        lo, hi = a + 1e-9 * (b - a), b - 1e-9 * (b - a)
        if constant_inputs:
            mid = 0.5 * (a + b)
            for k, pr in enumerate(proto_list):
                u[k] = pr.value(mid)

            def f(t, yy):
                last_seen[0], last_seen[1] = t, yy
                return rhs_k(min(max(t, lo), hi), yy, p, u, dydt)

            def jf(t, yy):
                tc = min(max(t, lo), hi)
                return _finite_jacobian(jac_k(tc, yy, p, u, jac), rhs_k, tc, yy, p, u, atol_v)
        else:
            def set_inputs(t):
                tc = min(max(t, lo), hi)
                for k, pr in enumerate(proto_list):
                    u[k] = pr.value(tc)
                return tc

            def f(t, yy):
                last_seen[0], last_seen[1] = t, yy
                return rhs_k(set_inputs(t), yy, p, u, dydt)

            def jf(t, yy):
                tc = set_inputs(t)
                return _finite_jacobian(jac_k(tc, yy, p, u, jac), rhs_k, tc, yy, p, u, atol_v)

        k_end = out_k
        while k_end < len(t_eval) and t_eval[k_end] <= b:
            k_end += 1
        times = np.concatenate([[a], t_eval[out_k:k_end]])
        if times[-1] != b:
            times = np.append(times, b)
        def integrate(rhs):
            with warnings.catch_warnings():  # a failure is reported below, by us, with the time and state
                warnings.simplefilter("ignore", ODEintWarning)
                return odeint(rhs, y, times, Dfun=jf, tfirst=True, rtol=rtol_v, atol=atol_v, hmax=max_step,
                              mxstep=max_steps, full_output=True, printmessg=False)

        sol, info = integrate(f)
        ok = info["message"].startswith("Integration successful")
        finite = np.all(np.isfinite(sol), axis=1)
        if not (ok and finite.all()):
            # the failure's diagnosis: the segment once more (deterministic, so the same steps), every rate
            # checked, for the first finite state whose rate is not finite; a successful run pays no check
            seen = list(last_seen)
            integrate(lambda t, yy: _watch(t, yy, f(t, yy)))
            last_seen[:] = seen
        if ok and not finite.all():
            # ODEPACK does not check for NaN: report the last output where the solution was finite
            k_bad = int(np.argmin(finite))
            last_seen = first_bad if first_bad else [float(times[k_bad - 1]), sol[k_bad - 1]]
            # the outputs are interpolated from LSODA's steps, so a step past the failure spoils outputs before it:
            # the time of the first non-finite rate is where the model failed
            where = f"; the rates were first non-finite at t = {first_bad[0]:.10g}" if first_bad else ""
            _raise_failure(kernel, f"the solution became non-finite (NaN or inf) between the outputs at t = "
                           f"{times[k_bad - 1]:.6g} and {times[k_bad]:.6g}{where}", float(last_seen[0]), last_seen,
                           p, u)
        if not ok:
            # tcur holds the time reached at each output; before the first output it is 0: the last time
            # the right-hand side was evaluated is where the integrator really was
            t_fail = max(float(np.max(info["tcur"])) if len(info.get("tcur", [])) else a, float(last_seen[0]), a)
            _raise_failure(kernel, f"LSODA failed: {info['message']}", t_fail, first_bad or last_seen, p, u)
        stats["steps"] += int(info["nst"][-1])
        stats["rhs_evaluations"] += int(info["nfe"][-1])
        stats["jacobian_evaluations"] += int(info["nje"][-1])
        stats["lu_factorisations"] += int(info["nje"][-1])  # LSODA forms and factors P = I - h*l0*J after each J
        stats["method_switches"] += int(np.count_nonzero(np.diff(info["mused"]))) if len(info["mused"]) > 1 else 0
        stats["segments"] += 1
        n_new = k_end - out_k
        if n_new:
            states_out[out_k:k_end] = sol[1:1 + n_new]
        out_k = k_end
        y = sol[-1].copy()
        progress.update(b - edges[0])
    return states_out, stats


def _finite_jacobian(J, rhs, tc, y, p, u, atol):
    """``J``, with each column that has a non-finite entry where the right-hand side is finite (a state at 0
    under a fractional power: d sqrt(x)/dx at x = 0) replaced by a forward difference, as the CVODE backend
    does (its step max(sqrt(eps) |y_j|, atol_j)); a finite J is returned as it is."""
    if math.isfinite(J.sum()):  # a NaN or an inf entry makes the sum non-finite (a cheap test, every evaluation)
        return J
    if np.isfinite(J).all():    # finite entries whose sum overflowed
        return J
    f0 = rhs(tc, y, p, u, np.empty(len(y))).copy()
    for j in np.flatnonzero(~np.isfinite(J).all(axis=0)):
        inc = max(np.sqrt(np.finfo(float).eps) * abs(y[j]), float(np.broadcast_to(atol, (len(y),))[j]))
        yp = np.array(y, dtype=float)
        yp[j] += inc
        J[:, j] = (rhs(tc, yp, p, u, np.empty(len(y))) - f0) / inc
    return J


def cvode_available() -> bool:
    """Whether the CVODE backend was built (SUNDIALS found at build time)."""
    try:
        from . import _cvode  # noqa: F401
    except ImportError:
        return False
    return True


def _cvode_inputs(proto_list):
    """'builtin', 'segments' or None (a protocol the C backend cannot evaluate)."""
    if all(pr.piecewise_constant for pr in proto_list):
        return "segments"
    if all(isinstance(pr, Builtin) for pr in proto_list):
        return "builtin"
    return None


def _integrate_cvode(kernel, y, p, proto_list, edges, t_eval, rtol_v, atol_v, max_step, max_steps, progress,
                     options=None, sens=None):
    """SUNDIALS CVODE (BDF) on the analytic CSR Jacobian and the kernel's sparse LU (or KLU), entirely in C."""
    if not cvode_available():
        raise ValueError("the CVODE backend was not built (install SUNDIALS with KLU, e.g. Debian's "
                         "libsundials-dev, and reinstall myoforge); use backend='lsoda'")
    from . import _cvode

    mode = _cvode_inputs(proto_list)
    if mode is None:
        raise ValueError("backend='cvode' takes piecewise-constant protocols or the model's built-in inputs; "
                         "use backend='lsoda' for Function protocols")
    if np.any(np.asarray(rtol_v) != rtol_v[0]):
        raise ValueError("backend='cvode' takes a scalar rtol (atol may be per state)")
    u_seg = None
    if mode == "segments" and proto_list:
        mids = 0.5 * (edges[:-1] + edges[1:])
        u_seg = np.array([[pr.value(m) for pr in proto_list] for m in mids])
    def run(opts):
        return _cvode.solve(
            kernel.module, np.ascontiguousarray(y), np.ascontiguousarray(p), u_seg, mode == "builtin",
            np.ascontiguousarray(edges, dtype=float), np.ascontiguousarray(t_eval), float(rtol_v[0]),
            np.ascontiguousarray(atol_v), float(max_step), int(max_steps),
            **{k: (v if k in ("linear_solver", "vector_ops") else int(v)) for k, v in opts.items()},
            sens=sens.arguments(len(t_eval)) if sens is not None else None)

    options = dict(options or {})
    states_out, y_last, stats, failure = run(options)
    fresh = {"jac_eval_frequency": 1, "lsetup_frequency": 1}
    if failure is not None and "CV_CONV_FAILURE" in failure[1] and not (set(fresh) & set(options)):
        # Newton failed with h at its minimum: typically a Jacobian kept from the other side of a
        # state-dependent switch (a valve opening).  Retry once with a fresh Jacobian at every step.
        first = failure
        states_out, y_last, stats2, failure = run({**options, **fresh})
        stats2["retried"] = (f"after {first[1].split(':')[0]} at t = {first[0]:.6g} with the default Jacobian "
                             "reuse, integrated again with a fresh Jacobian every step")
        stats = stats2
        if failure is not None:
            failure = (failure[0], f"{failure[1]} (after a retry with a fresh Jacobian every step; the first "
                                   f"attempt failed at t = {first[0]:.6g})", failure[2])
    if failure is not None:
        t_fail, message, bad = failure
        where = [t_fail, y_last]
        if bad is not None:
            # the right-hand side went non-finite in a trial step (CVODE then cuts the step until it gives up,
            # with a message about tolerances or tout): report that state, where the NaN is
            where = [bad[0], bad[1]]
            message += (f" (the right-hand side was non-finite at t = {bad[0]:.6g}, last at the state below; "
                        "CVODE cut its steps there)")
            t_fail = bad[0]
        u = np.array([pr.value(where[0]) for pr in proto_list])
        _raise_failure(kernel, f"CVODE failed: {message}", t_fail, where, p, u)
    stats["method_switches"] = 0
    return states_out, stats


def _raise_failure(kernel, message, t_fail, last_seen, p, u):
    y_last = np.array(last_seen[1], dtype=float)
    culprit_text = culprit(kernel, float(last_seen[0]), y_last, p, u)
    state = dict(zip(kernel.state_names, y_last))
    inputs = dict(zip(kernel.input_names, u))
    raise IntegrationError(f"{kernel.name}: {message}", t_fail, state, inputs, culprit_text)
