"""Compute the 40 Hz maxima of A_1 and A_2 of the bundled fibre types -> activation_maxima.json.

    python3 cellml_models/make_activation_maxima.py

Thesis 3.1.1: the crossbridge states are normalised by their maxima at 40 Hz so that the fast and
the slow type give the same maximum force.  A single cell of each bundled Shorten model is stimulated
by the models' own pulse (150 uA/cm^2, 0.5 ms) every 25 ms for 1000 ms (rtol 1e-8); the maximum of
each state over that run is stored.  tests/test_whole_muscle.py recomputes them and compares.
"""
import json
from pathlib import Path

from myoforge.runtime.muscle.simulation import compute_activation_maxima

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    out = {"how": "single cell, 150 uA/cm^2 for 0.5 ms every 25 ms (40 Hz), 1000 ms, rtol 1e-8, atol 1e-10; "
                  "maximum over the run (myoforge.runtime.muscle.simulation.compute_activation_maxima)",
           "models": {name: compute_activation_maxima(name) for name in ("shorten_fast", "shorten_slow")}}
    (HERE / "activation_maxima.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
