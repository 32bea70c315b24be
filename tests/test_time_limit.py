"""The suite's time limit (pyproject.toml: pytest-timeout, ``timeout``, thread method).  A test that hangs
must end the run with its stack instead of running silently into CI's limit."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_hanging_test_ends_the_run_with_its_stack(tmp_path, pytestconfig):
    # this suite runs under the limit, by the thread method (a hang in C with the GIL released)
    assert 0 < float(pytestconfig.getini("timeout")) <= 1800 and pytestconfig.getini("timeout_method") == "thread"
    (tmp_path / "test_hang.py").write_text("import time\n\n\ndef test_hang():\n    time.sleep(120)\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c", str(ROOT / "pyproject.toml"),
                        "--rootdir", str(tmp_path), "--timeout", "2", str(tmp_path / "test_hang.py")],
                       capture_output=True, text=True, timeout=100)
    out = r.stdout + r.stderr
    assert r.returncode != 0 and time.monotonic() - t0 < 60
    assert "Timeout" in out and "test_hang" in out and "time.sleep(120)" in out, out[-2000:]
