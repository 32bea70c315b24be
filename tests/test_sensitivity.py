"""Generated df/dp and output derivatives, forward sensitivities on CVODES, and fits (issue 18).

Every derivative is checked against central differences of the compiled kernel or of whole trajectories,
which are independent of the chain-rule code that generates them.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from myoforge.runtime import Kernel, simulate
from myoforge.runtime.sensitivity import SensitivityError, sensitivities_available

MODELS = Path(__file__).resolve().parent / "models"
needs_cvodes = pytest.mark.skipif(not sensitivities_available(), reason="CVODE backend built without CVODES")

G = "wal_environment/"
CONDUCTANCES = [G + "g_Cl_bar", G + "g_K_bar", G + "g_Na_bar", G + "J_NaK_bar"]


def central_dfdp(mod, t, y, p, u):
    out = np.zeros((mod.N_STATES, mod.N_PARAMETERS))
    for k in range(mod.N_PARAMETERS):
        h = 1e-4 * abs(p[k]) if p[k] else 1e-4  # relative (razumova has x_0 = 1e-16); smaller h: round-off
        a, b = p.copy(), p.copy()
        a[k] += h
        b[k] -= h
        out[:, k] = (mod.rhs(t, y, a, u) - mod.rhs(t, y, b, u)) / (2 * h)
    return out


def states_along(kernel, duration, n=6):
    """A few (t, y, u) points along a trajectory, where the rates are far from the initial state's."""
    r = simulate(kernel, duration, dt_out=duration / n, backend="lsoda")
    return [(float(r.t[i]), r.states[i].copy(), r.inputs[i].copy()) for i in range(1, len(r.t))]


def check_dfdp(mod, points, rtol=2e-5):
    p = mod.default_parameters()
    for t, y, u in points:
        d = mod.dfdp(t, y, p, u)
        fd = central_dfdp(mod, t, y, p, u)
        scale = np.maximum(np.abs(fd).max(axis=0, keepdims=True), 1e-12)
        assert np.all(np.abs(d - fd) <= rtol * scale + 1e-9 * np.abs(fd).max()), (t, np.abs(d - fd).max())
        # the pattern is exactly where the derivative is nonzero (up to an entry that vanishes at this point)
        assert np.all(d[np.abs(fd) > 1e-6 * scale] != 0)


def test_dfdp_shorten_against_central_differences():
    k = Kernel("shorten_fast")
    mod = k.module
    assert mod.DFDP_NNZ > 0 and len(mod.DFDP_INDPTR) == mod.N_PARAMETERS + 1
    check_dfdp(mod, states_along(k, 8.0))
    # batch: the same values, cell by cell (structure of arrays)
    (t, y, u), = states_along(k, 5.0, n=1)
    p = mod.default_parameters()
    yb = np.repeat(y[:, None], 3, axis=1).copy()
    yb[0, 1] += 1.0
    pb = np.repeat(p[:, None], 3, axis=1).copy()
    pb[1, 2] *= 1.3
    ub = np.repeat(u[:, None], 3, axis=1).copy()
    vb = mod.dfdp_batch(t, yb, pb, ub)
    for c in range(3):
        assert np.allclose(vb[:, c], mod.dfdp_values(t, yb[:, c].copy(), pb[:, c].copy(), u), rtol=1e-13, atol=0)


def test_output_derivatives_shorten_against_central_differences():
    k = Kernel("shorten_fast")
    mod = k.module
    p = mod.default_parameters()
    for t, y, u in states_along(k, 6.0, n=3):
        d_dy, d_dp = mod.output_derivatives(t, y, p, u)
        for j in range(mod.N_STATES):
            h = 1e-6 * max(abs(y[j]), 1e-3)
            a, b = y.copy(), y.copy()
            a[j] += h
            b[j] -= h
            fd = (mod.outputs(t, a, p, u) - mod.outputs(t, b, p, u)) / (2 * h)
            assert np.allclose(d_dy[:, j], fd, rtol=1e-5, atol=1e-7 * (np.abs(fd).max() + 1)), (j, d_dy[:, j], fd)
        for q in range(mod.N_PARAMETERS):
            h = 1e-6 * max(abs(p[q]), 1e-3)
            a, b = p.copy(), p.copy()
            a[q] += h
            b[q] -= h
            fd = (mod.outputs(t, y, a, u) - mod.outputs(t, y, b, u)) / (2 * h)
            assert np.allclose(d_dp[:, q], fd, rtol=1e-5, atol=1e-9 * (np.abs(fd).max() + 1))


@pytest.mark.parametrize("name, duration", [("hh_axon.cellml", 2.0), ("hill85.cellml", None)])
def test_dfdp_every_constant_of_small_models(name, duration):
    """parameters='all': every literal a parameter, so df/dp runs through every equation of the model."""
    from conftest import compiled

    mod = compiled(MODELS / name, parameters="all")  # hh_axon's is shared with test_fold_and_parameters
    k = Kernel(mod)
    if duration is None:  # hill85 blows up by design: perturbed initial states instead of a trajectory
        rng = np.random.default_rng(1)
        y0 = k.initial_state()
        points = [(0.0, y0 * (1 + 0.2 * rng.standard_normal(y0.shape)), np.zeros(mod.N_INPUTS)) for _ in range(3)]
    else:
        points = states_along(k, duration, n=3)
    check_dfdp(mod, points, rtol=1e-4)


def test_piecewise_constant_functions_are_differentiated_between_their_jumps():
    """floor/ceiling/Mod of a parameter (a periodic stimulus, floor(t/period), as in Hund-Rudy 2004 with every
    constant a parameter): sympy leaves an unprintable Derivative(floor); the pass gives the value between jumps.
    Hund-Rudy's df/dp then matched central differences (checked once; its compile is left out for time)."""
    import sympy as sp

    from myoforge.codegen.passes.jacobian import _diff

    t, p = sp.symbols("t p", real=True)
    assert _diff(sp.floor(t / p), p) == 0
    assert sp.simplify(_diff(p * sp.ceiling(t / p), p) - sp.ceiling(t / p)) == 0
    d = _diff(sp.Mod(t, p) * p, p)  # Mod(t, p) = t - p*floor(t/p): d/dp = -floor(t/p) between jumps
    at = {t: 7.3, p: 2.0}
    assert float(d.subs(at)) == pytest.approx(float((sp.Mod(t, p) - p * sp.floor(t / p)).subs(at)))
    assert not _diff(sp.floor(t / p) * sp.exp(p), p).has(sp.Derivative, sp.Subs)


def fd_trajectory(kernel, name, h_rel, **kw):
    """Central difference of the whole trajectory with respect to a parameter or an initial value."""
    def run(delta):
        if name in kernel.parameter_names:
            return simulate(kernel, parameters={name: base + delta}, **kw).states
        return simulate(kernel, y0={name: base + delta}, **kw).states
    base = (kernel.parameters()[kernel.parameter_index(name)] if name in kernel.parameter_names
            else kernel.initial_state()[kernel.state_index(name)])
    h = h_rel * max(abs(base), 1e-3)
    return (run(h) - run(-h)) / (2 * h)


@needs_cvodes
@pytest.mark.parametrize("method", ["simultaneous", "staggered"])
def test_sensitivities_against_finite_differences_of_trajectories(method):
    k = Kernel("shorten_fast")
    names = [G + "g_K_bar", G + "g_Na_bar", G + "vS"]  # two parameters and one initial value
    kw = dict(duration=12.0, dt_out=0.25, rtol=1e-10, atol=1e-12)
    r = simulate(k, sensitivities=names, sensitivity_method=method, **kw)
    assert r.stats["backend"] == "cvode" and r.stats["sensitivity_rhs_evaluations"] > 0
    for name in names:
        fd = fd_trajectory(k, name, 1e-4, **kw)
        for state in (G + "vS", "razumova/A_2", "razumova/Ca_1"):
            j = k.state_index(state)
            s = r.sensitivity(state, name)
            scale = np.abs(fd[:, j]).max()
            assert scale > 0
            assert np.abs(s - fd[:, j]).max() <= 2e-4 * scale, (name, state, np.abs(s - fd[:, j]).max() / scale)
    # the initial-value sensitivity starts at the unit vector
    assert r.sensitivity(G + "vS", G + "vS")[0] == 1.0
    assert r.sensitivity("razumova/A_2", G + "vS")[0] == 0.0


@needs_cvodes
def test_output_sensitivity_against_finite_differences():
    k = Kernel("shorten_fast")
    out = G + "I_ionic_s"
    kw = dict(duration=6.0, dt_out=0.5, rtol=1e-10, atol=1e-12)
    r = simulate(k, sensitivities=[G + "g_Cl_bar"], **kw)
    p0 = k.parameters()[k.parameter_index(G + "g_Cl_bar")]
    h = 1e-5 * p0
    a = simulate(k, parameters={G + "g_Cl_bar": p0 + h}, **kw)[out]
    b = simulate(k, parameters={G + "g_Cl_bar": p0 - h}, **kw)[out]
    fd = (a - b) / (2 * h)
    s = r.sensitivity(out, G + "g_Cl_bar")
    assert np.abs(s - fd).max() <= 2e-4 * np.abs(fd).max()


@needs_cvodes
def test_sensitivity_refusals():
    k = Kernel("shorten_fast")
    with pytest.raises(SensitivityError, match="neither a parameter nor a state"):
        simulate(k, 1.0, sensitivities=[G + "g_IR_bar"])
    with pytest.raises(SensitivityError, match="CVODES"):
        simulate(k, 1.0, sensitivities=[G + "g_K_bar"], backend="lsoda")
    with pytest.raises(SensitivityError, match="twice"):
        simulate(k, 1.0, sensitivities=[G + "g_K_bar", G + "g_K_bar"])
    r = simulate(k, 1.0)
    with pytest.raises(KeyError, match="no sensitivities"):
        r.sensitivity(G + "vS", G + "g_K_bar")


@needs_cvodes
def test_parameter_that_moves_a_switch_is_refused(tmp_path):
    """A stimulus whose start time t_on is a parameter: the trajectory jumps where that edge moves, which
    forward sensitivities do not carry; through a built-in input the generated df/dp would miss it."""
    from myoforge.codegen import compile_model

    text = (MODELS / "hh_small.cellml").read_text()
    text = text.replace('<cn cellml:units="ms">1</cn>', "<ci>t_on</ci>", 1)
    text = text.replace('<variable name="i_stim"', '<variable name="t_on" units="ms" initial_value="1"/>\n'
                        '    <variable name="i_stim"', 1)
    path = tmp_path / "hh_t_on.cellml"
    path.write_text(text)
    mod = compile_model(path, parameters=["membrane/t_on", "membrane/g"])
    assert mod.PARAMETERS_IN_BREAKPOINTS == ("membrane/t_on",)
    k = Kernel(mod)
    with pytest.raises(SensitivityError, match="moves a time breakpoint"):
        simulate(k, 3.0, sensitivities=["membrane/t_on"])
    assert simulate(k, 3.0, sensitivities=["membrane/g"]).sensitivity("membrane/V", "membrane/g")[-1] != 0

    mod = compile_model(path, inputs=["membrane/i_stim"], parameters=["membrane/t_on", "membrane/g"])
    assert mod.PARAMETERS_IN_INPUT_DEFAULTS == {"membrane/i_stim": ("membrane/t_on",)}
    k = Kernel(mod)
    # the parameter acts on the built-in stimulus at run time (it was frozen at its default value)
    assert mod.inputs_default(1.5, k.parameters())[0] == 20.0
    assert mod.inputs_default(1.5, k.parameters({"membrane/t_on": 1.7}))[0] == 0.0
    assert k.breakpoints(0.0, 3.0, k.parameters({"membrane/t_on": 1.7}), owner=0) == [1.7, 2.0]
    with pytest.raises(SensitivityError, match="built-in equation of the input membrane/i_stim"):
        simulate(k, 3.0, sensitivities=["membrane/t_on"])
    from myoforge.runtime import Constant

    r = simulate(k, 3.0, inputs={"membrane/i_stim": Constant(0.0)}, sensitivities=["membrane/t_on"])
    assert np.all(r.sensitivity("membrane/V", "membrane/t_on") == 0)  # t_on no longer acts on anything


@needs_cvodes
def test_twin_experiment_recovers_conductances():
    """Perturb four conductances of Shorten fast by 20-50 %; fit them back from its own vS and A_2 traces."""
    from myoforge.runtime.fit import fit

    k = Kernel("shorten_fast")
    truth = dict(zip(CONDUCTANCES, k.parameters()[[k.parameter_index(n) for n in CONDUCTANCES]]))
    t = np.linspace(0.5, 40.0, 80)
    ref = simulate(k, t_end=40.0, t_eval=t, rtol=1e-10, atol=1e-12)
    target = {G + "vS": (t, ref[G + "vS"]), "razumova/A_2": (t, ref["razumova/A_2"])}
    start = {n: v * f for (n, v), f in zip(truth.items(), (1.2, 0.6, 1.5, 0.7))}
    res = fit(k, target, CONDUCTANCES, initial=start, rtol=1e-10, atol=1e-12, progress=False)
    assert res.success
    for n, v in truth.items():
        assert abs(res.values[n] / v - 1) < 1e-4, (n, res.values[n], v)
    assert res.iterations >= 2 and res.cost < 1e-12


@needs_cvodes
def test_fit_cli(tmp_path):
    """myoforge fit: reads a saved trace, fits one parameter back, writes a parameter file."""
    k = Kernel("shorten_fast")
    g = G + "g_K_bar"
    g0 = k.parameters()[k.parameter_index(g)]
    res = simulate(k, t_end=12.0, t_eval=np.linspace(0.0, 12.0, 49), rtol=1e-10, atol=1e-12)
    csv_path = res.to_csv(tmp_path / "trace.csv")
    out = tmp_path / "fit.toml"
    proc = subprocess.run([sys.executable, "-m", "myoforge", "fit", "shorten_fast", "--target", str(csv_path),
                           "--fit-variable", G + "vS", "--parameter", g, "--bound", f"{g}=1:100", "--save", str(out)],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "iteration 1" in proc.stderr
    import tomllib

    fitted = tomllib.loads(out.read_text())["values"][g]
    assert abs(fitted / g0 - 1) < 1e-5
    bad = subprocess.run([sys.executable, "-m", "myoforge", "fit", "shorten_fast", "--target", str(csv_path),
                          "--parameter", g, "--bound", f"{g}=5:1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "LO < HI" in bad.stderr and "Traceback" not in bad.stderr


def test_clear_error_without_cvodes(monkeypatch):
    """A build without CVODES (no SUNDIALS, or CVODE alone) refuses sensitivities with the fix in the message."""
    import myoforge.runtime.sensitivity as sens

    monkeypatch.setattr(sens, "sensitivities_available", lambda: False)
    with pytest.raises(SensitivityError, match="apt-get install libsundials-dev"):
        simulate(Kernel("shorten_fast"), 1.0, sensitivities=[G + "g_K_bar"])


def test_fit_refuses_bad_set_up():
    from myoforge.runtime.fit import FitError, fit

    k = Kernel("shorten_fast")
    t = np.linspace(1.0, 5.0, 5)
    target = {G + "vS": (t, np.zeros(5) - 80.0)}
    with pytest.raises(FitError, match="neither a parameter nor a state"):
        fit(k, target, [G + "g_IR_bar"], progress=False)
    with pytest.raises(FitError, match="neither a state nor an output"):
        fit(k, {G + "nope": (t, t)}, [G + "g_K_bar"], progress=False)
    with pytest.raises(FitError, match="lower .* must be below"):
        fit(k, target, [G + "g_K_bar"], bounds={G + "g_K_bar": (5.0, 1.0)}, progress=False)
    with pytest.raises(FitError, match="must be positive"):
        fit(k, target, [G + "g_K_bar"], initial={G + "g_K_bar": -1.0}, progress=False)


@needs_cvodes
def test_simulate_cell_saves_sensitivities(tmp_path, capsys):
    from myoforge.cli import main
    from myoforge.runtime import load_result

    out = tmp_path / "s.npz"
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--sensitivity", G + "g_K_bar",
                 "--save", str(out)]) == 0
    assert f"d({G}vS)/d({G}g_K_bar)" in capsys.readouterr().out
    saved = load_result(out)
    r = simulate(Kernel("shorten_fast"), 5.0, dt_out=5.0 / 20000, sensitivities=[G + "g_K_bar"])
    assert saved.sensitivity_names == (G + "g_K_bar",)
    assert np.array_equal(saved.sensitivity("razumova/A_2", G + "g_K_bar"), r.sensitivity("razumova/A_2", G + "g_K_bar"))


def test_fit_takes_simulate_cells_own_csv_and_refuses_what_cannot_determine_it(tmp_path, capsys):
    """The default fit (every column) failed on simulate-cell --save's own CSV, whose input column (I_HH) is
    neither a state nor an output; a one-row target 'succeeded'; the constant-trace message named only the
    Python API."""
    from myoforge.cli import main
    from myoforge.runtime.fit import FitError, Target, fit

    csv_path = tmp_path / "shorten.csv"
    assert main(["simulate-cell", "shorten_fast", "--duration", "10", "--dt-out", "0.05", "--save",
                 str(csv_path)]) == 0
    capsys.readouterr()
    assert main(["fit", "shorten_fast", "--target", str(csv_path), "--parameter", "wal_environment/g_K_bar",
                 "--set", "wal_environment/g_K_bar=50"]) == 0
    out = capsys.readouterr().out
    assert "not fitted (inputs of the model): wal_environment/I_HH" in out
    from myoforge.runtime import Kernel

    k = Kernel("shorten_fast")
    default = k.parameters()[k.parameter_index("wal_environment/g_K_bar")]
    fitted = float(out.split("wal_environment/g_K_bar = ")[1].split()[0])
    assert fitted == pytest.approx(default, rel=1e-4)  # from 50 back to the value that made the trace
    with pytest.raises(FitError, match="too few to determine 1 parameter"):
        fit(k, Target({"wal_environment/vS": (np.array([5.0]), np.array([-80.0]))}), ["wal_environment/g_K_bar"],
            progress=False)
    with pytest.raises(FitError, match="constant.*--fit-variable"):
        fit(k, Target({"wal_environment/vS": (np.array([1.0, 2.0, 3.0]), np.full(3, -80.0))}),
            ["wal_environment/g_K_bar"], progress=False)
