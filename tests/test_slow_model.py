"""The bundled slow-twitch variant (cellml_models/make_slow.py, shorten_slow_parameters.md)."""
import numpy as np
import pytest

from myoforge.runtime import Kernel, PulseTrain, simulate

IONS = {"wal_environment/K_i", "wal_environment/K_e", "wal_environment/K_t",
        "wal_environment/Na_i", "wal_environment/Na_e", "wal_environment/Na_t"}


@pytest.fixture(scope="module")
def slow():
    return Kernel("shorten_slow")


@pytest.fixture(scope="module")
def fast():
    return Kernel("shorten_fast")


def test_bundled_and_slow_capacitance(slow):
    assert slow.name == "Slow_Twitch"
    # thesis Sec. 3.1.1: Cm is 0.58 uF/cm2 in slow-twitch muscle
    assert slow.parameters()[slow.parameter_index("wal_environment/C_m")] == 0.58


def test_initial_state_is_at_rest(slow):
    """Every state but the (held) ion concentrations is stationary at the stored initial state."""
    y = slow.initial_state()
    f = slow.module.rhs(0.0, y, slow.parameters(), np.zeros(1))
    rel = np.abs(f) / np.maximum(np.abs(y), 1e-6)
    moving = {n: r for n, r in zip(slow.state_names, rel) if n not in IONS and r > 1e-8}
    assert not moving, moving


def test_slow_fires_nine_aps(slow):
    r = simulate(slow, 500.0, dt_out=0.01)
    v = r["wal_environment/vS"]
    assert np.count_nonzero((v[1:] > 0) & (v[:-1] <= 0)) == 9


def test_crossbridge_ranges_at_40hz_match_thesis_figure(slow, fast):
    """Thesis Fig. 3.3: at 40 Hz A_1/A_2 stay within 0-2 uM for fast and 0-9 uM for slow,
    with slow well above fast."""
    train = {"wal_environment/I_HH": PulseTrain(150.0, 0.5, 25.0, 0.0, count=40)}
    peaks = {}
    for name, k in (("fast", fast), ("slow", slow)):
        r = simulate(k, 1000.0, dt_out=0.05, inputs=train)
        peaks[name] = max(r["razumova/A_1"].max(), r["razumova/A_2"].max())
    assert 1.0 < peaks["fast"] <= 2.0
    assert 4.0 < peaks["slow"] <= 9.0
