"""The progress reporter shared by every long run: log records off a terminal, a bar on one."""

import logging
import os
import re
import subprocess
import sys

import pytest

from myoforge.runtime import progress as progress_mod
from myoforge.runtime.progress import Progress, duration_text


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(progress_mod.time, "monotonic", c)
    return c


class Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


@pytest.fixture
def progress_log():
    """The progress records, whatever the ``myoforge`` logger's handlers and propagation (the command line
    configures them when a test calls ``main``)."""
    logger = logging.getLogger("myoforge.progress")
    handler, level = Collect(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    yield handler
    logger.removeHandler(handler)
    logger.setLevel(level)


def records(progress_log):
    return progress_log.lines


def test_log_records_every_interval_with_the_time_left(clock, progress_log):
    p = Progress("fibre", 100.0, "ms", terminal=False, interval=30.0)
    clock.now += 10.0
    p.update(25.0)                     # 10 s after the start: inside the first interval, no record
    assert records(progress_log) == []
    clock.now += 30.0
    p.update(40.0, "interval 2/5")     # 40 s for 40 ms: 60 ms left at 1 ms/s
    clock.now += 5.0
    p.update(45.0)                     # 5 s after the last record: none
    clock.now += 45.0
    p.update(90.0)                     # 90 s for 90 ms: 10 s left
    clock.now += 10.0
    p.close()
    assert records(progress_log) == [
        "fibre: 40 / 100 ms (40 %), interval 2/5, 40 s elapsed, ETA 1 min 0 s",
        "fibre: 90 / 100 ms (90 %), 1 min 30 s elapsed, ETA 10 s",
        "fibre: 90 / 100 ms (90 %), done after 1 min 40 s",
    ]


def test_a_resumed_run_counts_its_rate_from_where_it_started(clock, progress_log):
    p = Progress("whole muscle", 500.0, "ms", start=300.0, terminal=False, interval=0.0)
    clock.now += 20.0
    p.update(400.0)                    # 100 ms in 20 s since the resume: 100 ms left, 20 s
    assert records(progress_log) == ["whole muscle: 400 / 500 ms (80 %), 20 s elapsed, ETA 20 s"]


def test_short_runs_log_nothing_failed_runs_say_where_they_stopped(clock, progress_log):
    with Progress("cell", 10.0, terminal=False, interval=30.0) as p:
        clock.now += 1.0
        p.update(10.0)
    assert records(progress_log) == []       # shorter than one interval: no record at all
    with pytest.raises(RuntimeError):
        with Progress("cell", 10.0, terminal=False, interval=0.0) as p:
            clock.now += 4.0
            p.update(4.0)
            raise RuntimeError("integration failed")
    assert records(progress_log)[-1] == "cell: 4 / 10 (40 %), stopped after 4 s"


def test_disabled_reporter_is_silent(clock, progress_log, capsys):
    p = Progress("x", 10.0, enabled=False, terminal=True, interval=0.0)
    p.update(5.0)
    p.close()
    assert records(progress_log) == [] and capsys.readouterr().err == ""


def test_terminal_draws_a_bar_and_writes_no_records(progress_log, capsys):
    p = Progress("mechanics", 4, "steps", terminal=True, interval=0.0)
    for i in range(1, 5):
        p.update(i)
    p.close()
    err = capsys.readouterr().err
    assert records(progress_log) == [] and "mechanics" in err and "100%" in err and "4/4 steps" in err


def test_interval_from_the_environment(monkeypatch):
    monkeypatch.setenv("MYOFORGE_PROGRESS_INTERVAL", "2.5")
    assert Progress("x", 1.0, terminal=False).interval == 2.5
    monkeypatch.setenv("MYOFORGE_PROGRESS_INTERVAL", "soon")
    with pytest.raises(ValueError, match="MYOFORGE_PROGRESS_INTERVAL='soon'"):
        Progress("x", 1.0, terminal=False)


def test_duration_text():
    assert [duration_text(s) for s in (0.4, 59.4, 60, 190, 3600, 7530)] == \
        ["0 s", "59 s", "1 min 0 s", "3 min 10 s", "1 h 0 min", "2 h 5 min"]


def test_verbosity_options_before_or_after_the_command():
    from myoforge.cli import build_parser

    p = build_parser()
    assert p.parse_args(["-q", "check", "d"]).quiet and p.parse_args(["check", "d", "-q"]).quiet
    assert not p.parse_args(["check", "d"]).quiet
    assert p.parse_args(["-v", "info", "m"]).verbose == 1 and p.parse_args(["info", "m", "-vv"]).verbose == 2
    assert p.parse_args(["-q", "info", "m"]).verbose == 0 and not p.parse_args(["-v", "info", "m"]).quiet


def test_simulate_cell_off_a_terminal_logs_progress_and_q_silences_it(tmp_path):
    """As under nohup: stderr is a file.  Interval 0 so that a short run writes its records."""
    env = {**os.environ, "MYOFORGE_PROGRESS_INTERVAL": "0"}
    cmd = [sys.executable, "-m", "myoforge", "simulate-cell", "shorten_fast", "--duration", "20", "--backend", "lsoda"]
    with open(tmp_path / "log", "w") as log:
        assert subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log).returncode == 0
    lines = (tmp_path / "log").read_text().splitlines()
    assert "\r" not in "".join(lines)
    stamped = [ln for ln in lines if re.fullmatch(r"\d\d:\d\d:\d\d Fast_Twitch: [0-9.]+ / 20 millisecond .*", ln)]
    assert len(stamped) >= 3 and "ETA" in stamped[0] and re.search(r"\(100 %\), done after \d+ s$", stamped[-1])
    quiet = subprocess.run(cmd + ["-q"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert quiet.returncode == 0 and quiet.stderr == ""
