"""One progress reporter for every long run (a cell, a fibre, MURFs, the mechanics' series, the whole muscle).

On a terminal it draws a live bar with the rate and the time left (tqdm). Anywhere else (``nohup``, a batch
scheduler, CI, output piped to a file) a bar would be one endless line of carriage returns, so it writes a
``logging`` record on the ``myoforge.progress`` logger instead: every :data:`LOG_INTERVAL_S` seconds,
and once more at the end of a run that wrote one, each with the position, the elapsed time and the
estimated time left (a run shorter than the interval writes none)::

    14:02:31 whole muscle: 120 / 500 ms (24 %), interval 2/5: mechanics 20/100 ms, 3 min 10 s elapsed, ETA 10 min 2 s

The command line sends these records to stderr (``-q`` keeps only warnings and errors, ``-v`` adds the
code generator's stage times). From Python, a script shows them with ``logging.basicConfig(level="INFO")``.

The interval can be set with the environment variable ``MYOFORGE_PROGRESS_INTERVAL`` (seconds; 0 logs
every update, which is what the tests use).
"""

from __future__ import annotations

import logging
import os
import sys
import time

log = logging.getLogger("myoforge.progress")

LOG_INTERVAL_S = 30.0
"""Seconds between two progress records when the output is not a terminal."""


def _interval() -> float:
    raw = os.environ.get("MYOFORGE_PROGRESS_INTERVAL")
    if raw is None:
        return LOG_INTERVAL_S
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"MYOFORGE_PROGRESS_INTERVAL={raw!r}: expected a number of seconds") from None
    if not value >= 0:
        raise ValueError(f"MYOFORGE_PROGRESS_INTERVAL={raw!r}: expected a number of seconds >= 0")
    return value


def duration_text(seconds: float) -> str:
    """``"42 s"``, ``"3 min 10 s"``, ``"2 h 5 min"``."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


class Progress:
    """Progress of one long run, from 0 to ``total`` (in ``unit``: "ms", "steps", a model's time unit).

    ``update(position, note)`` sets the absolute position (and an optional note, e.g. the phase);
    ``close()`` ends the bar or writes the last record. A disabled reporter (``enabled=False``) does
    nothing, so callers need no branch of their own. Use as a context manager to close it on errors too."""

    def __init__(self, label: str, total: float, unit: str = "", *, enabled: bool = True, start: float = 0.0,
                 terminal: bool | None = None, interval: float | None = None):
        self.label, self.total, self.unit = label, float(total), unit
        self.enabled = bool(enabled)
        self.position, self.note = float(start), ""
        self._start_position = float(start)
        self._t0 = time.monotonic()
        self._last_log = None
        self._logged = False
        self._bar = None
        self._closed = False
        if not self.enabled:
            return
        self.terminal = sys.stderr.isatty() if terminal is None else terminal
        self.interval = _interval() if interval is None else float(interval)
        if self.terminal:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, initial=self.position, desc=label, unit=unit or "it",
                             file=sys.stderr, leave=True, dynamic_ncols=True,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.4g}/{total:.4g} " + unit
                             + " [{elapsed}<{remaining}] {postfix}")
        self._last_log = self._t0 if self.interval > 0 else None

    # -- the run's side

    def update(self, position: float, note: str = "") -> None:
        if not self.enabled or self._closed:
            return
        self.position, self.note = float(position), note
        if self._bar is not None:
            self._bar.n = min(self.position, self.total)
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.refresh()
        else:
            self._log()

    def close(self, ok: bool = True) -> None:
        """End the report; ``ok=False`` (the run failed or was interrupted) says where it stopped."""
        if not self.enabled or self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self._logged:
            self._log(force=True, final="done" if ok else "stopped")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(ok=exc_type is None)
        return False

    # -- what a log line says

    def eta(self) -> float | None:
        """Seconds left at the mean rate so far (None before any progress)."""
        done = self.position - self._start_position
        if done <= 0 or self.total <= self.position:
            return None if done <= 0 else 0.0
        return (time.monotonic() - self._t0) * (self.total - self.position) / done

    def line(self, final: str | None = None) -> str:
        """The log record's text; ``final``: "done" or "stopped" for the last one."""
        elapsed = time.monotonic() - self._t0
        frac = self.position / self.total if self.total > 0 else 1.0
        unit = f" {self.unit}" if self.unit else ""
        text = f"{self.label}: {self.position:.6g} / {self.total:.6g}{unit} ({100 * frac:.0f} %)"
        if self.note:
            text += f", {self.note}"
        if final:
            return text + f", {final} after {duration_text(elapsed)}"
        text += f", {duration_text(elapsed)} elapsed"
        eta = self.eta()
        return text + (f", ETA {duration_text(eta)}" if eta is not None else ", ETA unknown")

    def _log(self, force: bool = False, final: str | None = None) -> None:
        now = time.monotonic()
        if not force and self._last_log is not None and now - self._last_log < self.interval:
            return
        self._last_log = now
        self._logged = True
        log.info("%s", self.line(final))
