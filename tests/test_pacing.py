"""Pre-pacing (simulate(..., pre=N), limit_cycle): the protocol's period repeated before the recorded run."""

import math
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import compiled
from myoforge.runtime import Kernel, simulate
from myoforge.runtime.protocols import Constant, OpenPulseTrain, PulseTimes

# x' = I - k x with I an input: under pulses of A for w every P, the periodic solution starts each period at
#   x* = (A/k)(1 - e^{-k w}) e^{-k (P - w)} / (1 - e^{-k P})
LEAK = """<?xml version="1.0" encoding="UTF-8"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="leak">
  <units name="ms"><unit units="second" prefix="milli"/></units>
  <units name="per_ms"><unit units="ms" exponent="-1"/></units>
  <component name="c">
    <variable name="t" units="ms"/>
    <variable name="x" units="dimensionless" initial_value="0"/>
    <variable name="k" units="per_ms" initial_value="0.5"/>
    <variable name="I" units="per_ms" initial_value="0"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>
        <apply><minus/><ci>I</ci><apply><times/><ci>k</ci><ci>x</ci></apply></apply></apply>
    </math>
  </component>
</model>
"""
A, W, P, K = 3.0, 0.5, 2.0, 0.5


@pytest.fixture(scope="module")
def leak(tmp_path_factory):
    path = tmp_path_factory.mktemp("pacing") / "leak.cellml"
    path.write_text(LEAK)
    return Kernel(compiled(path, inputs=["c/I"]))


def x_star():
    return (A / K) * (1 - math.exp(-K * W)) * math.exp(-K * (P - W)) / (1 - math.exp(-K * P))


def test_limit_cycle_reaches_the_periodic_solution_in_the_periods_the_contraction_needs(leak):
    train = {"c/I": OpenPulseTrain(A, W, P, 0.0)}
    r = simulate(leak, P, t_eval=[0.0, P], inputs=train, limit_cycle=1e-9, rtol=1e-11, atol=1e-13)
    s = r.stats["pre_pacing"]
    assert s["converged"] and s["period"] == P and s["last_change"] <= 1.0
    assert r.states[0, 0] == pytest.approx(x_star(), rel=1e-8) and r.states[-1, 0] == pytest.approx(x_star(), rel=1e-8)
    # each period shrinks the distance to x* by e^{-kP}: from x(0) = 0 the change over period n is
    # x* (1 - e^{-kP}) e^{-(n-1) kP}, first below 1e-9 x* + 1e-13 at n = 22
    need = next(n for n in range(1, 100) if x_star() * (1 - math.exp(-K * P)) * math.exp(-(n - 1) * K * P)
                <= 1e-9 * x_star() + 1e-13)
    assert abs(s["periods"] - need) <= 1


def test_pre_n_periods_is_the_same_as_starting_n_periods_later(leak):
    """pre = 5 from x(0) = 0 gives the state a plain run has at t = 5 P, and the recorded run starts there."""
    train = {"c/I": OpenPulseTrain(A, W, P, 0.0)}
    plain = simulate(leak, 6 * P, t_eval=np.linspace(0, 6 * P, 61), inputs=train, rtol=1e-11, atol=1e-13)
    paced = simulate(leak, P, t_eval=np.linspace(0, P, 11), inputs=train, pre=5, rtol=1e-11, atol=1e-13)
    assert paced.stats["pre_pacing"]["periods"] == 5 and paced.stats["pre_pacing"]["converged"] is None
    assert np.allclose(paced.states[:, 0], plain.states[50:, 0], rtol=1e-9, atol=1e-12)


def test_shorten_at_40_hz_pre_paced_is_a_long_plain_runs_last_period():
    k = Kernel("shorten_fast")
    train = {k.input_names[0]: OpenPulseTrain(150.0, 0.5, 25.0, 0.0)}
    n = 40
    plain = simulate(k, (n + 1) * 25.0, t_eval=np.linspace(0, (n + 1) * 25.0, 40 * (n + 1) + 1), inputs=train)
    paced = simulate(k, 25.0, t_eval=np.linspace(0, 25.0, 41), inputs=train, pre=n)
    last = plain.states[40 * n:]
    span = np.ptp(last, axis=0) + 1e-12
    assert np.max(np.abs(paced.states - last) / span) < 1e-4
    assert not np.allclose(paced.states[0], plain.states[0], rtol=1e-3)  # 1 s of 40 Hz moved the state


def test_what_cannot_be_pre_paced_is_refused(leak):
    with pytest.raises(ValueError, match="nothing in this run is periodic"):
        simulate(leak, P, inputs={"c/I": Constant(1.0)}, pre=3)
    with pytest.raises(ValueError, match=r"c/I \(PulseTimes\) is not: give the period"):
        simulate(leak, P, inputs={"c/I": PulseTimes([0.0, 2.0], A, W)}, pre=3)
    r = simulate(leak, P, inputs={"c/I": PulseTimes([0.0], A, W)}, pre=3, pre_period=P)  # the first period, 3 times
    assert r.stats["pre_pacing"]["periods"] == 3 and r.stats["pre_pacing"]["period"] == P
    with pytest.raises(ValueError, match="pre must be a whole number"):
        simulate(leak, P, inputs={"c/I": OpenPulseTrain(A, W, P, 0.0)}, pre=1.5)
    with pytest.raises(ValueError, match="sensitivities with pre-pacing"):
        simulate(leak, P, inputs={"c/I": OpenPulseTrain(A, W, P, 0.0)}, pre=2, sensitivities=["c/x"])


def test_a_cycle_not_reached_warns_and_says_so(leak):
    with pytest.warns(UserWarning, match="no limit cycle within 3 periods"):
        r = simulate(leak, P, inputs={"c/I": OpenPulseTrain(A, W, P, 0.0)}, limit_cycle=1e-12, pre=3)
    assert r.stats["pre_pacing"]["converged"] is False and r.stats["pre_pacing"]["periods"] == 3


def test_cli_pre_pace_and_limit_cycle(tmp_path):
    model = tmp_path / "leak.cellml"
    model.write_text(LEAK)
    cmd = [sys.executable, "-m", "myoforge", "simulate-cell", str(model), "--input", "c/I", "--duration", "2",
           "--protocol", f"pulses:{A},{W},{P}", "--rtol", "1e-11", "--atol", "1e-13", "-q"]
    out = subprocess.run(cmd + ["--pre-pace", "4"], capture_output=True, text=True, check=True).stdout
    assert "pre-paced 4 period(s) of 2 ms" in out
    out = subprocess.run(cmd + ["--limit-cycle", "1e-9"], capture_output=True, text=True, check=True).stdout
    m = re.search(r"pre-paced (\d+) period\(s\) of 2 ms; limit cycle reached \(tolerance 1e-09", out)
    assert m and 21 <= int(m.group(1)) <= 23, out
    bad = subprocess.run(cmd[:-7] + ["--protocol", "constant:1", "--pre-pace", "3"], capture_output=True, text=True)
    assert bad.returncode == 2 and "nothing in this run is periodic" in bad.stderr
