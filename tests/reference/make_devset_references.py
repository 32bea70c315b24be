"""Regenerate the devset reference traces in tests/reference/devset/ -- ON PURPOSE ONLY.

    python3 tests/reference/make_devset_references.py [KEY ...]

!!! This overwrites the stored references that CI compares myoforge against.  Run it only when a
!!! reference itself must change (a new model, a new duration), never to make a failing test pass.

How each reference is made (independent of myoforge's generator): `myoforge reference`'s code
(myoforge.verify.make_reference): libcellml 0.7's own Generator prints the model as Python, which
SciPy's Radau integrates with rtol 1e-10, atol 1e-12 over the duration below, sampled at 401 equally
spaced times.  None of these models has a time-dependent stimulus.  Each .npz stores t, states,
state_names, the settings and a 'how' string with the versions.  (The stored files were made with
this script's earlier, equivalent code; test_verify checks that make_reference reproduces one.)
"""
from __future__ import annotations

import glob
import sys
from pathlib import Path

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
    from myoforge.verify import make_reference

    path = model_path(key)
    ref = make_reference(path, MODELS[key], points=N_OUT, method="Radau", rtol=RTOL, atol=ATOL)
    OUT.mkdir(exist_ok=True)
    ref.save(OUT / f"{key}.npz")
    print(f"{key}: {ref.how}", flush=True)


if __name__ == "__main__":
    print("!!! regenerating devset reference traces: the CI check compares against these !!!", file=sys.stderr)
    for key in sys.argv[1:] or MODELS:
        make(key)
