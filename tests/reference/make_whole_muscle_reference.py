"""REGENERATES THE STORED WHOLE-MUSCLE TRACE tests/reference/whole_muscle_small.csv -- ON PURPOSE ONLY.

    python3 tests/reference/make_whole_muscle_reference.py

!!! This is a *regression* trace, made by myoforge itself: it is not evidence that the coupled run is
!!! right (tests/test_whole_muscle.py checks that against closed forms and invariances), only that a
!!! change of the generator, the fibre, the mapping or the mechanics that moves the force is noticed.
!!! Regenerate it only when such a change is intended, and say why in the commit.

The case: the TA-like mesh with 4000 um fibres, 3 motor units (seed 3), 30 ms of a ramp E(t) from 0.6 to
1.0, T_phys 10 ms, 4 mm MURFs at dx 0.125 mm (tests/test_whole_muscle.py: TINY).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from myoforge.runtime.muscle.run import simulate_muscle  # noqa: E402
from test_whole_muscle import TINY  # noqa: E402

if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "small.toml"
        cfg.write_text(TINY.format(duration=30.0, t_phys=10.0))
        simulate_muscle(cfg, Path(d) / "run")
        shutil.copy(Path(d) / "run" / "force.csv", HERE / "whole_muscle_small.csv")
    print(f"wrote {HERE / 'whole_muscle_small.csv'}")
