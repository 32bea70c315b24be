"""The bundled slow-twitch variant (cellml_models/make_slow.py, shorten_slow_parameters.md)."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from myoforge.runtime import Kernel, PulseTrain, simulate

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "cellml_models" / "shorten_slow.cellml"
DAVIDSON = ROOT / "tests" / "models" / "shorten_2007_slow_twitch_davidson_2014.cellml"
AUTHORS_VALUES = ROOT / "tests" / "reference" / "davidson_2014_slow_values.json"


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


def _initial_values(path: Path) -> dict:
    """(component, variable) -> float, for every variable with an initial_value outside comments."""
    text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
    out = {}
    for comp in re.finditer(r'<component\b[^>]*\bname="([^"]+)"[^>]*>(.*?)</component>', text, flags=re.S):
        for var in re.finditer(r"<variable\b([^>]*)/?>", comp.group(2)):
            attrs = dict(re.findall(r'(\w+)="([^"]*)"', var.group(1)))
            if "initial_value" in attrs:
                out[(comp.group(1), attrs["name"])] = float(attrs["initial_value"])
    return out


# Variables of the author's 2014 file's later strain-dependent crossbridge edits, which the thesis'
# (and the fast file's) Razumova component does not have, and T_tot, which it renames T_tot_0.
AUTHOR_ONLY = {"x_0", "x_1", "x_2", "eta", "zeta", "dummy", "L_S", "L_S_0", "T_tot_0"}
OURS_ONLY = {"L_x", "T_tot"}


def _authors_values() -> dict:
    """The author's file's values: from tests/reference (made by make_davidson_slow_values.py from the file)."""
    data = json.loads(AUTHORS_VALUES.read_text())
    return {(c, v): x for c, v, x in data["values"]}


def test_values_are_the_cellml_authors_slow_twitch_file():
    """Every parameter and initial value equals J. Davidson's 2014 slow-twitch file (the independent
    reference, not used by make_slow.py), apart from that file's later crossbridge-strain edits."""
    ours = _initial_values(BUNDLED)
    theirs = _authors_values()
    assert {k for k in set(theirs) - set(ours) if k[1] not in AUTHOR_ONLY} == {("wal_environment", "I_HH")}
    assert {k for k in set(ours) - set(theirs) if k[1] not in OURS_ONLY} == set()
    # rtol 1e-7: the author's file writes tau_K2 = tau_Na2 = 350 * 0.2 / 0.00174 to 8 digits (40229.885)
    differ = {k: (ours[k], theirs[k]) for k in set(ours) & set(theirs)
              if not np.isclose(ours[k], theirs[k], rtol=1e-7, atol=0.0)}
    assert not differ, differ
    assert ours[("razumova", "T_tot")] == theirs[("razumova", "T_tot_0")]


def test_the_stored_values_are_the_authors_file():
    assert _initial_values(DAVIDSON) == _authors_values()


def test_make_slow_reproduces_the_bundled_file(tmp_path):
    out = tmp_path / "slow.cellml"
    subprocess.run([sys.executable, str(BUNDLED.parent / "make_slow.py"), "--out", str(out)], check=True,
                   capture_output=True)
    assert out.read_text() == BUNDLED.read_text()


def test_slow_fires_nine_aps(slow):
    r = simulate(slow, 500.0, dt_out=0.01)
    v = r["wal_environment/vS"]
    assert np.count_nonzero((v[1:] > 0) & (v[:-1] <= 0)) == 9


def test_crossbridge_ranges_and_fatigue_at_40hz_match_thesis_figures(slow, fast):
    """Thesis Figs. 3.1-3.3: at 40 Hz A_1/A_2 stay within 0-2 uM for fast and 0-9 uM for slow, with
    slow well above fast; and the fast fibre fatigues (its A_2 falls well below its peak within 1 s of
    tetanic stimulation), the slow one does not."""
    train = {"wal_environment/I_HH": PulseTrain(150.0, 0.5, 25.0, 0.0, count=40)}
    peaks, kept = {}, {}
    for name, k in (("fast", fast), ("slow", slow)):
        r = simulate(k, 1000.0, dt_out=0.05, inputs=train)
        peaks[name] = max(r["razumova/A_1"].max(), r["razumova/A_2"].max())
        a2 = r["razumova/A_2"]
        kept[name] = a2[-1] / a2.max()
    assert 1.0 < peaks["fast"] <= 2.0
    assert 6.0 < peaks["slow"] <= 9.0
    assert kept["fast"] < 0.5, kept   # 0.34 here
    assert kept["slow"] > 0.9, kept   # 0.99 here
