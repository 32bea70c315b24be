"""Lenient repair (codegen/repair.py), --strict, parameter files, unit conversion, import cycles."""
import re

import numpy as np
import pytest

from myoforge.codegen import CellMLError
from myoforge.codegen.frontend import analyse_model
from myoforge.codegen.pipeline import lift_file
from myoforge.codegen.repair import repair
from conftest import compiled, devset_model

HEAD = '<?xml version="1.0"?>\n<model xmlns="http://www.cellml.org/cellml/1.0#" xmlns:cmeta="http://www.cellml.org/metadata/1.0#" name="m">\n'
MATHNS = 'xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/1.0#"'


def _decay(tmp_path, *, t_attrs='', k_value='0.5', units='second', math_attrs='', diff='diff', extra='',
           k_ci='<ci>k</ci>'):
    """dx/dt = -k x in one component, with the defect under test spliced in."""
    text = (HEAD + extra +
            f'<component name="c">\n'
            f'  <variable name="t" units="{units}"{t_attrs}/>\n'
            f'  <variable name="x" units="dimensionless" initial_value="2"/>\n'
            f'  <variable name="k" units="per_s" initial_value="{k_value}"/>\n'
            f'  <math {MATHNS}{math_attrs}>\n'
            f'    <apply><eq/><apply><{diff}/><bvar><ci>t</ci></bvar><ci>x</ci></apply>\n'
            f'      <apply><times/><apply><minus/>{k_ci}</apply><ci>x</ci></apply></apply>\n'
            f'  </math>\n</component>\n'
            '<units name="per_s"><unit units="second" exponent="-1"/></units>\n</model>\n')
    f = tmp_path / "m.cellml"
    f.write_text(text)
    return f


CASES = {
    # kind: (builder kwargs, expected warning fragment)
    "time-initial-value": ({"t_attrs": ' initial_value="0"'}, 'dropped initial_value="0"'),
    "math-metadata": ({"math_attrs": ' cmeta:id="eq1"'}, 'dropped cmeta:id="eq1"'),
    "invalid-id": ({"math_attrs": ' id="1"'}, "id '1' is not an XML name; now 'id_1'"),
    "partialdiff": ({"diff": "partialdiff"}, "partialdiff with one bvar"),
    "units": ({"units": "minute", "extra": ""}, "units 'minute' used but not defined; defined as 60 second"),
    # libcellml 0.7 aborts the whole process on a CDATA section (found by the fuzz test)
    "cdata": ({"k_ci": "<ci><![CDATA[k]]></ci>"}, "CDATA section written as the same, escaped, character data"),
}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_each_repair_is_needed_applied_and_reported_with_line(tmp_path, kind):
    kwargs, fragment = CASES[kind]
    f = _decay(tmp_path, **kwargs)
    with pytest.raises(CellMLError):
        analyse_model(f, strict=True)
    a = analyse_model(f)
    notes = [str(w) for w in a.warnings if f"repaired ({kind})" in str(w)]
    assert len(notes) == 1 and fragment in notes[0], [str(w) for w in a.warnings]
    assert re.search(rf"{re.escape(str(f))}:\d+:", notes[0])  # file and line
    ir = lift_file(f)
    assert [s.qname for s in ir.states] == ["c/x"]


def test_an_initialised_time_connected_into_the_component_that_integrates_over_it(tmp_path):
    """Time declared with initial_value="0" in an environment component and mapped into the component
    whose math has it as <bvar> (Tong et al. 2011 and 2014, Thomas 2000 in the Physiome corpus): libcellml
    refuses 'both a variable of integration and initialised'; the repair follows the connection."""
    text = (HEAD +
            '<component name="environment">\n  <variable name="time" units="second" initial_value="0" '
            'public_interface="out"/>\n</component>\n'
            '<component name="c">\n  <variable name="time" units="second" public_interface="in"/>\n'
            '  <variable name="x" units="dimensionless" initial_value="2"/>\n'
            '  <variable name="k" units="per_s" initial_value="0.5"/>\n'
            f'  <math {MATHNS}>\n'
            '    <apply><eq/><apply><diff/><bvar><ci>time</ci></bvar><ci>x</ci></apply>\n'
            '      <apply><times/><apply><minus/><ci>k</ci></apply><ci>x</ci></apply></apply>\n'
            '  </math>\n</component>\n'
            '<connection><map_components component_1="environment" component_2="c"/>'
            '<map_variables variable_1="time" variable_2="time"/></connection>\n'
            '<units name="per_s"><unit units="second" exponent="-1"/></units>\n</model>\n')
    f = tmp_path / "m.cellml"
    f.write_text(text)
    with pytest.raises(CellMLError, match="both a variable of integration and initialised"):
        analyse_model(f, strict=True)
    a = analyse_model(f)
    notes = [str(w) for w in a.warnings if "repaired (time-initial-value)" in str(w)]
    assert len(notes) == 1 and "environment" in notes[0] and 'dropped initial_value="0"' in notes[0]
    m = compiled(f)
    assert m.rhs(0.0, np.array([2.0]))[0] == pytest.approx(-1.0, rel=1e-15)
    # a variable merely connected to something else is not touched: x keeps its initial value
    new, _ = repair(text, str(f))
    assert 'name="x" units="dimensionless" initial_value="2"' in new


def test_e_notation_keeps_the_number(tmp_path):
    f = _decay(tmp_path)
    text = f.read_text().replace('<ci>k</ci></apply><ci>x</ci>',
                                 '<ci>k</ci></apply><ci>x</ci><cn cellml:units="dimensionless">5.828e-5</cn>')
    f.write_text(text)
    with pytest.raises(CellMLError, match="'cn'"):
        analyse_model(f, strict=True)
    new, notes = repair(text, str(f))
    assert '<cn cellml:units="dimensionless" type="e-notation">5.828<sep/>-5</cn>' in new
    m = compiled(f)
    # dx/dt = -k x 5.828e-5 exactly
    assert m.rhs(0.0, np.array([2.0]))[0] == pytest.approx(-0.5 * 2.0 * 5.828e-5, rel=1e-15)


def test_duplicate_ids_get_suffixes_and_nothing_else_changes():
    text = '<a cmeta:id="x"/><b cmeta:id="x"/><c id="x_2"/><d cmeta:id="y"/>'
    new, notes = repair(text, "f.cellml")
    ids = re.findall(r'id="([^"]+)"', new)
    assert len(set(ids)) == 4 and ids[0] == "x" and ids[3] == "y"
    assert [n.message.split(":")[0] for n in notes] == ["repaired (duplicate-id)"] * (len(notes))
    assert re.sub(r'id="[^"]+"', "", new) == re.sub(r'id="[^"]+"', "", text)


def test_repairs_leave_comments_alone():
    text = '<!-- <cn>1e-3</cn> id="1" --><cn>2e-3</cn>'
    new, notes = repair(text, "f.cellml")
    assert new.startswith('<!-- <cn>1e-3</cn> id="1" -->') and len(notes) == 1


# real files whose only defects are repairable: (devset key, repair kind)
DEVSET_REPAIRS = [
    ("beeler-reuter-1977", "math-metadata"),
    ("cloutier-2009", "invalid-id"),
    ("hinch-greenstein", "duplicate-id"),
    ("jafri-rice-winslow", "e-notation"),
    ("maly-wiley-lauffenburger", "partialdiff"),
    ("a-0d-model-of-the-heart", "time-initial-value"),
    ("overgaard-2007", "units"),
]


@pytest.mark.parametrize("key,kind", DEVSET_REPAIRS)
def test_devset_rejections_that_repairs_fix(key, kind):
    path = devset_model(key)
    with pytest.raises(CellMLError) as info:
        analyse_model(path, strict=True)
    assert path.name in str(info.value)
    a = analyse_model(path)
    assert a.type == "ode"
    assert any(f"repaired ({kind})" in str(w) for w in a.warnings)


@pytest.mark.parametrize("key", ["herz-bonhoeffer"])
def test_parameter_file_supplies_what_the_error_lists(tmp_path, key):
    """The under-constraint error lists each variable without a value; a parameter file giving
    exactly those makes the model compile and run (values are placeholders, 0.5 each, for the
    mechanism only: the published values are not in these files)."""
    from myoforge.codegen import compile_model
    from myoforge.runtime import Kernel, simulate

    path = devset_model(key)
    with pytest.raises(CellMLError) as info:
        analyse_model(path)
    assert "--parameter-file" in str(info.value)
    missing = sorted({f"{i.component}/{i.variable}" for i in info.value.issues})
    assert missing and all(i.component and i.variable for i in info.value.issues)
    values = tmp_path / "values.toml"
    values.write_text("[values]\n" + "".join(f'"{q}" = 0.5\n' for q in missing))
    k = Kernel(compile_model(path, parameter_file=values))
    states = set(k.state_names)
    for q in missing:
        if q in states:
            assert k.initial_state({})[k.state_index(q)] == 0.5
    r = simulate(k, 0.01)
    assert np.all(np.isfinite(r.states))


def test_parameter_file_initial_values_leave_the_real_inconsistency(tmp_path):
    """Bertram-Sherman 2004 lacks five initial values *and* its IP3 receptor equations do not
    determine their variables: with the initial values supplied, what is left names the latter."""
    path = devset_model("bertram-sherman")
    with pytest.raises(CellMLError) as info:
        analyse_model(path)
    not_init = sorted({f"{i.component}/{i.variable}" for i in info.value.issues if "not initialised" in i.message})
    assert "membrane/V" in not_init
    with pytest.raises(CellMLError) as info:
        analyse_model(path, values={q: 0.5 for q in not_init}, values_source="test")
    left = {f"{i.component}/{i.variable}" for i in info.value.issues}
    assert left and not (left & set(not_init))
    assert any(q.startswith("calcium_efflux_through_the_IP3R/") for q in left)


def test_parameter_file_errors_name_the_entry(tmp_path):
    from myoforge.codegen import compile_model

    path = devset_model("herz-bonhoeffer")
    bad = tmp_path / "bad.toml"
    bad.write_text('"x/nope" = 1.0\n')
    with pytest.raises(CellMLError, match="component 'x' has no variable 'nope'"):
        compile_model(path, parameter_file=bad)
    bad.write_text('"x/x" = "many"\n')
    with pytest.raises(CellMLError, match="must be a number"):
        compile_model(path, parameter_file=bad)
    bad.write_text('"x/x" = \n')
    with pytest.raises(CellMLError, match="not valid TOML"):
        compile_model(path, parameter_file=bad)


def test_fragment_file_is_explained():
    path = devset_model("westermark-lansner")
    with pytest.raises(CellMLError, match="fragment meant to be imported"):
        analyse_model(path)


def test_connected_variables_in_different_units_are_converted(tmp_path):
    """V in volt in one component, in millivolt in another: libcellml's analyser inserts the factor 1000."""
    f = tmp_path / "units.cellml"
    f.write_text(HEAD + '''
<units name="mV"><unit units="volt" prefix="milli"/></units>
<units name="ms"><unit units="second" prefix="milli"/></units>
<units name="V_per_s"><unit units="volt"/><unit units="second" exponent="-1"/></units>
<component name="cell">
  <variable name="t" units="second" public_interface="out"/>
  <variable name="V" units="volt" initial_value="-0.08" public_interface="out"/>
  <variable name="dVdt" units="V_per_s" public_interface="in"/>
  <math xmlns="http://www.w3.org/1998/Math/MathML">
    <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>V</ci></apply><ci>dVdt</ci></apply>
  </math>
</component>
<component name="drive">
  <variable name="t" units="ms" public_interface="in"/>
  <variable name="V" units="mV" public_interface="in"/>
  <variable name="dVdt" units="V_per_s" public_interface="out"/>
  <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/1.0#">
    <apply><eq/><ci>dVdt</ci><apply><times/><cn cellml:units="V_per_s">1</cn>
      <apply><divide/><ci>V</ci><cn cellml:units="mV">-80</cn></apply></apply></apply>
  </math>
</component>
<connection><map_components component_1="cell" component_2="drive"/>
  <map_variables variable_1="t" variable_2="t"/><map_variables variable_1="V" variable_2="V"/>
  <map_variables variable_1="dVdt" variable_2="dVdt"/></connection>
</model>''')
    m = compiled(f)
    # drive sees V = -80 mV (converted from -0.08 V): dV/dt = 1 V/s
    assert m.rhs(0.0, np.array([-0.08]))[0] == pytest.approx(1.0, rel=1e-14)


def test_incompatible_units_are_warned_with_both_definitions(tmp_path):
    f = _decay(tmp_path)
    text = f.read_text().replace('<variable name="k" units="per_s"', '<variable name="k" units="volt"')
    f.write_text(text)
    a = analyse_model(f)
    units_warnings = [str(w) for w in a.warnings if "not equivalent" in str(w)]
    assert len(units_warnings) == 1, [str(w) for w in a.warnings]
    assert "'second^-1'" in units_warnings[0] and "'volt'" in units_warnings[0] and "component 'c'" in units_warnings[0]


def test_import_cycle_is_reported_by_name(tmp_path):
    for a, b in (("a", "b"), ("b", "a")):
        (tmp_path / f"{a}.cellml").write_text(
            '<?xml version="1.0"?><model xmlns="http://www.cellml.org/cellml/1.1#" '
            f'xmlns:xlink="http://www.w3.org/1999/xlink" name="{a}"><import xlink:href="{b}.cellml">'
            f'<component name="c{b}" component_ref="c"/></import></model>')
    with pytest.raises(CellMLError, match="import cycle") as info:
        analyse_model(tmp_path / "a.cellml")
    assert "a.cellml -> " in str(info.value) and "b.cellml" in str(info.value)


def test_unconvertible_units_across_a_connection_warn_and_pass_the_value(tmp_path):
    """k in mV connected to k in second: invalid CellML (libcellml's validator and analyser refuse it).
    Lenient: a warning naming both variables and units, the value passed unconverted."""
    f = tmp_path / "u.cellml"
    f.write_text(HEAD + '''
<units name="mV"><unit units="volt" prefix="milli"/></units>
<component name="a"><variable name="t" units="second" public_interface="out"/>
 <variable name="x" units="dimensionless" initial_value="1" public_interface="out"/>
 <variable name="k" units="mV" public_interface="in"/>
 <math xmlns="http://www.w3.org/1998/Math/MathML"><apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply><ci>k</ci></apply></math></component>
<component name="b"><variable name="k" units="second" initial_value="2" public_interface="out"/></component>
<connection><map_components component_1="a" component_2="b"/><map_variables variable_1="k" variable_2="k"/></connection>
</model>''')
    with pytest.raises(CellMLError, match="non-matching units of 'second'"):
        analyse_model(f, strict=True)
    a = analyse_model(f)
    notes = [str(w) for w in a.warnings if "units-mismatch" in w.message]
    assert len(notes) == 1 and "a/k in 'mV'" in notes[0] and "b/k in 'second'" in notes[0]
    assert compiled(f).rhs(0.0, np.array([1.0]))[0] == 2.0


def test_the_repaired_minute_is_sixty_seconds_in_a_conversion(tmp_path):
    """k = 30 per minute, connected to a component that uses it per second: the analyser converts it to
    0.5 per second, so dx/dt = -0.5 x (a 'minute' repaired as 6 s would give -5 x, and the test of the
    warning text alone let that through)."""
    text = (HEAD.replace('xmlns:cmeta="http://www.cellml.org/metadata/1.0#" ', '') +
            '<units name="per_s"><unit units="second" exponent="-1"/></units>\n'
            '<units name="per_minute"><unit units="minute" exponent="-1"/></units>\n'
            '<component name="source">\n'
            '  <variable name="k" units="per_minute" initial_value="30" public_interface="out"/>\n'
            '</component>\n'
            '<component name="c">\n'
            '  <variable name="t" units="second"/>\n'
            '  <variable name="x" units="dimensionless" initial_value="2"/>\n'
            '  <variable name="k" units="per_s" public_interface="in"/>\n'
            f'  <math {MATHNS}>\n'
            '    <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>\n'
            '      <apply><times/><apply><minus/><ci>k</ci></apply><ci>x</ci></apply></apply>\n'
            '  </math>\n</component>\n'
            '<connection><map_components component_1="source" component_2="c"/>'
            '<map_variables variable_1="k" variable_2="k"/></connection>\n</model>\n')
    f = tmp_path / "minute.cellml"
    f.write_text(text)
    m = compiled(f)
    assert m.rhs(0.0, np.array([2.0]))[0] == pytest.approx(-0.5 * 2.0, rel=1e-14)


def test_a_plus_signed_exponent_is_repaired_to_the_same_number(tmp_path):
    """libcellml's parser refuses exponent="+2" although the model it builds is fine (own-models issue)."""
    extra = '<units name="m2"><unit units="metre" exponent="+2"/></units>\n'
    f = _decay(tmp_path, extra=extra)
    with pytest.raises(CellMLError):
        analyse_model(f, strict=True)
    a = analyse_model(f)
    notes = [str(w) for w in a.warnings if "repaired (plus-sign)" in str(w)]
    assert len(notes) == 1 and "exponent" in notes[0] and re.search(rf"{re.escape(str(f))}:\d+:", notes[0])
    new, _ = repair(f.read_text(), str(f))
    assert 'exponent="2"' in new and 'exponent="+2"' not in new


def test_a_repeated_variable_mapping_is_dropped(tmp_path):
    """The same map_variables twice in one connection: libcellml refuses the file ('Connection ... is not
    unique'); the repeat is dropped and the model is the one the author meant: dx/dt = -k g x."""
    text = (HEAD +
            '<units name="per_s"><unit units="second" exponent="-1"/></units>\n'
            '<component name="source">\n'
            '  <variable name="k" units="per_s" initial_value="0.25" public_interface="out"/>\n'
            '  <variable name="g" units="dimensionless" initial_value="3" public_interface="out"/>\n'
            '</component>\n'
            '<component name="c">\n'
            '  <variable name="t" units="second"/>\n'
            '  <variable name="x" units="dimensionless" initial_value="2"/>\n'
            '  <variable name="k" units="per_s" public_interface="in"/>\n'
            '  <variable name="g" units="dimensionless" public_interface="in"/>\n'
            f'  <math {MATHNS}>\n'
            '    <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>\n'
            '      <apply><times/><apply><minus/><ci>k</ci></apply><ci>g</ci><ci>x</ci></apply></apply>\n'
            '  </math>\n</component>\n'
            '<connection><map_components component_1="source" component_2="c"/>'
            '<map_variables variable_1="k" variable_2="k"/><map_variables variable_1="g" variable_2="g"/>\n'
            '  <map_variables variable_1="k" variable_2="k" /></connection>\n'
            '</model>\n')
    f = tmp_path / "dup.cellml"
    f.write_text(text)
    with pytest.raises(CellMLError, match="not unique"):
        analyse_model(f, strict=True)
    a = analyse_model(f)
    notes = [str(w) for w in a.warnings if "repaired (duplicate-connection)" in str(w)]
    assert len(notes) == 1 and f"{f}:" in notes[0], [str(w) for w in a.warnings]
    m = compiled(f)
    assert m.rhs(0.0, np.array([2.0]))[0] == pytest.approx(-0.25 * 3.0 * 2.0, rel=1e-14)


def test_missing_values_are_refused_by_default_and_zero_on_request(tmp_path, capsys):
    """A state without an initial value and a constant without a value: refused, naming both, by default;
    --missing-values zero sets each to 0 with a warning per variable (Myokit's behaviour, knowingly)."""
    from myoforge.cli import main
    from myoforge.codegen import compile_model
    from myoforge.codegen.pipeline import values_for

    f = _decay(tmp_path, k_value="0.5")
    text = f.read_text().replace(' initial_value="2"', "").replace(' initial_value="0.5"', "")
    f.write_text(text)
    with pytest.raises(CellMLError) as info:
        compile_model(f)
    assert "c/x" in str(info.value).replace("component 'c', variable 'x'", "c/x")
    values, source = values_for(f, missing_values="zero")
    assert values == {"c/x": 0.0, "c/k": 0.0} and source == "--missing-values zero"
    m = compile_model(f, missing_values="zero")
    assert list(m.initial_state()) == [0.0]
    a = analyse_model(f, values=values, values_source=source)
    notes = [str(w) for w in a.warnings if "--missing-values zero" in str(w)]
    assert len(notes) == 2
    assert main(["simulate-cell", str(f), "--duration", "1", "--missing-values", "zero"]) == 0


def _three_components(connections: str, groups: str) -> str:
    """env (time), src (x' = -k x, k from par), par (k): the same model whatever the connections' layout."""
    return (HEAD +
            '<units name="per_s"><unit units="second" exponent="-1"/></units>\n'
            '<component name="env"><variable name="t" units="second" public_interface="out"/></component>\n'
            '<component name="par"><variable name="k" units="per_s" initial_value="0.5" public_interface="out"/>'
            '<variable name="t" units="second" public_interface="in"/></component>\n'
            '<component name="src"><variable name="t" units="second" public_interface="in"/>'
            '<variable name="k" units="per_s" public_interface="in"/>'
            '<variable name="x" units="dimensionless" initial_value="2"/>'
            f'<math {MATHNS}><apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply>'
            '<apply><times/><apply><minus/><ci>k</ci></apply><ci>x</ci></apply></apply></math></component>\n'
            '<component name="sub1"/><component name="sub2"/>\n'
            + connections + groups + '</model>\n')


def _conn(c1, c2, *pairs):
    maps = "".join(f'<map_variables variable_1="{a}" variable_2="{b}"/>' for a, b in pairs)
    return f'<connection><map_components component_1="{c1}" component_2="{c2}"/>{maps}</connection>\n'


def test_a_second_connection_of_a_pair_and_further_encapsulation_groups_are_merged(tmp_path):
    """Corpus: butera_single_cell_1999 (a second connection of one pair: 'Connection ... is not unique') and
    Modele_KAPELA (three encapsulation groups: 'more than one encapsulation element') were refused; merged,
    they give the model that has them as one."""
    from myoforge.runtime import Kernel, simulate

    group = '<group><relationship_ref relationship="encapsulation"/>{}</group>\n'
    one = (_conn("env", "src", ("t", "t")) + _conn("env", "par", ("t", "t")) + _conn("par", "src", ("k", "k")),
           group.format('<component_ref component="src"><component_ref component="sub1"/></component_ref>'
                        '<component_ref component="par"><component_ref component="sub2"/></component_ref>'))
    split = (_conn("env", "src", ("t", "t")) + _conn("par", "src", ("t", "t")) + _conn("env", "par", ("t", "t"))
             + _conn("src", "par", ("k", "k"), ("t", "t")),  # turned round, with a mapping the first has
             group.format('<component_ref component="src"><component_ref component="sub1"/></component_ref>')
             + group.format('<component_ref component="par"><component_ref component="sub2"/></component_ref>'))
    runs = {}
    for name, (connections, groups) in (("one", one), ("split", split)):
        f = tmp_path / f"{name}.cellml"
        f.write_text(_three_components(connections, groups))
        if name == "split":
            with pytest.raises(CellMLError, match="not unique|more than one encapsulation"):
                analyse_model(f, strict=True)
            kinds = [str(w) for w in analyse_model(f).warnings]
            assert any("repaired (duplicate-connection): a second connection of components 'src' and 'par'" in w
                       for w in kinds), kinds
            assert any("repaired (encapsulation-groups)" in w for w in kinds), kinds
        runs[name] = simulate(Kernel(compiled(f)), 2.0, rtol=1e-10, atol=1e-12)["src/x"]
    assert np.array_equal(runs["one"], runs["split"])
    assert runs["one"][-1] == pytest.approx(2.0 * np.exp(-1.0), rel=1e-7)
