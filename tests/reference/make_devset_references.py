"""Regenerate the devset reference traces in tests/reference/devset/ -- ON PURPOSE ONLY.

    python3 tests/reference/make_devset_references.py [KEY ...]

!!! This overwrites the stored references that CI compares myoforge against.  Run it only when a
!!! reference itself must change (a new model, a new duration), never to make a failing test pass.

How each reference is made (independent of myoforge's generator): libcellml 0.7's own Generator
prints the model as Python (tests/libcellml_reference.py), which SciPy's Radau integrates with
rtol 1e-10, atol 1e-12 over the duration below, dense output sampled at 401 equally spaced
times.  None of these models has a time-dependent stimulus, so no step can straddle an edge.
Each .npz stores t, states, state_names and a 'how' string with the versions and settings.
"""
from __future__ import annotations

import glob
import hashlib
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
DEVSET = HERE.parent / "models" / "devset"  # a copy of ../shared/cellml/devset (tests/models/README.md)
OUT = HERE / "devset"

# key (unique part of the devset folder name) -> duration in the model's own time units
MODELS = {
    "elowitz-leibler": 100.0,          # minute; repressilator
    "alexander-and-wahl": 100.0,       # day
    "warren-tawhai-crampin": 100.0,    # second
    "sneyd-tsaneva": 20.0,             # second
    "ciliberto-novak-tyson": 100.0,    # minute
    "cui-kaandorp": 100.0,             # minute
    "aguda-b-1999": 100.0,             # minute
    "bhalla-iyengar": 100.0,           # second; 77 states, signalling network
    "difrancesco-noble-1985-difrancesconoble": 2.0,  # second; Purkinje fibre, self-oscillating
    "stewart-aslanidi": 1000.0,        # millisecond; sinoatrial node, self-oscillating
}
RTOL, ATOL, N_OUT = 1e-10, 1e-12, 401


def model_path(key: str) -> Path:
    hits = sorted(glob.glob(str(DEVSET / f"*{key}*" / "data" / "*.cellml")))
    if not hits:
        raise SystemExit(f"no devset model matches {key!r} under {DEVSET}")
    return Path(hits[0])


def make(key: str) -> None:
    import libcellml
    import scipy
    from scipy.integrate import solve_ivp

    from libcellml_reference import LibcellmlModel

    path = model_path(key)
    m = LibcellmlModel(path)
    duration = MODELS[key]
    t = np.linspace(0.0, duration, N_OUT)
    t0 = time.process_time()
    sol = solve_ivp(m.rates, (0.0, duration), m.y0, method="Radau", rtol=RTOL, atol=ATOL, t_eval=t)
    cpu = time.process_time() - t0
    if sol.status != 0:
        raise SystemExit(f"{key}: Radau failed: {sol.message}")
    how = (f"libcellml {libcellml.versionString()} generated Python, scipy {scipy.__version__} Radau "
           f"rtol {RTOL} atol {ATOL}, t in [0, {duration}] at {N_OUT} points; file {path.name} sha256 "
           f"{hashlib.sha256(path.read_bytes()).hexdigest()}; {cpu:.1f} s CPU")
    OUT.mkdir(exist_ok=True)
    np.savez_compressed(OUT / f"{key}.npz", t=t, states=sol.y.T, state_names=np.array(m.state_names),
                        how=np.array(how))
    print(f"{key}: {how}", flush=True)


if __name__ == "__main__":
    print("!!! regenerating devset reference traces: the CI check compares against these !!!", file=sys.stderr)
    for key in sys.argv[1:] or MODELS:
        make(key)
