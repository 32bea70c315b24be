"""Hostile and broken input: malformed MathML is located, names cannot inject code, and a fuzzed
front end only ever raises the project's own errors."""
import re
import signal
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from myoforge.codegen import CellMLError, CodegenError, generate
from myoforge.codegen.pipeline import lift_file
from conftest import compiled

SMALL = Path(__file__).parent / "models" / "hh_small.cellml"
BASE = SMALL.read_text()

MALFORMED = {
    "unknown element": (BASE.replace("<apply><eq/><ci>i_K</ci><apply><times/>", "<apply><eq/><ci>i_K</ci><apply><frobnicate/>"),
                        "'frobnicate' element that is not a supported MathML element", 29),
    "empty cn": (BASE.replace('<cn cellml:units="mV">55</cn>', '<cn cellml:units="mV"></cn>', 1), "'cn' element", 32),
    "wrong arity": (BASE.replace('<apply><eq/><ci>i_K</ci>', '<apply><eq/><ci>i_K</ci><ci>V</ci>', 1),
                    "'eq' element without exactly two", 29),
    # libcellml 0.7's validator passes this and its analyser then segfaults (found by the fuzz test)
    "stray top-level ci": (BASE.replace('<apply><eq/><ci>alpha_n</ci>', '<ci>V</ci> <apply><eq/><ci>alpha_n</ci>', 1),
                           "must be an equation (<apply><eq/>...), found <ci>", 30),
    "top-level apply without eq": (BASE.replace('<apply><eq/><ci>alpha_n</ci>',
                                                '<apply><plus/><ci>V</ci><ci>V</ci></apply><apply><eq/><ci>alpha_n</ci>', 1),
                                   "found <apply> starting with <plus>", 30),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_mathml_names_element_line_and_component(tmp_path, case):
    text, fragment, line = MALFORMED[case]
    assert text != BASE
    f = tmp_path / "bad.cellml"
    f.write_text(text)
    with pytest.raises(CellMLError) as info:
        lift_file(f)
    hit = [str(i) for i in info.value.issues if fragment in i.message]
    assert hit and f"{f}:{line}: component 'membrane'" in hit[0], [str(i) for i in info.value.issues]


def _model_with_names(var_names):
    """x' = -k x with the state and constant under the given names (one component)."""
    x, k = var_names
    return f'''<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="names">
  <component name="main">
    <variable name="t" units="dimensionless"/>
    <variable name="{x}" units="dimensionless" initial_value="3"/>
    <variable name="{k}" units="dimensionless" initial_value="0.25"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>{x}</ci></apply>
        <apply><times/><apply><minus/><ci>{k}</ci></apply><ci>{x}</ci></apply></apply>
    </math>
  </component>
</model>'''


# Valid CellML identifiers that are C keywords, C macros, or the kernels' own argument names
@pytest.mark.parametrize("names", [("double", "return"), ("y", "p"), ("dydt", "u"), ("NAN", "static"),
                                   ("n", "c"), ("jv", "out"), ("t_", "_Thread_local")])
def test_c_keywords_and_kernel_argument_names_compile_correctly(tmp_path, names):
    f = tmp_path / "names.cellml"
    f.write_text(_model_with_names(names))
    m = compiled(f)
    assert m.STATE_NAMES == (f"main/{names[0]}",)
    assert m.rhs(0.0, np.array([3.0]))[0] == -0.75


@pytest.mark.parametrize("bad", ['x"y', "x\\y", "x*/y", "x\ny", "caf\u00e9", "x;y", "1x", "x y"])
def test_names_that_are_not_identifiers_are_rejected_by_name(tmp_path, bad):
    f = tmp_path / "names.cellml"
    from xml.sax.saxutils import quoteattr

    text = _model_with_names(("x", "KNAME")).replace('name="KNAME"', f"name={quoteattr(bad)}")
    text = text.replace("<ci>KNAME</ci>", f"<ci>{bad.replace('&', '&amp;').replace('<', '&lt;')}</ci>")
    f.write_text(text)
    with pytest.raises(CellMLError) as info:
        generate(f)
    assert str(f) in str(info.value)


def test_file_name_cannot_break_out_of_comments(tmp_path):
    """CellML names are checked identifiers, but the file name reaches the banner comment and the
    metadata: one with a newline, a comment terminator and a quote stays inside both."""
    d = tmp_path / "x*"
    d.mkdir()
    f = d / 'e*/"\nint evil;.cellml'.replace("/", "")
    f.write_text(_model_with_names(("x", "k")))
    src = generate(f)
    for text in (src.kernel_c, src.kernel_h):
        # only in the banner comment, and escaped in the metadata's C string literal
        assert all(line.lstrip().startswith('"') for line in text.splitlines()[1:] if "int evil;" in line)
        banner = text.splitlines()[0]
        assert banner.startswith("/* Generated") and banner.endswith("*/") and "*/" not in banner[2:-2]
    assert not any(line.lstrip().startswith("int evil") for line in src.wrapper_pyx.splitlines())
    m = compiled(f)
    assert m.rhs(0.0, np.array([3.0]))[0] == -0.75
    assert m.SOURCE == f.name  # the metadata string round-trips the name


# -- fuzzing ---------------------------------------------------------------------------------
class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout()


_TAGS = ["<apply>", "</apply>", "<ci>V</ci>", "<cn>1</cn>", "<cn>", "<piecewise>", "<diff/>", "<eq/>",
         "<component name='x'>", "</component>", "<variable name='q' units='mV'/>", "<math>", "</math>",
         "<bvar><ci>t</ci></bvar>", "&amp;", "<![CDATA[x]]>", "\x00", "<units name='mV'/>", "<import/>"]


@st.composite
def mutated(draw):
    text = BASE
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["delete", "insert", "replace", "duplicate"]))
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 200)))
        if kind == "delete":
            text = text[:i] + text[j:]
        elif kind == "insert":
            text = text[:i] + draw(st.sampled_from(_TAGS)) + text[i:]
        elif kind == "replace":
            text = text[:i] + draw(st.text(max_size=20)) + text[j:]
        else:
            text = text[:i] + text[i:j] + text[i:]
    return text


# derandomize: CI runs the same 120 examples every time (a failure reproduces); tests/fuzz_front_end.py
# explores further, one process per input, so a crash in libcellml is caught and its input kept
@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(text=mutated())
def test_fuzzed_front_end_raises_only_our_errors(tmp_path, text):
    """Parse, repair, analyse, lift and print a mutated model: it either works or raises a
    CodegenError; no other exception, no crash (this runs in-process), no hang (10 s alarm)."""
    f = tmp_path / "fuzz.cellml"
    f.write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(10)
    try:
        generate(f)
    except CodegenError:
        pass
    except _Timeout:
        pytest.fail("the front end hung on a mutated model")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_a_parser_error_names_the_line_and_the_path_once(tmp_path):
    """libcellml names the variable of a parse error but not its line: the message gives it, and the path
    stands once, in the summary."""
    from myoforge.codegen.pipeline import describe

    text = (Path(__file__).parent / "models" / "hh_axon.cellml").read_text()
    bad = tmp_path / "bad.cellml"
    bad.write_text(text.replace('<variable name="start" units="ms" initial_value="10"/>',
                                '<variable name="start" units="ms" initial_value="10" bogus="1"/>'))
    line = next(i for i, l in enumerate(bad.read_text().splitlines(), 1) if "bogus" in l)
    with pytest.raises(CellMLError) as info:
        describe(bad)
    message = str(info.value)
    assert f"line {line}: component 'stimulus', variable 'start'" in message and "bogus" in message
    assert message.count(str(bad)) == 1
    assert info.value.issues[0].line == line


def test_a_file_whose_validation_would_take_unbounded_time_is_refused_quickly(tmp_path):
    """Hardening item 3: a 20 MB file of sibling units definitions ran libcellml's validator for over
    10 minutes (its time grows with the square of their number); now one line, before libcellml."""
    from myoforge.codegen import CellMLError
    from myoforge.codegen.pipeline import describe

    f = tmp_path / "many_units.cellml"
    f.write_text('<?xml version="1.0"?>\n<model xmlns="http://www.cellml.org/cellml/2.0#" name="m">\n'
                 + "".join(f'<units name="u{i}"/>\n' for i in range(20000)) + "</model>\n")
    with pytest.raises(CellMLError, match=r"20000 units definitions, over the limit of 2000.*MYOFORGE_MAX_UNITS"):
        describe(f)  # libcellml's validator alone took 22 s on this file


def test_c_string_literals_round_trip_through_the_compiler(tmp_path):
    """The metadata's C string: quotes, backslashes, trigraphs (``??/`` is a backslash under -std=c99),
    control characters and long text come back from a compiled program as they went in."""
    import subprocess

    from myoforge.codegen.build import compiler
    from myoforge.codegen.printers.c import c_string_literals

    text = 'a"b\\c??/d??=e\n\t\x01' + "".join(chr(c) for c in range(32, 127)) * 3 + '\\"'
    prog = tmp_path / "s.c"
    prog.write_text('#include <stdio.h>\nstatic const char s[] =\n' + "\n".join(c_string_literals(text))
                    + ';\nint main(void) { fwrite(s, 1, sizeof s - 1, stdout); return 0; }\n')
    exe = tmp_path / "s"
    subprocess.run([compiler(), "-std=c99", "-Wall", "-Werror", str(prog), "-o", str(exe)], check=True)
    assert subprocess.run([str(exe)], capture_output=True, check=True).stdout.decode("latin-1") == text
