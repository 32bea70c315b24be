"""``myoforge check`` on the development set: every model gets the outcome we expect, with a message
that names the file and what is wrong.  Expected outcomes are from the devset README (what libcellml
0.7.2 and Myokit 1.39 do) and our own decisions, each with its reason."""
import json
import subprocess
import sys

import pytest

from conftest import SHARED

# devset folder key -> (outcome, fragments the message must contain, why)
EXPECTED = {
    "acid-base-physiology": ("rejected", ["imported file 'Units/Units.cellml' not found"], "imports absent"),
    "activation-of-spak": ("rejected", ["imported file", "not found"], "imports absent"),
    "bg-ca-leak": ("rejected", ["imported file 'units_and_constants/units_BG.cellml' not found"],
                   "imports absent (libcellml analyses it with 0.0* factors)"),
    "degradation-of-gfp": ("rejected", ["imported file", "not found"], "imports absent"),
    "westermark-lansner": ("rejected", ["component 'interface', variable 'min_to_sec'", "fragment"],
                           "an import fragment: its interface variables are connected to nothing"),
    "bertram-sherman": ("missing_values", ["component 'membrane', variable 'V'", "--parameter-file"],
                        "initial values missing and IP3R equations that do not determine their variables"),
    "herz-bonhoeffer": ("missing_values", ["component 'vI', variable 'vI'", "--parameter-file"],
                        "initial values and rate constants missing (a parameter file makes it run)"),
    "razumova-bukatina": ("simulation_failed", ["At t = 0.001", "first non-finite rate: d(equations/"],
                          "x_0 = 1e-16 in the exposure makes exp() overflow once the sarcomere-length ramp "
                          "(1-2 ms, now integrated, no longer stepped over) starts; libcellml's generated Python "
                          "+ Radau cut at the same edges raises OverflowError there too"),
    # valve switching without event location: CVODE stalls near t = 0.5 s with the default Jacobian
    # reuse and the fresh-Jacobian retry gets through on this machine; whether it does depends on the
    # last bits of libm (it did not with CV_ONE_STEP output), so a reported failure is accepted too
    "a-0d-model-of-the-heart": (("simulated", "simulation_failed"), ["CV_CONV_FAILURE", "fresh Jacobian"],
                                "state-dependent switching; see docs/cellml_coverage.md"),
}


def _key(path):
    for key in EXPECTED:
        if key in path:
            return key
    return None


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("check") / "devset.jsonl"
    r = subprocess.run([sys.executable, "-m", "myoforge", "check", str(SHARED), "--report", str(out),
                        "--timeout", "400", "--quiet"], capture_output=True, text=True, timeout=3000)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    return rows, r.stdout


def test_check_covers_every_file(report):
    rows, stdout = report
    assert len(rows) == len(list(SHARED.rglob("*.cellml")))
    assert stdout.startswith(f"{len(rows)} models")


def test_no_crash_no_timeout_no_compile_error(report):
    rows, _ = report
    bad = [(r["file"], r["outcome"], r["message"][:300]) for r in rows
           if r["outcome"] in ("crash", "timeout", "compile_error")]
    assert not bad


def test_outcomes_and_messages(report):
    rows, _ = report
    wrong = []
    for r in rows:
        key = _key(r["file"])
        outcome, fragments, _why = EXPECTED.get(key, ("simulated", [], "libcellml or Myokit accepts it"))
        allowed = outcome if isinstance(outcome, tuple) else (outcome,)
        if r["outcome"] not in allowed:
            wrong.append((r["file"], r["outcome"], outcome, r["message"][:400]))
            continue
        if r["outcome"] != "simulated":
            missing = [f for f in fragments if f not in r["message"]]
            named = r["file"] in r["message"] or r["file"].rsplit("/", 1)[-1].split(".")[0] in r["message"]
            if missing or not named:
                wrong.append((r["file"], "message lacks", missing, r["message"][:400]))
    assert not wrong


def test_check_passes_missing_values_zero_on_to_every_model(tmp_path):
    """`myoforge check --missing-values zero` was accepted and ignored: herz-bonhoeffer (initial values and
    rate constants missing) still came out as missing values."""
    import shutil

    from conftest import devset_model

    src = devset_model("herz-bonhoeffer")
    shutil.copy(src, tmp_path / src.name)
    for flag, outcome in ((["--missing-values", "zero"], "simulated"), ([], "missing_values")):
        report = tmp_path / f"report{len(flag)}.jsonl"
        run = subprocess.run([sys.executable, "-m", "myoforge", "check", str(tmp_path), "--jobs", "1", "--quiet",
                              "--report", str(report), *flag], capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr
        assert json.loads(report.read_text().splitlines()[0])["outcome"] == outcome, flag
