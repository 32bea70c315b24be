"""What the figures show (own-models issue, item 5): chosen panels, distinct probe traces, marks."""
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
