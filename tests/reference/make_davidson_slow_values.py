"""REGENERATES tests/reference/davidson_2014_slow_values.json -- ON PURPOSE ONLY.

    python3 tests/reference/make_davidson_slow_values.py

Every initial value (parameters and states) of J. Davidson's 2014 slow-twitch CellML file
(tests/models/shorten_2007_slow_twitch_davidson_2014.cellml, a copy of the file in ../shared/cellml; provenance in
tests/models/README.md),
read from the file's text outside comments, not by myoforge.  tests/test_slow_model.py compares the
bundled shorten_slow.cellml against it, and also checks that the copy still gives these values.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from test_slow_model import DAVIDSON, _initial_values  # noqa: E402

if __name__ == "__main__":
    values = _initial_values(DAVIDSON)
    out = {"source": "shorten_2007_slow_twitch_davidson_2014.cellml (J. Davidson 2014; see ../shared/cellml/README.md)",
           "values": [[c, v, x] for (c, v), x in sorted(values.items())]}
    (HERE / "davidson_2014_slow_values.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {len(values)} values")
