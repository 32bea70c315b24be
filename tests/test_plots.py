"""What the figures show (own-models issue, item 5): chosen panels, distinct probe traces, marks."""
from pathlib import Path

import numpy as np
import pytest

from myoforge.cli import main
from myoforge.runtime.fibre import simulate_fibre
from myoforge.runtime.plot import probe_positions


def test_plot_states_chooses_the_panels_and_an_unknown_name_fails_before_the_run(tmp_path, capsys):
    png = tmp_path / "cell.png"
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--plot", str(png),
                 "--plot-states", "wal_environment/vS,razumova/A_1,wal_environment/I_HH"]) == 0
    assert png.exists()
    capsys.readouterr()
    assert main(["simulate-cell", "shorten_fast", "--duration", "5", "--plot-states", "vS"]) == 2
    err = capsys.readouterr()
    assert "did you mean wal_environment/vS" in err.err and "peak" not in err.out


def test_centre_stimulated_probes_are_distinct_and_on_one_side():
    r = simulate_fibre("shorten_fast", 0.1, length=4.0, dx=0.125, stimulus="centre", dt_record=0.05)
    xs = [r.x[r.node(p)] for p in probe_positions(r)]
    assert len(set(xs)) == 3 and all(x > r.x[r.stimulus_node] for x in xs)
    r = simulate_fibre("shorten_fast", 0.1, length=4.0, dx=0.125, stimulus="end", dt_record=0.05)
    assert [r.x[r.node(p)] for p in probe_positions(r)] == pytest.approx([1.0, 2.0, 3.0])


def test_the_force_figures_raster_legend_is_outside_the_raster(tmp_path, monkeypatch):
    """The raster's legend sat in its upper left corner and hid spikes (unit 4 at about 2 ms)."""
    import matplotlib.pyplot as plt

    from myoforge.runtime.muscle.force import plot_force

    figures = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))
    t = np.arange(1.0, 51.0)
    spikes = [[2.0, 30.0], [5.0], [1.0, 2.0, 3.0], [2.0, 20.0]]
    plot_force(tmp_path / "force.png", t, np.sqrt(t), spikes, np.array([True, True, False, False]))
    fig = figures[-1]
    fig.canvas.draw()
    raster = fig.axes[1]
    box, legend = raster.get_window_extent(), raster.get_legend().get_window_extent()
    assert legend.x0 >= box.x1, (legend, box)  # wholly to the right of the raster
    assert (tmp_path / "force.png").stat().st_size > 0
    plt.close(fig)


def test_a_long_component_name_stays_inside_the_cell_figure(tmp_path, monkeypatch):
    """COMPUTE_CONCENTRATION_AND_VOLTAGE_DERIVATIVES/V ran off the figure's left edge as the y label: the
    label is cut, on two lines, and the panel's legend has the full name."""
    import matplotlib.pyplot as plt
    from conftest import compiled

    from myoforge.runtime import Kernel, simulate
    from myoforge.runtime.plot import plot_cell

    long = "COMPUTE_CONCENTRATION_AND_VOLTAGE_DERIVATIVES"
    src = (Path(__file__).parent / "models" / "hh_small.cellml").read_text()
    f = tmp_path / "long_names.cellml"
    f.write_text(src.replace('<component name="membrane">', f'<component name="{long}">'))
    k = Kernel(compiled(f))
    r = simulate(k, 5.0)
    figures = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))
    plot_cell(r, tmp_path / "cell.png", variables=[f"{long}/V"])
    fig = figures[-1]
    fig.canvas.draw()
    ax = fig.axes[0]
    label = ax.yaxis.label.get_window_extent()
    assert label.x0 >= 0 and label.x1 <= fig.bbox.x1 and label.y0 >= 0 and label.y1 <= fig.bbox.y1, label
    assert f"{long}/V" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_without_roles_the_sarcolemma_potential_and_a2_are_shown_and_the_choice_is_said(tmp_path, monkeypatch,
                                                                                        fresh_cache):
    """A Shorten-derived file without roles used to be summarised and plotted by its T-tubule potential vT
    (the first state in mV, peak -10 mV) with no crossbridge panel."""
    import matplotlib.pyplot as plt
    from conftest import compiled, shorten_with_two_more_states

    from myoforge.runtime import Kernel, simulate
    from myoforge.runtime.plot import plot_cell

    k = Kernel(compiled(shorten_with_two_more_states(tmp_path)))
    assert "voltage" not in k.roles
    name, why = k.membrane_potential_choice()
    assert name == "wal_environment/vS" and "wal_environment/vT" in why and "--role voltage=C/V" in why
    r = simulate(k, 10.0)
    line = r.summary()
    assert line.startswith("peak wal_environment/vS = ") and "--role voltage" in line
    assert max(r["wal_environment/vS"]) > 20.0  # the sarcolemma's AP, not vT's -10 mV
    figures = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))
    plot_cell(r, tmp_path / "cell.png")
    fig = figures[-1]
    shown = [ax.get_legend().get_texts()[0].get_text() for ax in fig.axes]
    assert shown == ["wal_environment/vS", "razumova/A_2"]
    assert any("--role voltage=C/V" in t.get_text() for t in fig.texts)
