"""No CellML input kills the process: out-of-range numbers are refused before libcellml sees them, and a
crash inside libcellml (abort, segfault) happens in a child process and becomes an error naming the file
and the stage (hardening issue, item 1)."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import libcellml
from myoforge.codegen import CellMLError, compile_model
from myoforge.codegen import frontend
from myoforge.codegen.pipeline import lift_file

SMALL = Path(__file__).parent / "models" / "hh_small.cellml"
BASE = SMALL.read_text()

OUT_OF_RANGE = {
    "huge cn": (BASE.replace('<cn cellml:units="per_ms">0.125</cn>', '<cn cellml:units="per_ms">1e400</cn>'),
                "the number 1e400 is too large", 36, ""),
    "tiny cn": (BASE.replace('<cn cellml:units="dimensionless">4</cn>', '<cn cellml:units="dimensionless">1e-400</cn>'),
                "the number 1e-400 is too small", 29, ""),
    "huge initial value": (BASE.replace('initial_value="0.36"', 'initial_value="1e400"'),
                           "initial_value 1e400 is too large", 14, "g"),
    "e-notation exponent": (BASE.replace('<cn cellml:units="mV">80</cn>',
                                         '<cn cellml:units="mV" type="e-notation">8<sep/>-400</cn>'),
                            "the number 8e-400 is too small", 36, ""),
    "unit exponent": (BASE.replace('<unit units="ms" exponent="-1"/></units>', '<unit units="ms" exponent="1e999"/></units>', 1),
                      "exponent 1e999 is too large", 6, ""),
}


@pytest.mark.parametrize("case", sorted(OUT_OF_RANGE))
def test_out_of_range_numbers_are_refused_with_line_component_and_variable(tmp_path, case):
    text, fragment, line, variable = OUT_OF_RANGE[case]
    assert text != BASE
    f = tmp_path / "bad.cellml"
    f.write_text(text)
    with pytest.raises(CellMLError) as info:
        lift_file(f)
    hit = [i for i in info.value.issues if fragment in i.message]
    assert hit, [str(i) for i in info.value.issues]
    assert hit[0].line == line and hit[0].variable == variable
    if line > 10:
        assert hit[0].component == "membrane"


def test_numbers_in_comments_and_an_entity_in_a_comment_are_not_refused(tmp_path):
    f = tmp_path / "ok.cellml"
    f.write_text(BASE.replace('<component name="membrane">',
                              '<!-- <cn>1e400</cn> <!ENTITY x "y"> --><component name="membrane">'))
    assert lift_file(f).n_states == 2


def test_the_cli_refuses_an_out_of_range_number_with_exit_2_and_no_cache_litter(tmp_path):
    f = tmp_path / "tiny.cellml"
    f.write_text(OUT_OF_RANGE["tiny cn"][0])
    cache = tmp_path / "cache"
    env = {**os.environ, "MYOFORGE_CACHE_DIR": str(cache)}
    proc = subprocess.run([sys.executable, "-m", "myoforge", "compile", str(f)], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "too small" in proc.stderr
    assert not [p.name for p in cache.glob("*.tmp-*")]


def test_a_real_libcellml_abort_is_contained(tmp_path, monkeypatch):
    """With the number check switched off, libcellml's analyser really aborts (std::out_of_range from
    stod) on 1e-400: the child dies, this process gets an error naming the stage and the signal."""
    monkeypatch.setattr(frontend, "number_range_issues", lambda text, file: [])
    f = tmp_path / "tiny.cellml"
    f.write_text(OUT_OF_RANGE["tiny cn"][0])
    with pytest.raises(CellMLError) as info:
        frontend.analyse_model(f)
    msg = str(info.value)
    assert "SIGABRT" in msg and "analyse stage" in msg and str(f) in msg
    assert "out_of_range" in msg or "stod" in msg  # libcellml's last words


def test_a_segfault_in_the_analyser_is_contained(tmp_path, monkeypatch):
    monkeypatch.setattr(libcellml.Analyser, "analyseModel", lambda self, model: os.kill(os.getpid(), signal.SIGSEGV))
    with pytest.raises(CellMLError, match=r"SIGSEGV\) in its analyse stage"):
        frontend.analyse_model(SMALL)


def test_a_python_error_in_the_child_is_reported_by_the_parent(tmp_path):
    f = tmp_path / "missing_iv.cellml"
    f.write_text(BASE.replace(' initial_value="0.3"', ""))
    with pytest.raises(CellMLError, match="analysis failed"):
        frontend.analyse_model(f)


def test_a_flood_of_issues_is_cut_to_a_readable_message():
    from myoforge.codegen.errors import Issue

    issues = [Issue("error", f"Variable 'v{i}' has no units", "big.cellml", "c", f"v{i}", i) for i in range(10000)]
    msg = str(CellMLError("big.cellml: the model is not valid CellML", issues))
    assert len(msg.splitlines()) == 1 + CellMLError.SHOWN + 1
    assert "... and 9975 more issues (all in .issues)" in msg and len(msg) < 10000


def test_a_build_runs_libcellml_only_in_its_child(monkeypatch, tmp_path):
    """compile_model generates in a forked child and takes its printed sources: the caller itself never
    runs libcellml's stages (before, the crash guard's child ran them and then the caller again)."""
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path / "cache"))
    model = tmp_path / "hh_child.cellml"
    model.write_text(BASE)
    parent, calls = os.getpid(), []
    real = frontend._analyse_model

    def spy(*args, **kw):
        if os.getpid() == parent:
            calls.append(args[0])
        return real(*args, **kw)

    monkeypatch.setattr(frontend, "_analyse_model", spy)
    m = compile_model(model)
    assert m.N_STATES == 2 and calls == []
    # a file the child cannot generate: the caller reruns it, guarded, and raises the ordinary error
    bad = tmp_path / "hh_bad.cellml"
    bad.write_text(BASE.replace('initial_value="0.36"', 'initial_value="abc"'))
    with pytest.raises(CellMLError, match="hh_bad.cellml"):
        compile_model(bad)
    assert calls, "the caller's own (guarded) run reports the error"


def test_the_guard_child_dies_with_its_caller(tmp_path):
    """A caller killed while libcellml ran in the guard's child (a timeout, kill -9) left the child
    running for minutes; it now gets SIGKILL with its caller (PR_SET_PDEATHSIG)."""
    import time

    f = tmp_path / "slow_to_validate.cellml"  # 30,000 units: libcellml's validator takes about a minute
    f.write_text('<?xml version="1.0"?>\n<model xmlns="http://www.cellml.org/cellml/2.0#" name="m">\n'
                 + "".join(f'<units name="u{i}"/>\n' for i in range(30000)) + "</model>\n")
    env = dict(os.environ, MYOFORGE_MAX_UNITS="1000000")
    proc = subprocess.Popen([sys.executable, "-c", f"from myoforge.codegen.pipeline import describe; "
                             f"describe({str(f)!r})"], env=env)

    def children():
        out = []
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == proc.pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
        return out

    try:
        deadline = time.time() + 60
        while not children() and time.time() < deadline:
            time.sleep(0.1)
        kids = children()
        assert kids, "no guard child appeared"
        time.sleep(3)  # into libcellml's validation (between its stages a dead caller's pipe ends the child)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 10
        while any(Path(f"/proc/{k}").exists() for k in kids) and time.time() < deadline:
            time.sleep(0.1)
        assert not any(Path(f"/proc/{k}").exists() for k in kids), "the guard's child outlived its caller"
    finally:
        proc.kill()
