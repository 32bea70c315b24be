"""Make ``shorten_slow.cellml`` from ``shorten_fast.cellml``: the slow-twitch parameters.

    python3 cellml_models/make_slow.py                (the bundled file)
    python3 cellml_models/make_slow.py --rest-state   (a variant: the slow model's own rest state;
                                                       needs myoforge installed)

1. Every parameter in SLOW below (the slow column of thesis Tables A.1-A.3,
   plus G_K, whose row the extraction lost; sources and ambiguities in
   ``shorten_slow_parameters.md``) replaces the fast file's ``initial_value``.
   The model is renamed Slow_Twitch.  Nothing else in the mathematics changes.
2. The initial state is the fast file's, with Na_t = 132 mM, as in the
   slow-twitch file of the model's CellML author (J. Davidson 2014; see
   shorten_slow_parameters.md, "Initial values", for why this and not the
   slow model's own rest state).  ``--rest-state`` writes the other choice:
   the slow model integrated with the stimulus off and the six ion
   concentrations held until every other rate is below 1e-8 of its state's
   magnitude per ms.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
FAST = HERE / "shorten_fast.cellml"
SLOW_FILE = HERE / "shorten_slow.cellml"

# (component, variable): slow value.  See shorten_slow_parameters.md for each source.
SLOW = {
    ("wal_environment", "C_m"): "0.58",
    ("wal_environment", "gam"): "2.79",
    ("wal_environment", "tau_K"): "559",
    ("wal_environment", "tau_Na"): "559",
    ("wal_environment", "f_T"): "0.00174",
    ("wal_environment", "tau_K2"): repr(350 * 0.2 / 0.00174),
    ("wal_environment", "tau_Na2"): repr(350 * 0.2 / 0.00174),
    ("wal_environment", "I_K_rest"): "0.34",
    ("wal_environment", "I_Na_rest"): "-0.43",
    ("wal_environment", "V_S_inf"): "-68",
    ("wal_environment", "A_S_inf"): "7.1",
    ("wal_environment", "g_Cl_bar"): "3.275",
    ("wal_environment", "G_K"): "1.85",          # no row in the extracted Table A.1; the author's file
    ("wal_environment", "Na_t"): "132",          # an initial value; the author's file
    ("wal_environment", "g_K_bar"): "10.8",
    ("wal_environment", "g_Na_bar"): "134",
    ("wal_environment", "J_NaK_bar"): "0.0001656",
    ("wal_environment", "V_tau"): "70",
    ("razumova", "i2"): "60",
    ("razumova", "nu_SR"): "2.4375",
    ("razumova", "L_e"): "0.00004",
    ("razumova", "k_T_on"): "0.0885",
    ("razumova", "k_P_on"): "0",
    ("razumova", "k_P_off"): "0",
    ("razumova", "k_Mg_on"): "0",
    ("razumova", "k_Mg_off"): "0",
    ("razumova", "f_o"): "0.5",
    ("razumova", "f_p"): "5",
    ("razumova", "h_o"): "0.08",
    ("razumova", "h_p"): "0.06",
    ("razumova", "g_o"): "0.04",
    ("razumova", "b_p"): "0.00000394",
}

HEADER = """<!--
  Shorten et al. 2007 skeletal muscle model, SLOW-TWITCH variant, made by
  myoforge's cellml_models/make_slow.py from shorten_fast.cellml (the Physiome
  Model Repository's Fast_Twitch encoding by J. Davidson and C. Lloyd, CC BY 3.0).
  Changed: the slow-twitch parameter values of thesis Tables A.1-A.3 and G_K,
  and the initial value of Na_t, as in J. Davidson's 2014 slow-twitch file (see
  shorten_slow_parameters.md).  The mathematics is otherwise unchanged.
-->
"""


def component_span(text: str, name: str) -> tuple[int, int]:
    m = re.search(rf'<component\b[^>]*\bname="{re.escape(name)}"[^>]*>', text)
    if m is None:
        raise KeyError(f"no component {name}")
    end = text.index("</component>", m.end())
    return m.end(), end


def set_initial_value(text: str, component: str, variable: str, value: str) -> str:
    a, b = component_span(text, component)
    block = text[a:b]
    pattern = re.compile(rf'<variable\b[^>]*\bname="{re.escape(variable)}"[^>]*/>')
    hits = pattern.findall(block)
    if len(hits) != 1 or "initial_value=" not in hits[0]:
        raise ValueError(f"{component}/{variable}: expected one variable with an initial_value, found {hits}")
    new = re.sub(r'initial_value="[^"]*"', f'initial_value="{value}"', hits[0])
    return text[:a] + block.replace(hits[0], new) + text[b:]


def with_parameters() -> str:
    text = FAST.read_text()
    for (comp, var), value in SLOW.items():
        text = set_initial_value(text, comp, var, value)
    text, n = re.subn(r'(<model\b[^>]*\bname=")Fast_Twitch(")', r"\1Slow_Twitch\2", text, count=1)
    if n != 1:
        raise ValueError("the fast file's <model name=\"Fast_Twitch\"> was not found")
    first = text.index("?>") + 2 if text.startswith("<?xml") else 0
    return text[:first] + "\n" + HEADER + text[first:]


# The six ion concentrations are held at the CellML file's values (see shorten_slow_parameters.md:
# with them free the model has no rest state; it drifts on a ~100 s scale, for the fast model too).
FROZEN = ("wal_environment/K_i", "wal_environment/K_e", "wal_environment/K_t",
          "wal_environment/Na_i", "wal_environment/Na_e", "wal_environment/Na_t")


def rest_state(path: Path):
    """Steady state of every state but the ion concentrations, with the stimulus off.

    BDF (SciPy) on the compiled kernel and its analytic Jacobian with the ion
    rates masked to 0, for 2000 s (the slowest remaining process, SR phosphate
    precipitation with b_p = 3.94e-6/ms, has a ~250 s time scale).
    """
    import numpy as np
    from scipy.integrate import solve_ivp

    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel

    kernel = Kernel(compile_model(path, inputs=["wal_environment/I_HH"]))
    p = kernel.parameters()
    zero = np.zeros(1)
    frozen = [kernel.state_index(n) for n in FROZEN]

    def f(t, y):
        d = kernel.module.rhs(t, y, p, zero)
        d[frozen] = 0.0
        return d

    def jac(t, y):
        J = kernel.module.jacobian(t, y, p, zero)
        J[frozen, :] = 0.0
        return J

    sol = solve_ivp(f, (0.0, 2.0e6), kernel.initial_state(), method="BDF", jac=jac, rtol=1e-10, atol=1e-14)
    if not sol.success:
        raise RuntimeError(f"rest-state integration failed: {sol.message}")
    y = sol.y[:, -1]
    rel = float(np.max(np.abs(f(0.0, y)) / np.maximum(np.abs(y), 1e-6)))
    print(f"  after 2000 s without stimulus (ions held): max |dy/dt| / |y| = {rel:.3g} per ms", flush=True)
    if rel > 1e-8:
        raise RuntimeError("the slow model did not reach rest")
    return kernel, y, rel


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rest-state", action="store_true",
                    help="store the slow model's own rest state (ions held) as its initial values")
    ap.add_argument("--out", type=Path, default=SLOW_FILE)
    args = ap.parse_args(argv)
    text = with_parameters()
    args.out.write_text(text)
    if not args.rest_state:
        print(f"wrote {args.out}")
        return 0
    kernel, y, rel = rest_state(args.out)
    for name, value in zip(kernel.state_names, y):
        comp, var = name.rsplit("/", 1)
        text = set_initial_value(text, comp, var, repr(float(value)))
    args.out.write_text(text)
    print(f"wrote {args.out}; rest state residual max |dy/dt|/|y| = {rel:.3g} per ms")


if __name__ == "__main__":
    sys.exit(main())
