"""SED-ML experiments and COMBINE archives (`myoforge run`), against the same experiment through the Python API."""

import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsedml")

from myoforge.cli import main  # noqa: E402
from myoforge.codegen import compile_model  # noqa: E402
from myoforge.runtime import Kernel, simulate  # noqa: E402

HERE = Path(__file__).parent
ELOWITZ = next((HERE / "models" / "devset").glob("*elowitz-leibler*/data/*.cellml"))
X = "/cellml:model/cellml:component[@name='{c}']/cellml:variable[@name='{v}']"


def sedml(changes="", algorithm="KISAO:0000019", parameters="", extra_tasks="", start=0.0):
    change_xml = "".join(
        f'<changeAttribute target="{X.format(c=c, v=v)}/@initial_value" newValue="{value}"/>' for c, v, value in changes)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<sedML xmlns="http://sed-ml.org/sed-ml/level1/version3" xmlns:cellml="http://www.cellml.org/cellml/1.0#"
       level="1" version="3">
  <listOfSimulations>
    <uniformTimeCourse id="sim" initialTime="0" outputStartTime="{start}" outputEndTime="100" numberOfPoints="200">
      <algorithm kisaoID="{algorithm}"><listOfAlgorithmParameters>{parameters}</listOfAlgorithmParameters></algorithm>
    </uniformTimeCourse>
  </listOfSimulations>
  <listOfModels>
    <model id="m" language="urn:sedml:language:cellml.1_0" source="repressilator.cellml">
      <listOfChanges>{change_xml}</listOfChanges>
    </model>
  </listOfModels>
  <listOfTasks>
    <task id="task" modelReference="m" simulationReference="sim"/>{extra_tasks}
  </listOfTasks>
  <listOfDataGenerators>
    <dataGenerator id="time"><listOfVariables>
      <variable id="t" symbol="urn:sedml:symbol:time" taskReference="task"/></listOfVariables>
      <math xmlns="http://www.w3.org/1998/Math/MathML"><ci>t</ci></math></dataGenerator>
    <dataGenerator id="cl"><listOfVariables>
      <variable id="v" target="{X.format(c='M_cl', v='M_cl')}" taskReference="task"/></listOfVariables>
      <math xmlns="http://www.w3.org/1998/Math/MathML"><ci>v</ci></math></dataGenerator>
    <dataGenerator id="twice_tetR"><listOfVariables>
      <variable id="p" target="{X.format(c='P_tetR', v='P_tetR')}" taskReference="task"/></listOfVariables>
      <math xmlns="http://www.w3.org/1998/Math/MathML"><apply><times/><cn>2</cn><ci>p</ci></apply></math>
    </dataGenerator>
  </listOfDataGenerators>
  <listOfOutputs>
    <report id="report"><listOfDataSets>
      <dataSet id="d1" label="time" dataReference="time"/>
      <dataSet id="d2" label="M_cl" dataReference="cl"/>
      <dataSet id="d3" label="2 P_tetR" dataReference="twice_tetR"/></listOfDataSets></report>
    <plot2D id="plot"><listOfCurves>
      <curve id="c1" name="M_cl" logX="false" logY="false" xDataReference="time" yDataReference="cl"/></listOfCurves>
    </plot2D>
  </listOfOutputs>
</sedML>
"""


def folder(tmp_path, text):
    shutil.copy(ELOWITZ, tmp_path / "repressilator.cellml")
    path = tmp_path / "experiment.sedml"
    path.write_text(text)
    return path


def report(out):
    return np.genfromtxt(out / "experiment.sedml" / "report.csv", delimiter=",", names=True)


def test_a_time_course_with_a_changed_constant_and_state_equals_the_python_api(tmp_path):
    path = folder(tmp_path, sedml(changes=[("parameters", "efficiency", 25.0), ("M_cl", "M_cl", 3.0)]))
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q"]) == 0
    got = report(tmp_path / "out")
    k = Kernel(compile_model(tmp_path / "repressilator.cellml", parameters=["parameters/efficiency"]))
    t = np.linspace(0, 100, 201)
    r = simulate(k, t0=0.0, t_end=100.0, t_eval=t, parameters={"parameters/efficiency": 25.0},
                 y0={"M_cl/M_cl": 3.0}, backend="cvode")
    assert np.array_equal(got["time"], t)
    assert np.allclose(got["M_cl"], r["M_cl/M_cl"], rtol=1e-15, atol=0)
    assert np.allclose(got["2_P_tetR"], 2 * r["P_tetR/P_tetR"], rtol=1e-15, atol=0)
    plain = simulate(Kernel(compile_model(ELOWITZ)), t0=0.0, t_end=100.0, t_eval=t, backend="cvode")
    assert not np.allclose(got["M_cl"], plain["M_cl/M_cl"], rtol=1e-3)   # the changes took effect
    assert (tmp_path / "out" / "experiment.sedml" / "plot.png").stat().st_size > 5000
    log = (tmp_path / "out" / "log.yaml").read_text()
    assert log.startswith("status: SUCCEEDED") and "id: 'task'\n        status: SUCCEEDED" in log


def test_lsoda_with_its_tolerances_and_a_later_output_start(tmp_path):
    pars = ('<algorithmParameter kisaoID="KISAO:0000209" value="1e-9"/>'
            '<algorithmParameter kisaoID="KISAO:0000211" value="1e-11"/>')
    path = folder(tmp_path, sedml(algorithm="KISAO:0000088", parameters=pars, start=50.0))
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q"]) == 0
    got = report(tmp_path / "out")
    t = np.linspace(50, 100, 201)
    r = simulate(Kernel(compile_model(ELOWITZ)), t0=0.0, t_end=100.0, t_eval=t, backend="lsoda", rtol=1e-9,
                 atol=1e-11)
    assert np.array_equal(got["time"], t) and np.allclose(got["M_cl"], r["M_cl/M_cl"], rtol=1e-15, atol=0)


def test_an_archive_round_trip_gives_the_same_report(tmp_path):
    import libcombine

    path = folder(tmp_path, sedml(changes=[("parameters", "efficiency", 25.0)]))
    assert main(["run", str(path), "-o", str(tmp_path / "plain"), "-q"]) == 0
    archive = libcombine.CombineArchive()
    archive.addFile(str(path), "./experiment.sedml", libcombine.KnownFormats.lookupFormat("sedml"), True)
    archive.addFile(str(tmp_path / "repressilator.cellml"), "./repressilator.cellml",
                    libcombine.KnownFormats.lookupFormat("cellml"), False)
    assert archive.writeToFile(str(tmp_path / "experiment.omex"))
    assert main(["run", "-i", str(tmp_path / "experiment.omex"), "-o", str(tmp_path / "omex"), "-q"]) == 0
    a = (tmp_path / "plain" / "experiment.sedml" / "report.csv").read_text()
    assert (tmp_path / "omex" / "experiment.sedml" / "report.csv").read_text() == a


SCAN = ('<repeatedTask id="scan" range="r" resetModel="true"><listOfRanges><vectorRange id="r">'
        '<value>15</value><value>20</value><value>25</value></vectorRange></listOfRanges><listOfChanges>'
        f'<setValue target="{X.format(c="parameters", v="efficiency")}" modelReference="m" range="r">'
        '<math xmlns="http://www.w3.org/1998/Math/MathML"><ci>r</ci></math></setValue></listOfChanges>'
        '<listOfSubTasks><subTask order="1" task="task"/></listOfSubTasks></repeatedTask>')


def test_a_parameter_scan_gives_one_column_per_value_as_the_api_does(tmp_path):
    text = sedml(extra_tasks=SCAN).replace('taskReference="task"/></listOfVariables>\n      <math xmlns='
                                           '"http://www.w3.org/1998/Math/MathML"><ci>v</ci>',
                                           'taskReference="scan"/></listOfVariables>\n      <math xmlns='
                                           '"http://www.w3.org/1998/Math/MathML"><ci>v</ci>')
    assert text.count('taskReference="scan"') == 1  # M_cl of the scan; time and 2 P_tetR of the plain task
    path = folder(tmp_path, text)
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q"]) == 0
    got = report(tmp_path / "out")
    assert got.dtype.names == ("time", "M_cl0", "M_cl1", "M_cl2", "2_P_tetR")
    k = Kernel(compile_model(tmp_path / "repressilator.cellml", parameters=["parameters/efficiency"]))
    t = np.linspace(0, 100, 201)
    for i, value in enumerate((15.0, 20.0, 25.0)):
        r = simulate(k, t0=0.0, t_end=100.0, t_eval=t, parameters={"parameters/efficiency": value}, backend="cvode")
        assert np.allclose(got[f"M_cl{i}"], r["M_cl/M_cl"], rtol=1e-15, atol=0)
    assert not np.allclose(got["M_cl0"], got["M_cl2"], rtol=1e-2)
    header = (tmp_path / "out" / "experiment.sedml" / "report.csv").read_text().splitlines()[0]
    assert header == "time,M_cl[0],M_cl[1],M_cl[2],2 P_tetR"


def test_what_cannot_run_is_refused_or_logged(tmp_path, capsys):
    path = folder(tmp_path, sedml(algorithm="KISAO:0000030"))
    assert main(["run", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "algorithm 'KISAO:0000030' is not supported; use one of KISAO_0000019 (cvode), KISAO_0000088" in err
    assert len(err.strip().splitlines()) == 1
    (tmp_path / "repressilator.cellml").unlink()
    path.write_text(sedml())
    assert main(["run", str(path), "-o", str(tmp_path / "out")]) == 2
    assert "the model file 'repressilator.cellml' is not there" in capsys.readouterr().err
    repeated = ('<repeatedTask id="scan" range="r" resetModel="false"><listOfRanges><uniformRange id="r" start="1" '
                'end="2" numberOfPoints="2" type="linear"/></listOfRanges><listOfSubTasks><subTask order="1" '
                'task="task"/></listOfSubTasks></repeatedTask>')
    path = folder(tmp_path, sedml(extra_tasks=repeated))
    assert main(["run", str(path), "-o", str(tmp_path / "out2")]) == 0
    out = capsys.readouterr().out
    assert "task scan: SKIPPED (resetModel=\"false\" (each iteration continuing from the last) is not run" in out
    assert "status: SKIPPED" in (tmp_path / "out2" / "log.yaml").read_text()


def test_the_worked_experiment_in_docs_runs(tmp_path):
    """docs/sedml.md's experiment on the bundled fast-twitch model: both tasks, the report and the plot; halving
    g_Cl slows the repolarisation (vS higher on the way down), the peak barely moves."""
    assert main(["run", str(HERE.parent / "docs" / "sedml" / "shorten_twitch.sedml"), "-o", str(tmp_path), "-q"]) == 0
    r = np.genfromtxt(tmp_path / "shorten_twitch.sedml" / "twitch_report.csv", delimiter=",", names=True)
    assert r.dtype.names == ("time_ms", "vS_published_mV", "vS_half_gCl_mV", "A2_published_uM", "A2_half_gCl_uM")
    assert len(r) == 1001 and r["time_ms"][-1] == 50.0
    assert abs(r["vS_published_mV"].max() - r["vS_half_gCl_mV"].max()) < 5.0 < r["vS_published_mV"].max() - 30
    down = (r["time_ms"] > 2.0) & (r["time_ms"] < 4.0)
    assert np.all(r["vS_half_gCl_mV"][down] > r["vS_published_mV"][down])
    assert (tmp_path / "shorten_twitch.sedml" / "vS_plot.png").exists()
