"""Shared fixtures: a fresh kernel cache per test session, model paths, compiled kernels."""
from __future__ import annotations

import glob
import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

SHORTEN = ROOT / "cellml_models" / "shorten_fast.cellml"
# the Physiome Model Repository development set, carried by the tests (tests/models/devset/README.md)
SHARED = HERE / "models" / "devset"


def devset_model(key: str) -> Path:
    hits = sorted(glob.glob(str(SHARED / f"*{key}*" / "data" / "*.cellml")))
    if len(hits) != 1:
        raise LookupError(f"devset key '{key}' matches {len(hits)} files under {SHARED}")
    return Path(hits[0])


@pytest.fixture(scope="session", autouse=True)
def fresh_cache(tmp_path_factory):
    """Compile into an empty cache so every test run regenerates kernels."""
    d = tmp_path_factory.mktemp("myoforge-cache")
    old = os.environ.get("MYOFORGE_CACHE_DIR")
    os.environ["MYOFORGE_CACHE_DIR"] = str(d)
    yield d
    if old is None:
        os.environ.pop("MYOFORGE_CACHE_DIR", None)
    else:
        os.environ["MYOFORGE_CACHE_DIR"] = old


# the bundled fast model's roles (cellml_models/models.toml), for compiling the CellML file by hand
SHORTEN_ROLES = {"voltage": "wal_environment/vS", "stimulus": "wal_environment/I_HH",
                 "capacitance": "wal_environment/C_m", "crossbridge_a1": "razumova/A_1",
                 "crossbridge_a2": "razumova/A_2"}

_compiled: dict = {}


def compiled(path, **roles):
    """compile_model with a per-session memo (the cache makes repeats cheap anyway)."""
    from myoforge.codegen import compile_model

    key = (str(path), repr(sorted((k, sorted(v.items()) if isinstance(v, dict) else list(v))
                                  for k, v in roles.items())))
    if key not in _compiled:
        _compiled[key] = compile_model(path, **roles)
    return _compiled[key]


@pytest.fixture(scope="session")
def shorten_module(fresh_cache):
    """Shorten fast, regenerated from the CellML file (I_HH as input, C_m as parameter)."""
    return compiled(SHORTEN, inputs=["wal_environment/I_HH"], parameters=["wal_environment/C_m"],
                    outputs=["wal_environment/I_ionic_s"])


_EXTRA_STATES = """
<component name="extra_states">
  <variable name="time" units="millisecond" public_interface="in"/>
  <variable name="z_1" units="dimensionless" initial_value="1"/>
  <variable name="z_2" units="dimensionless" initial_value="0"/>
  <variable name="k_z" units="per_millisecond" initial_value="0.01"/>
  <math xmlns="http://www.w3.org/1998/Math/MathML">
    <apply><eq/><apply><diff/><bvar><ci>time</ci></bvar><ci>z_1</ci></apply>
      <apply><times/><apply><minus/><ci>k_z</ci></apply><ci>z_2</ci></apply></apply>
    <apply><eq/><apply><diff/><bvar><ci>time</ci></bvar><ci>z_2</ci></apply>
      <apply><times/><ci>k_z</ci><ci>z_1</ci></apply></apply>
  </math>
</component>
<connection>
  <map_components component_1="cell" component_2="extra_states"/>
  <map_variables variable_1="time" variable_2="time"/>
</connection>
"""


def shorten_with_two_more_states(folder) -> Path:
    """The bundled fast Shorten file with a component of two more states (a harmonic oscillator of period
    628 ms that nothing else reads): a model of the user's own with 58 states instead of 56."""
    text = SHORTEN.read_text()
    cut = text.rindex("<rdf:RDF")
    path = Path(folder) / "shorten_58_states.cellml"
    path.write_text(text[:cut] + _EXTRA_STATES + text[cut:])
    return path
