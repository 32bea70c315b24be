"""The ``myoforge`` command.

    myoforge info MODEL.cellml
    myoforge generate MODEL.cellml [--input C/V]... [--parameter C/V]... [--output C/V]... -o DIR
    myoforge compile MODEL.cellml [same options]
    myoforge simulate-cell MODEL --duration MS [--protocol P] [--rtol R --atol A] [--plot out.png] [--save out.npz]
    myoforge simulate-fibre --model shorten_fast --length 32 --dx 0.0625 --duration 30 [--stimulus end|centre]
                            [--firing-times T1,T2,...] [--split godunov|strang] [--save out.npz] [--plot out.png]
    myoforge check DIR... [--jobs N] [--timeout S] [--report out.jsonl]
    myoforge build-muscle CONFIG.toml --out DIR [--plot-units 1,5,10]
    myoforge simulate-muscle CONFIG.toml --out DIR [--resume] [--processes N] [--murf-cache DIR]   (mpiexec -n N ... --mpi)
    myoforge fit MODEL --target trace.csv --parameter C/V [--parameter C/V]... [--bound C/V=LO:HI] [--save fit.toml]
    myoforge compare-force A.csv B.csv
    myoforge cache info | clean [--all]

Every command that reads a CellML file takes ``--strict`` (no lenient
repairs) and ``--parameter-file values.toml`` (values for variables the model
leaves without one).

Bad input ends with a one-line error (plus the model's issue list, where
there is one) and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``myoforge: error: argument --x: ...``) and exit status 2."""

    def error(self, message):
        self.exit(2, f"myoforge: error: {message} (see '{self.prog} --help')\n")


def _number(kind: str, integer: bool = False):
    """An argparse type: a finite number that is ``positive``, ``nonnegative`` or ``any``."""
    def parse(text):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{'an integer' if integer else 'a number'} expected, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if kind == "positive" and v <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        if kind == "nonnegative" and v < 0:
            raise argparse.ArgumentTypeError(f"must be zero or positive, got {text!r}")
        return v
    parse.__name__ = f"{kind} {'integer' if integer else 'number'}"
    return parse


def _times(text):
    """--firing-times: finite, non-negative times, at least one."""
    parts = [v.strip() for v in text.replace(";", ",").split(",") if v.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("give at least one time, e.g. 0 or 0,50,100")
    return [_number("nonnegative")(v) for v in parts]


def _assignment(text):
    """--set C/V=VALUE: a constant's value at run time."""
    name, sep, value = text.partition("=")
    if not sep or "/" not in name.strip():
        raise argparse.ArgumentTypeError(f"expected component/variable=VALUE, got {text!r}")
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"the value in {text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"the value in {text!r} must be finite")
    return name.strip(), v


def _settable(parser):
    parser.add_argument("--set", action="append", default=[], type=_assignment, metavar="C/V=VALUE",
                        help="a constant's value for this run (repeatable); a CellML file is compiled with it as a "
                             "run-time parameter, a bundled model takes its declared parameters")


def _with_set(model: str, compile_parameters: list, assignments) -> list:
    """The compile-time parameters plus the constants --set names (for a CellML file; a bundled model is
    checked against its declared parameters when the values are applied)."""
    if not assignments or not (model.endswith(".cellml") or Path(model).exists()):
        return compile_parameters
    extra = [n for n, _ in assignments if n not in compile_parameters]
    return ["all"] if "all" in compile_parameters else [*compile_parameters, *extra]


def _set_values(kernel, assignments, model: str) -> dict:
    """--set's {name: value}, every name a run-time parameter of ``kernel`` (loaded from ``model``)."""
    values = dict(assignments)
    for name in values:
        if name not in kernel.parameter_names:
            raise ValueError(f"--set {name}: {model} takes at run time only its declared parameters "
                             f"({', '.join(kernel.parameter_names) or 'none'}); give the CellML file "
                             f"({_bundled_file(model) or 'its path'}) to set another constant (it is then compiled "
                             "as a parameter)")
    return values


def _source(parser):
    parser.add_argument("--strict", action="store_true",
                        help="no lenient repairs: the file must be valid CellML as it stands")
    parser.add_argument("--parameter-file", default=None, metavar="TOML",
                        help='values by "component/variable" for variables without one, e.g. initial values')
    parser.add_argument("--missing-values", choices=("refuse", "zero"), default="refuse",
                        help="a model that leaves values out: refuse it, naming them (default), or set each to 0 "
                             "with a warning per variable (what Myokit does)")


def _roles(parser):
    _source(parser)
    parser.add_argument("--input", action="append", default=[], metavar="C/V",
                        help="variable supplied at run time (e.g. wal_environment/I_HH); repeatable")
    parser.add_argument("--parameter", action="append", default=[], metavar="C/V",
                        help="constant kept settable at run time; repeatable")
    parser.add_argument("--all-parameters", action="append_const", const="all", dest="parameter",
                        help="keep every constant settable at run time (nothing folded; slower kernels)")
    parser.add_argument("--output", action="append", default=[], metavar="C/V",
                        help="algebraic variable computed by the outputs kernel; repeatable")
    parser.add_argument("--role", action="append", default=[], metavar="ROLE=C/V",
                        help="the variable playing a part for the fibre and the muscle: voltage, stimulus, "
                             "capacitance, time, crossbridge_a1, crossbridge_a2 (e.g. voltage=membrane/V); "
                             "repeatable; before the parameter file's [roles] and the file's oxmeta annotations")


def _bundled_spec(model: str):
    """(CellML file, models.toml entry) of a bundled model named ``model`` (when no such path exists), else None."""
    if Path(model).exists() or model.endswith(".cellml"):
        return None
    from myoforge._toml import tomllib
    import myoforge.cellml_models as bundled

    folder = Path(bundled.__file__).parent
    models = tomllib.loads((folder / "models.toml").read_text())
    if model in models:
        return folder / models[model]["file"], models[model]
    return None


def _bundled_file(model: str):
    """The CellML file of a bundled model named ``model`` (when no such path exists), else None."""
    spec = _bundled_spec(model)
    return spec[0] if spec else None


def _cmd_info(args):
    from myoforge.codegen.pipeline import describe

    spec = _bundled_spec(args.model)
    path, roles = (spec[0], [("cellml_models/models.toml", spec[1].get("roles", {}))]) if spec else (args.model, None)
    d = describe(path, args.strict, args.parameter_file, roles)
    print(f"model {d['name']} ({d['file']}), CellML {d['cellml_version']}, analyser type {d['type']}")
    print(f"variable of integration: {d['voi']}")
    print(f"{len(d['states'])} states:")
    for name, units, value in d["states"]:
        print(f"  {name} [{units}] = {value}")
    print(f"candidate inputs (algebraic variables that depend on time only): {', '.join(d['candidate_inputs']) or 'none'}")
    print(f"{len(d['constants'])} constants (possible parameters):")
    for name, units, value in d["constants"]:
        print(f"  {name} [{units}] = {value}")
    print(f"{len(d['algebraic'])} algebraic variables (possible outputs): {', '.join(d['algebraic']) or 'none'}")
    print("roles for the fibre and the muscle (declare with --role ROLE=component/variable; docs/own_model.md):")
    for role, r in d["roles"].items():
        if "name" in r:
            print(f"  {role}: {r['name']} [{r['units']}] (from {r['source']})")
        else:
            shown = ", ".join(f"{n} [{u}]" for n, u in r["candidates"][:8]) or "none"
            more = f" and {len(r['candidates']) - 8} more" if len(r["candidates"]) > 8 else ""
            print(f"  {role}: not declared; candidates by units: {shown}{more}")
    for note in d["role_notes"]:
        print(f"  note: {note}")
    for issue in d["issues"]:
        print(f"  {issue}")
    return 0


def _model_and_options(args):
    """(CellML file, inputs, parameters, outputs, roles) of the command: a bundled name (e.g.
    ``shorten_fast``) means its file with the options ``cellml_models/models.toml`` builds it with, to
    which the command line adds its own."""
    inputs, parameters, outputs, roles = args.input, args.parameter, args.output, _role_args(args)
    spec = _bundled_spec(args.model)
    if spec is None:
        return args.model, inputs, parameters, outputs, roles
    file, entry = spec
    if "all" not in parameters:
        parameters = list(entry.get("parameters", [])) + [q for q in parameters if q not in entry.get("parameters", [])]
    inputs = list(entry.get("inputs", [])) + [q for q in inputs if q not in entry.get("inputs", [])]
    outputs = list(entry.get("outputs", [])) + [q for q in outputs if q not in entry.get("outputs", [])]
    return file, inputs, parameters, outputs, roles + [("cellml_models/models.toml", entry.get("roles", {}))]


def _cmd_generate(args):
    from myoforge.codegen import generate

    model, inputs, parameters, outputs, roles = _model_and_options(args)
    src = generate(model, inputs, parameters, outputs, strict=args.strict, missing_values=args.missing_values,
                   parameter_file=args.parameter_file, roles=roles)
    names = src.write(args.o)
    for n in (names[0], names[0].replace(".c", ".h"), names[1]):
        print(Path(args.o) / n)
    if args.timings:
        for stage, seconds in src.timings.items():
            print(f"{stage}: {seconds:.3f} s", file=sys.stderr)
        print(f"total: {sum(src.timings.values()):.3f} s", file=sys.stderr)
    return 0


def _cmd_compile(args):
    from myoforge.codegen import compile_model

    model, inputs, parameters, outputs, roles = _model_and_options(args)
    t0 = time.perf_counter()
    mod = compile_model(model, inputs, parameters, outputs, strict=args.strict, missing_values=args.missing_values,
                        parameter_file=args.parameter_file, roles=roles, require_roles=args.require_role)
    took = time.perf_counter() - t0
    print(mod.__file__)
    if args.timings:
        from myoforge.codegen.build import build_timings

        kept = build_timings(mod)
        built = kept.get("build", {})
        hit = took < 0.5 * built.get("compile", 0.0)
        if hit:
            print(f"from the cache in {took:.3f} s; the build that made this entry took:", file=sys.stderr)
        for stage, seconds in kept.get("generate", {}).items():
            print(f"generate, {stage}: {seconds:.3f} s", file=sys.stderr)
        for stage, seconds in built.items():
            print(f"build, {stage}: {seconds:.3f} s", file=sys.stderr)
        if not hit:
            print(f"total: {took:.3f} s", file=sys.stderr)
    return 0


def _role_args(args) -> list:
    """--role ROLE=C/V as [(source, {role: name})] (an empty list without --role)."""
    from myoforge.codegen.roles import parse_role_assignments

    table = parse_role_assignments(getattr(args, "role", []))
    return [("--role", table)] if table else []


def _load_kernel(model: str, roles, strict=False, parameter_file=None, missing_values="refuse", model_roles=(),
                 require_roles=()):
    from myoforge.runtime import Kernel, bundled_names

    if model in bundled_names() or not (model.endswith(".cellml") or Path(model).exists()):
        if any(roles) or model_roles:
            k = Kernel(model)
            declared = ", ".join(f"{r}={e['name']}" for r, e in k.roles.items()) or "none"
            raise ValueError(
                f"--input/--parameter/--output/--role choose the roles of a CellML file's variables at generation; "
                f"the bundled {model} was built with inputs {', '.join(k.input_names) or 'none'}, parameters "
                f"{', '.join(k.parameter_names) or 'none'}, outputs {', '.join(k.output_names) or 'none'} and "
                f"roles {declared}: give the CellML file ({_bundled_file(model) or 'its path'}) to choose others")
        return Kernel(model)
    from myoforge.codegen import compile_model

    return Kernel(compile_model(model, *roles, strict=strict, parameter_file=parameter_file,
                                missing_values=missing_values, roles=model_roles, require_roles=require_roles))


def _check_targets(args, save_suffixes):
    """--save and --plot are checked before the simulation, not after it."""
    from myoforge.runtime.io import checked_target

    if args.save:
        checked_target(args.save, save_suffixes, "--save")
    if args.plot:
        checked_target(args.plot, (".png", ".pdf", ".svg"), "--plot")


def _write_outputs(args, save, plot) -> int:
    """``--save`` and ``--plot`` of the simulate commands: ``save(path)``, ``plot(path)``."""
    if args.save:
        written = save(args.save)
        print(f"saved {written}")
    if args.plot:
        plot(args.plot)
        print(f"plot written to {args.plot}")
    return 0


def _cmd_simulate_cell(args):
    from myoforge.runtime import parse_protocol, simulate

    _check_targets(args, (".npz", ".csv"))
    kernel = _load_kernel(args.model, (args.input, _with_set(args.model, args.parameter, args.set), args.output),
                          args.strict, args.parameter_file, args.missing_values, _role_args(args))
    values = _set_values(kernel, args.set, args.model)
    inputs = {}
    if args.protocol and args.protocol != "builtin":
        if not kernel.input_names:
            raise ValueError(f"{kernel.name} has no inputs for --protocol to drive")
        target = args.protocol_input or kernel.input_names[0]
        inputs[target] = parse_protocol(args.protocol)
    known = set(kernel.state_names) | set(kernel.output_names) | set(kernel.input_names)
    for name in args.plot_states or ():
        if name not in known:
            close = [n for n in sorted(known) if n.rsplit("/", 1)[-1] == name.rsplit("/", 1)[-1]]
            raise ValueError(f"--plot-states: {kernel.name} has no state, output or input '{name}'"
                             + (f"; did you mean {', '.join(close)}?" if close else ""))
    dt_out = args.dt_out or args.duration / 20000.0
    result = simulate(kernel, args.duration, dt_out=dt_out, inputs=inputs, rtol=args.rtol,
                      atol=args.atol, max_step=args.max_step, backend=args.backend, progress=not args.quiet,
                      sensitivities=args.sensitivity or None, parameters=values or None, pre=args.pre_pace,
                      limit_cycle=args.limit_cycle if args.limit_cycle is not None else False,
                      pre_period=args.pace_period)
    a2 = kernel.roles.get("crossbridge_a2", {}).get("name")
    print(result.summary(extra=a2))
    pacing = result.stats.get("pre_pacing")
    if pacing:
        unit = kernel.units.get(kernel.voi_name, "")
        line = f"pre-paced {pacing['periods']} period(s) of {pacing['period']:g} {unit}"
        if pacing["converged"] is not None:
            line += (f"; limit cycle {'reached' if pacing['converged'] else 'NOT reached'} (tolerance "
                     f"{pacing['tolerance']:g}: the last period changed a state by {pacing['last_change']:.3g} of it)")
        print(line)
    if args.sensitivity:
        v = kernel.membrane_potential() or kernel.state_names[0]
        for name in args.sensitivity:
            s = result.sensitivity(v, name)
            print(f"  d({v})/d({name}): largest magnitude {np.max(np.abs(s)):.4g} at t = "
                  f"{result.t[int(np.argmax(np.abs(s)))]:.4g}; at the end {s[-1]:.4g}")
        if args.save and str(args.save).lower().endswith(".csv"):
            print("  (the sensitivities are saved in .npz files only)")
    def plot(path):
        from myoforge.runtime.plot import plot_cell

        plot_cell(result, path, variables=args.plot_states or None)

    return _write_outputs(args, result.to_csv if str(args.save).lower().endswith(".csv") else result.to_npz, plot)


def _bound(text):
    """--bound C/V=LO:HI"""
    name, sep, rng = text.partition("=")
    lo, sep2, hi = rng.partition(":")
    if not sep or not sep2 or not name.strip():
        raise argparse.ArgumentTypeError(f"expected C/V=LO:HI, got {text!r}")
    try:
        b = (float(lo) if lo.strip() else -math.inf, float(hi) if hi.strip() else math.inf)
    except ValueError:
        raise argparse.ArgumentTypeError(f"the bounds in {text!r} are not numbers") from None
    if any(math.isnan(v) for v in b) or not b[0] < b[1]:
        raise argparse.ArgumentTypeError(f"need LO < HI, got {text!r}")
    return name.strip(), b


def _cmd_fit(args):
    from myoforge.runtime import parse_protocol
    from myoforge.runtime.fit import fit, read_target_csv
    from myoforge.runtime.io import atomic_write, checked_target

    if not args.parameter or args.parameter == ["all"]:
        raise ValueError("--parameter: name at least one parameter (or state, for its initial value) to fit")
    if args.save:
        checked_target(args.save, (".toml",), "--save")
    fitted = [n for n in args.parameter if n != "all"]
    cellml = args.model.endswith(".cellml") or Path(args.model).exists()
    compiled = _with_set(args.model, [n for n in args.parameter], args.set) if cellml else []
    kernel = _load_kernel(args.model, (args.input, compiled, args.output), args.strict, args.parameter_file,
                          args.missing_values, _role_args(args))
    target = read_target_csv(args.target, args.fit_variable or None)
    if not args.fit_variable:  # every column: the inputs of simulate-cell --save's own CSV are not fitted
        inputs_seen = [v for v in target.traces if v in kernel.input_names]
        for v in inputs_seen:
            del target.traces[v]
        if inputs_seen:
            print(f"not fitted (inputs of the model): {', '.join(inputs_seen)}")
    inputs = {}
    if args.protocol and args.protocol != "builtin":
        if not kernel.input_names:
            raise ValueError(f"{kernel.name} has no inputs for --protocol to drive")
        inputs[args.protocol_input or kernel.input_names[0]] = parse_protocol(args.protocol)
    bounds = dict(args.bound or [])
    unknown = set(bounds) - set(fitted)
    if unknown:
        raise ValueError(f"--bound: '{sorted(unknown)[0]}' is not among the fitted --parameter names")
    print(f"fitting {', '.join(fitted)} of {kernel.name} to {', '.join(target.traces)} from {args.target}")
    values = _set_values(kernel, [(n, v) for n, v in args.set if n not in fitted], args.model)
    initial = {n: v for n, v in args.set if n in fitted}  # --set on a fitted parameter: where the fit starts
    result = fit(kernel, target, fitted, bounds=bounds, log_scale=not args.linear, inputs=inputs, rtol=args.rtol,
                 atol=args.atol, max_iterations=args.max_iterations, initial=initial or None,
                 fixed_parameters=values or None)
    print(result.summary())
    if args.save:
        lines = [f"# fitted by myoforge fit to {args.target}: cost {result.cost:.6g}, {result.message}", "[values]"]
        lines += [f'"{n}" = {v!r}' for n, v in result.values.items()]
        text = "\n".join(lines) + "\n"
        written = atomic_write(checked_target(args.save, (".toml",), "--save"), lambda f: f.write(text), text=True)
        print(f"saved {written}")
    return 0 if result.success else 1


def _cmd_simulate_fibre(args):
    import numpy as np

    from myoforge.runtime.fibre import simulate_fibre

    _check_targets(args, (".npz",))
    from myoforge.runtime.fibre import CellRoles

    kernel = _load_kernel(args.model, (args.input, _with_set(args.model, args.parameter, args.set), args.output),
                          args.strict, args.parameter_file, args.missing_values, _role_args(args),
                          require_roles=("voltage", "stimulus"))  # refused before the C compile if missing
    values = _set_values(kernel, args.set, args.model)
    roles = CellRoles.for_kernel(kernel, capacitance_value=args.capacitance)
    stim = args.stimulus
    if stim not in ("end", "centre", "center"):
        if not stim.isdigit():
            raise ValueError(f"--stimulus must be end, centre or a node index, got {stim!r}")
        stim = int(stim)
    firing = args.firing_times
    tissue = {k: v for k, v in (("Am", args.am), ("sigma_i", args.sigma_i), ("sigma_e", args.sigma_e)) if v is not None}
    if args.own_stimulus:
        from myoforge.runtime.cell import default_inputs
        from myoforge.runtime.protocols import pulse_times

        own = default_inputs(kernel, kernel.parameters(values or None)).get(roles.stimulus)
        if own is None or not kernel.input_has_default[kernel.input_names.index(roles.stimulus)]:
            raise ValueError(f"--own-stimulus: {kernel.name}'s stimulus {roles.stimulus} has no equation of its own "
                             "in the model; give --firing-times")
        firing, width = pulse_times(own, 0.0, args.duration)
        firing = [float(t) for t in firing]
        tissue["stimulus_duration"] = width
        print(f"the model's own stimulus: {len(firing)} pulse(s) of {width:g} ms from t = {firing[0]:g} ms, each "
              f"at --stimulus-current {args.stimulus_current:g} uA/mm^3 at the stimulated node")
    theta = {"implicit-euler": 1.0, "crank-nicolson": 0.5}[args.diffusion]
    result = simulate_fibre(kernel, args.duration, length=args.length, dx=args.dx, stimulus=stim,
                            firing_times=firing, dt=args.dt, splitting=args.split, theta=theta,
                            coupling=args.coupling, reaction=args.reaction, dt_record=args.dt_record,
                            progress=not args.quiet, roles=roles, stimulus_current=args.stimulus_current,
                            stimulus_step=args.stimulus_step, adaptive=args.adaptive, cell_parameters=values or None,
                            **tissue)
    st = result.stats
    stim_input = roles.stimulus
    if not args.own_stimulus and stim_input in kernel.input_names and \
            kernel.input_has_default[kernel.input_names.index(stim_input)]:
        print(f"note: the stimulus {stim_input} follows --firing-times ({', '.join(f'{t:g}' for t in firing)} ms); "
              "the model's own equation for it (its own stimulus protocol) is not used in the fibre; "
              "--own-stimulus takes its pulse times instead")
    print(f"{result.model}: {len(result.x)} nodes, dx = {args.dx} mm, dt = {args.dt} ms, {args.split} splitting, "
          f"{args.reaction} reaction, the pulse in the {args.stimulus_step} step"
          + (", adaptive steps" if args.adaptive else ""))
    print(f"propagated AP peak = {result.propagated_peak():.2f} mV (median over nodes > 2 mm from the stimulus); "
          f"at the stimulated node {result.peak_V[result.stimulus_node]:.1f} mV; activated nodes: "
          f"{int(np.isfinite(result.activation_time).sum())}/{len(result.x)}")
    try:
        x1, x2 = result.cv_window()
        s = result.x[result.stimulus_node]
        print(f"conduction velocity = {result.conduction_velocity(x1, x2):.4f} m/s (activation times at x = {x1:.2f} "
              f"and {x2:.2f} mm, {abs(x1 - s):.2f}-{abs(x2 - s):.2f} mm from the stimulus: 1/4 and 3/4 of the way to "
              "the far end; a wave from a cell not at rest speeds up as it travels, so a window nearer the "
              "stimulus gives a lower value, see docs/fibre.md)")
    except ValueError as exc:
        print(f"conduction velocity: {exc}")
    print(f"time: {st['wall_seconds']:.2f} s wall (reaction {st['reaction']:.2f} s, diffusion {st['diffusion']:.2f} s, "
          f"extracellular {st['extracellular']:.2f} s)")
    def plot(path):
        from myoforge.runtime.plot import plot_fibre

        plot_fibre(result, path)

    return _write_outputs(args, result.save, plot)


def _cmd_build_muscle(args):
    from myoforge.runtime.muscle import build_muscle, write_outputs

    s = build_muscle(args.config)
    units = [int(v) for v in args.plot_units.split(",") if v.strip()] if args.plot_units else None
    paths = write_outputs(s, args.out, plot_units=units)
    fb, mu = s.fibres, s.units
    print(f"{s.muscle.source}: {len(s.muscle.mesh.elements)} elements, "
          + ", ".join(f"{c.name} {len(c.elements)}" for c in s.muscle.compartments))
    print(f"{len(fb)} fibres (diameter {fb.diameter * 1000:g} um), {len(fb.x)} grid points "
          f"(spacing {fb.gp_spacing:g} mm), fibre length {fb.length.mean():.1f} mm mean")
    print(f"{len(mu)} motor units: sizes {' '.join(str(v) for v in mu.sizes)}; "
          f"{int(mu.slow.sum())} slow ({100 * mu.sizes[mu.slow].sum() / mu.sizes.sum():.1f} % of fibres); "
          f"last/first {mu.sizes[-1] / mu.sizes[0]:.3f}")
    t = s.timings
    print(f"time: {t['total']:.2f} s (mesh {t['mesh']:.2f}, fibres {t['fibres']:.2f}, motor units "
          f"{t['motor_units']:.2f})")
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0


def _cmd_check(args):
    from myoforge.check import run_check, summary

    def progress(row):
        print(f"{row['outcome']:18s} {row['file']}", file=sys.stderr, flush=True)

    rows = run_check(args.paths, jobs=args.jobs, timeout=args.timeout, duration=args.duration,
                     strict=args.strict, parameter_file=args.parameter_file, report=args.report,
                     progress=None if args.quiet else progress, missing_values=args.missing_values)
    print(summary(rows))
    if args.report:
        print(f"report: {args.report}")
    return 0


def _cmd_simulate_muscle(args):
    from myoforge.runtime.muscle.run import simulate_muscle

    result, paths = simulate_muscle(args.config, args.out, resume=args.resume, progress=not args.quiet,
                                    processes=args.processes, mpi=args.mpi, murf_cache=args.murf_cache)
    if result is None:  # an MPI rank other than 0: rank 0 reports
        return 0
    from myoforge.runtime.muscle.force import polyfit6

    m = result.magnitude
    _, _, r2 = polyfit6(result.t, m)
    t = result.timings
    print(f"{len(result.slow)} motor units, {result.t[-1]:g} ms: peak |F| = {m.max():.4g} N at t = "
          f"{result.t[int(np.argmax(m))]:g} ms, final {m[-1]:.4g} N; 6th-order fit R^2 = {r2:.4f}")
    print(f"time: MURFs {t['murfs_wall']:.1f} s wall ({t['murfs_cpu']:.1f} s CPU), mapping {t['mapping']:.2f} s, "
          f"mechanics {t['mechanics']:.1f} s ({t['newton_iterations']} Newton iterations)")
    if "murf_intervals" in t:
        c = t["murf_intervals"]
        print(f"MURF intervals: {c['run']} run, {c['shared']} shared with a unit of the same firing history, "
              f"{c['from_cache']} from the MURF cache")
    if result.beyond_murf:
        print(f"note: {result.beyond_murf} grid points lie farther from their junction than half the MURF's length; "
              "they take the MURF's end value ([murf] length_mm)")
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0


def _cmd_study(args):
    from myoforge.runtime.muscle.study import load_study, r_squared, run_study

    study = load_study(args.experiment)
    if args.only:
        labels = [r.label for r in study.runs]
        unknown = [o for o in args.only if o not in labels]
        if unknown:
            raise ValueError(f"--only {unknown[0]!r}: {args.experiment} has the runs {', '.join(map(repr, labels))}")
    out = Path(args.out)
    print(f"[{study.section}] {study.title}: {len(study.runs)} run(s) x {len(study.seeds)} seed(s) -> {out}",
          flush=True)
    records = run_study(study, out, murf_cache=args.murf_cache or out / "murf_cache", processes=args.processes,
                        progress=not args.quiet, only=args.only or None,
                        log=lambda line: print(line, flush=True))
    print(f"{'run':28s} {'seed':>4s} {'peak |F| (N)':>12s} {'at (ms)':>8s} {'R^2 (eq. 5.2)':>13s}  folder")
    for label, by_seed in records.items():
        for seed, r in by_seed.items():
            i = int(np.argmax(r.force))
            print(f"{label:28s} {seed:4d} {r.force[i]:12.4g} {r.t[i]:8.4g} {r_squared(r.t, r.force):13.4f}  {r.folder}")
    missing = [(r.label, seed) for r in study.runs for seed in study.seeds if seed not in records.get(r.label, {})]
    if missing:
        print(f"not run (--only): {', '.join(f'{lab} seed {sd}' for lab, sd in missing)}")
    return 0


def _cmd_run(args):
    from myoforge.sedml import run, run_archive, write_log

    source = args.input or args.file
    if source is None:
        raise ValueError("run: give a SED-ML file or a COMBINE archive (myoforge run FILE, or -i ARCHIVE)")
    source = Path(source)
    out = Path(args.output or (source.with_suffix("") if source.suffix else source.parent / "out"))
    out.mkdir(parents=True, exist_ok=True)
    logs = run_archive(source, out) if source.suffix.lower() in (".omex", ".zip") else [run(source, out)]
    log = write_log(logs, out)
    for g in logs:
        print(f"{g['location']}: {g['status']} ({g['seconds']:.2f} s)")
        for section in ("tasks", "outputs"):
            for k, v in g[section].items():
                print(f"  {section[:-1]} {k}: {v['status']}" + (f" ({v['reason']})" if "reason" in v else ""))
        for k, v in g["skipped"].items():
            print(f"  not executed: {k}: {v}")
    print(f"results in {out}, log {log}")
    return 0 if all(g["status"] == "SUCCEEDED" for g in logs) else 1


def _cmd_compare_force(args):
    from myoforge.runtime.muscle.force import polyfit6, read_force_csv, rms_difference

    a, b = read_force_csv(args.a), read_force_csv(args.b)
    if len(a["time_ms"]) != len(b["time_ms"]) or not np.allclose(a["time_ms"], b["time_ms"]):
        raise ValueError(f"{args.a} and {args.b} are not on the same times; compare runs of the same protocol")
    for name, d in ((args.a, a), (args.b, b)):
        _, _, r2 = polyfit6(d["time_ms"], d["F_N"])
        print(f"{name}: peak {d['F_N'].max():.4g} N, R^2 (6th-order fit, eq. 5.2) = {r2:.4f}")
    _, fa, _ = polyfit6(a["time_ms"], a["F_N"])
    _, fb, _ = polyfit6(b["time_ms"], b["F_N"])
    print(f"RMS difference (eq. 5.5, each trace / its maximum): {rms_difference(a['F_N'], b['F_N']):.4f}; "
          f"of the fitted curves: {rms_difference(fa, fb):.4f}")
    return 0


def _cmd_reference(args):
    from myoforge.verify import make_reference, pair_files

    src = Path(args.model)
    pairs = pair_files(src, args.out) if src.is_dir() else [(src, Path(args.out))]
    for model, out in pairs:
        ref = make_reference(model, args.duration, points=args.points, values=dict(args.set), method=args.method)
        out.parent.mkdir(parents=True, exist_ok=True)
        ref.save(out)
        print(f"{out}: {ref.how}", flush=True)
    return 0


def _cmd_verify(args):
    from myoforge.verify import VerifyError, pair_files, verify

    src = Path(args.model)
    if src.is_dir():
        if args.references is None:
            raise ValueError(f"verify {src}: a folder needs --references DIR (a reference per model, same path)")
        pairs = pair_files(src, args.references)
    else:
        if args.reference is None:
            raise ValueError(f"verify {src}: give --reference REF.npz (made by 'myoforge reference')")
        pairs = [(src, Path(args.reference))]
    failed = 0
    for model, ref in pairs:
        try:
            c = verify(model, ref, rtol=args.rtol, atol=args.atol, backend=args.backend)
        except VerifyError as exc:
            if len(pairs) == 1:
                raise
            print(f"{model}: error: {exc}", flush=True)
            failed += 1
            continue
        print(c.summary(), flush=True)
        if not c.passed or args.table:
            print(c.table(args.worst), flush=True)
        if args.plot and (not c.passed or len(pairs) == 1):
            plot = Path(args.plot)
            if len(pairs) > 1:
                plot = plot.with_name(f"{plot.stem}_{model.stem}{plot.suffix or '.png'}")
            print(f"  worst state against the reference: {c.plot(plot)}")
        failed += not c.passed
    if len(pairs) > 1:
        print(f"{len(pairs) - failed} of {len(pairs)} models within tolerance")
    return 1 if failed else 0


def _cmd_cache(args):
    from myoforge.codegen import build

    if args.action == "clean":
        removed = build.clean_cache(everything=args.all)
        print(f"removed {len(removed)} item(s) from {build.cache_dir()}")
        return 0
    r = build.cache_report()
    litter = ", ".join(f"{n} {k}" for k, n in r["litter"].items() if n) or "none"
    print(f"cache: {r['path']}")
    print(f"  {r['entries']} compiled model(s), {r['entry_bytes'] / 1e6:.1f} MB")
    print(f"  leftovers: {litter} ({r['litter_bytes'] / 1e6:.1f} MB); {r['locks']} lock file(s)")
    print("  'myoforge cache clean' removes the leftovers; 'myoforge cache clean --all' empties the cache")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from myoforge import __version__

    p = _Parser(prog="myoforge", description="CellML models to compiled kernels and simulations")
    p.add_argument("--version", action="version", version=f"myoforge {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="describe a CellML model")
    s.add_argument("model")
    _source(s)
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("generate", help="write the generated .c/.h/.pyx")
    s.add_argument("model")
    _roles(s)
    s.add_argument("-o", required=True, metavar="DIR")
    s.add_argument("--timings", action="store_true", help="print the seconds of each stage on stderr")
    s.set_defaults(func=_cmd_generate)

    s = sub.add_parser("compile", help="build the kernels into the cache and print the module path")
    s.add_argument("model")
    _roles(s)
    s.add_argument("--require-role", action="append", default=[], metavar="ROLE",
                   help="refuse the model, before the C compile, if this role is not declared; repeatable")
    s.add_argument("--timings", action="store_true", help="print the seconds of each stage of the build on stderr")
    s.set_defaults(func=_cmd_compile)

    s = sub.add_parser("simulate-cell", help="simulate one cell")
    s.add_argument("model", help="bundled model name (e.g. shorten_fast) or a CellML file")
    s.add_argument("--duration", type=_number("positive"), required=True, help="in the model's time units (ms for Shorten)")
    s.add_argument("--dt-out", type=_number("positive"), default=None, help="output interval (default: duration/20000)")
    s.add_argument("--protocol", default="builtin",
                   help="builtin | constant:A | pulses:A,WIDTH,PERIOD[,START[,COUNT]] | times:A,WIDTH,T1;T2;...")
    s.add_argument("--protocol-input", default=None, help="input the protocol drives (default: the first)")
    s.add_argument("--rtol", type=_number("positive"), default=1e-6)
    s.add_argument("--atol", type=_number("positive"), default=1e-8)
    s.add_argument("--max-step", type=_number("nonnegative"), default=0.0,
                   help="largest step, in the model's time units (0: no limit)")
    s.add_argument("--backend", choices=("auto", "lsoda", "cvode"), default="auto",
                   help="auto: CVODE in C where built, else LSODA (SciPy)")
    s.add_argument("--plot", default=None, metavar="PNG")
    s.add_argument("--plot-states", type=lambda v: [x.strip() for x in v.split(",") if x.strip()], default=None,
                   metavar="C/V,C/V", help="what --plot shows, one panel each (states, outputs or inputs; default: "
                                           "the membrane potential and A_2 where declared)")
    s.add_argument("--save", default=None, metavar="NPZ|CSV")
    s.add_argument("--sensitivity", action="append", default=[], metavar="C/V",
                   help="forward sensitivity to this parameter (or a state's initial value), on CVODES; repeatable; "
                        "saved in --save out.npz")
    _roles(s)
    _settable(s)
    s.add_argument("--pre-pace", type=_number("nonnegative", integer=True), default=0, metavar="N",
                   help="run the protocol's first period N times first and start from the final state "
                        "(with --limit-cycle: at most N periods, default 1000)")
    s.add_argument("--limit-cycle", type=_number("positive"), nargs="?", const=1e-6, default=None, metavar="TOL",
                   help="pre-pace until no state changes over a period by more than TOL * |y| + atol (default 1e-6)")
    s.add_argument("--pace-period", type=_number("positive"), default=None, metavar="P",
                   help="the period to pre-pace over (default: the protocol's own)")
    s.set_defaults(func=_cmd_simulate_cell)

    s = sub.add_parser("simulate-fibre", help="simulate one fibre (1D bidomain, operator splitting)")
    s.add_argument("--model", default="shorten_fast", help="bundled model name or a CellML file")
    s.add_argument("--length", type=_number("positive"), default=32.0, help="mm (default 32)")
    s.add_argument("--dx", type=_number("positive"), default=0.0625, help="grid spacing in mm (default 0.0625)")
    s.add_argument("--duration", type=_number("positive"), required=True, help="ms")
    s.add_argument("--dt", type=_number("positive"), default=0.01, help="splitting time step in ms (default 0.01)")
    s.add_argument("--stimulus", default="end", help="end | centre | a node index (default end)")
    s.add_argument("--firing-times", type=_times, default=[0.0], help="stimulus times in ms, comma-separated (default 0)")
    s.add_argument("--own-stimulus", action="store_true",
                   help="the pulse times and width of the model's own stimulus equation instead of --firing-times "
                        "(the amplitude at the stimulated node stays --stimulus-current)")
    s.add_argument("--split", choices=("godunov", "strang"), default="godunov")
    s.add_argument("--diffusion", choices=("implicit-euler", "crank-nicolson"), default="implicit-euler")
    s.add_argument("--coupling", choices=("lagged", "implicit"), default="lagged",
                   help="phi_e in the diffusion step: from the previous step (thesis) or solved with it")
    s.add_argument("--reaction", choices=("sdirk2", "backward_euler", "heun", "lsoda"), default="sdirk2")
    s.add_argument("--stimulus-step", choices=("reaction", "diffusion"), default="diffusion",
                   help="the splitting step that gets the pulse: diffusion (default; the stimulated node converges "
                        "in dt) or reaction (the thesis; docs/fibre.md)")
    s.add_argument("--adaptive", action="store_true",
                   help="multirate steps at rest (Godunov, implicit-Euler diffusion, sdirk2 or backward_euler only)")
    s.add_argument("--dt-record", type=_number("positive"), default=0.1, help="ms between recorded V, phi_e (default 0.1)")
    s.add_argument("--stimulus-current", type=_number("positive"), default=8000.0,
                   help="uA/mm^3 at the stimulated node (default 8000, the thesis')")
    s.add_argument("--am", type=_number("positive"), default=None, metavar="PER_MM",
                   help="surface-to-volume ratio A_m in 1/mm (default: the thesis' skeletal muscle, 50)")
    s.add_argument("--sigma-i", type=_number("positive"), default=None, metavar="MS_PER_MM",
                   help="intracellular conductivity in mS/mm (default: the thesis', 0.893)")
    s.add_argument("--sigma-e", type=_number("positive"), default=None, metavar="MS_PER_MM",
                   help="extracellular conductivity in mS/mm (default: the thesis', 0.67)")
    s.add_argument("--capacitance", type=_number("positive"), default=None, metavar="UF_PER_CM2",
                   help="specific membrane capacitance, for a model whose stimulus is a current per capacitance "
                        "(A/F) and that declares no capacitance per area")
    s.add_argument("--save", default=None, metavar="NPZ")
    s.add_argument("--plot", default=None, metavar="PNG")
    _roles(s)
    _settable(s)
    s.set_defaults(func=_cmd_simulate_fibre)

    s = sub.add_parser("build-muscle", help="mesh, mechanical fibres and motor units from a TOML configuration")
    s.add_argument("config", metavar="CONFIG.toml")
    s.add_argument("--out", required=True, metavar="DIR",
                   help="writes mesh.vtu, fibres.vtu, motor_units.md, statistics.json (and motor_units.png)")
    s.add_argument("--plot-units", default=None, metavar="1,5,10", help="motor units to draw (Fig. 4.12-like)")
    s.set_defaults(func=_cmd_build_muscle)

    s = sub.add_parser("check", help="run the whole pipeline on every CellML file under the folders")
    s.add_argument("paths", nargs="+", metavar="DIR")
    s.add_argument("--jobs", type=_number("positive", integer=True), default=None, help="parallel processes (default: CPU count)")
    s.add_argument("--timeout", type=_number("positive"), default=300.0, help="seconds per model (default 300)")
    s.add_argument("--duration", type=_number("positive"), default=1.0,
                   help="length of the short simulation, in each model's time units (default 1)")
    s.add_argument("--report", default=None, metavar="JSONL", help="write one JSON object per model")
    _source(s)
    s.set_defaults(func=_cmd_check)

    s = sub.add_parser("simulate-muscle", help="whole muscle: recruitment or FES -> MURFs -> mechanics -> force")
    s.add_argument("config", metavar="CONFIG.toml")
    s.add_argument("--out", required=True, metavar="DIR", help="run folder: force.csv, force.png, run.json, ...")
    s.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    s.add_argument("--processes", type=_number("positive", integer=True), default=None,
                   help="worker processes for the MURFs (default: [murf] processes, else 1)")
    s.add_argument("--mpi", action="store_true",
                   help="MURFs over the MPI ranks of mpiexec -n N (pip install 'myoforge[mpi]')")
    s.add_argument("--murf-cache", default=None, metavar="DIR",
                   help="read and write MURF intervals here, so that runs with the same firing histories "
                        "(e.g. the same recruitment on another mesh) reuse them")
    s.set_defaults(func=_cmd_simulate_muscle)

    s = sub.add_parser("study", help="run an experiment file: several whole-muscle runs over seeds (docs/experiments/)")
    s.add_argument("experiment", metavar="EXPERIMENT.toml")
    s.add_argument("--out", required=True, metavar="DIR", help="one folder per run and seed: DIR/<label>/seed<k>/")
    s.add_argument("--only", action="append", default=[], metavar="LABEL", help="run only this run (repeatable)")
    s.add_argument("--processes", type=_number("positive", integer=True), default=None,
                   help="worker processes for the MURFs (default: [murf] processes, else 1)")
    s.add_argument("--murf-cache", default=None, metavar="DIR", help="shared MURF intervals (default DIR/murf_cache)")
    s.set_defaults(func=_cmd_study)

    s = sub.add_parser("run", help="run a SED-ML experiment or a COMBINE/OMEX archive (BioSimulators' -i/-o)")
    s.add_argument("file", nargs="?", default=None, metavar="FILE.sedml|ARCHIVE.omex")
    s.add_argument("-i", "--archive", dest="input", default=None, metavar="ARCHIVE", help="the experiment (as -i)")
    s.add_argument("-o", "--out-dir", dest="output", default=None, metavar="OUTDIR",
                   help="reports (CSV), plots (PNG) and log.yaml (default: beside the file, without its suffix)")
    s.set_defaults(func=_cmd_run)

    s = sub.add_parser("fit", help="least-squares fit of parameters to target traces (sensitivity Jacobian)")
    s.add_argument("model", help="bundled model name or a CellML file")
    s.add_argument("--target", required=True, metavar="CSV",
                   help="time column, then one column per state or output, headed by its name (as --save writes)")
    s.add_argument("--fit-variable", action="append", default=[], metavar="C/V",
                   help="fit to this target column only; repeatable (default: every column)")
    s.add_argument("--bound", action="append", type=_bound, default=[], metavar="C/V=LO:HI",
                   help="bounds of a fitted parameter; repeatable (default: positive on the log scale)")
    s.add_argument("--linear", action="store_true", help="fit on a linear scale (default: log scale, positive)")
    s.add_argument("--protocol", default="builtin", help="as simulate-cell's")
    s.add_argument("--protocol-input", default=None)
    s.add_argument("--rtol", type=_number("positive"), default=1e-8)
    s.add_argument("--atol", type=_number("positive"), default=1e-10)
    s.add_argument("--max-iterations", type=_number("positive", integer=True), default=50)
    s.add_argument("--save", default=None, metavar="TOML", help="write the fitted values as a parameter file")
    _roles(s)
    _settable(s)
    s.set_defaults(func=_cmd_fit)

    s = sub.add_parser("compare-force", help="R^2 of each trace's 6th-order fit and their RMS difference")
    s.add_argument("a", metavar="A.csv")
    s.add_argument("b", metavar="B.csv")
    s.set_defaults(func=_cmd_compare_force)

    s = sub.add_parser("reference", help="write a reference trace made without myoforge's code generator")
    s.add_argument("model", help="a CellML file, or a folder (every *.cellml under it)")
    s.add_argument("--duration", type=_number("positive"), required=True, help="in the model's time units")
    s.add_argument("--points", type=_number("positive", integer=True), default=401,
                   help="equally spaced output times, ends included (default 401)")
    s.add_argument("--method", choices=("Radau", "BDF", "LSODA"), default="Radau",
                   help="SciPy's integrator for libCellML's generated Python (default Radau; rtol 1e-10, atol 1e-12)")
    _settable(s)
    s.add_argument("--out", required=True, metavar="REF.npz|DIR", help="the file (a folder for a folder of models)")
    s.set_defaults(func=_cmd_reference)

    s = sub.add_parser("verify", help="regenerate the kernels and compare their trace with a reference; exit 1 if off")
    s.add_argument("model", help="a CellML file, or a folder (with --references)")
    s.add_argument("--reference", default=None, metavar="REF.npz")
    s.add_argument("--references", default=None, metavar="DIR", help="for a folder: REF at the same relative path")
    s.add_argument("--rtol", type=_number("positive"), default=1e-4, help="of each state's range (default 1e-4)")
    s.add_argument("--atol", type=_number("nonnegative"), default=1e-10, help="absolute slack (default 1e-10)")
    s.add_argument("--backend", choices=("auto", "cvode", "lsoda"), default="auto")
    s.add_argument("--worst", type=_number("positive", integer=True), default=5, help="states in the table (default 5)")
    s.add_argument("--table", action="store_true", help="print the table of the worst states even when it passes")
    s.add_argument("--plot", default=None, metavar="PNG", help="the worst state against the reference")
    s.set_defaults(func=_cmd_verify)

    s = sub.add_parser("cache", help="show or clean the kernel cache")
    s.add_argument("action", choices=("info", "clean"))
    s.add_argument("--all", action="store_true", help="with clean: remove every compiled model too")
    s.set_defaults(func=_cmd_cache)
    for parser in (p, *sub.choices.values()):  # before or after the command: myoforge -q check ... / check ... -q
        _verbosity(parser, top=parser is p)
    return p


def _verbosity(parser, top: bool) -> None:
    # SUPPRESS on the commands: an option not given after the command keeps the value given before it
    default = {} if top else {"default": argparse.SUPPRESS}
    parser.add_argument("-v", "--verbose", action="count", help="more messages (the code generator's stage times)",
                        **({"default": 0} if top else default))
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="only warnings and errors: no progress (and with check, no line per model)", **default)


class _StderrHandler(logging.StreamHandler):
    """Writes to the ``sys.stderr`` of the moment (a caller that swaps it, as pytest does, is followed)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def _configure_logging(verbose: int, quiet: bool) -> None:
    """The ``myoforge`` loggers to stderr: progress records (long runs off a terminal) at INFO, the code
    generator's stage times at DEBUG (``-v``), only warnings and errors with ``-q``."""
    logger = logging.getLogger("myoforge")
    for h in [h for h in logger.handlers if getattr(h, "_myoforge_cli", False)]:
        logger.removeHandler(h)  # main() called again in one process (tests, a notebook): one handler
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    handler._myoforge_cli = True
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)


def _runtime_errors() -> tuple:
    """The runtime's error class where the runtime was imported: a command that never imported it (compile,
    generate, info) cannot have raised one, and does not pay the runtime's import (SciPy, 0.5 s)."""
    errors = sys.modules.get("myoforge.runtime.errors")
    return (errors.RuntimeErrorBase,) if errors is not None else ()


def main(argv=None) -> int:
    from myoforge.codegen.errors import CodegenError

    args = build_parser().parse_args(argv)
    _configure_logging(args.verbose, args.quiet)
    import signal

    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        # kill (SIGTERM) unwinds like Ctrl-C: compilers and worker processes are ended, temporary files removed
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        return args.func(args)
    except KeyboardInterrupt:  # Ctrl-C: one line, the shell's status for SIGINT
        print("myoforge: interrupted", file=sys.stderr)
        return 130
    except (CodegenError, ValueError, KeyError, OSError, *_runtime_errors()) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"myoforge: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
