"""Stimulus protocols: what drives a kernel's input variables over time.

Every protocol gives ``value(t)`` and ``edges(t0, t1)``, the times in
``(t0, t1)`` where it may jump.  The integrators stop and restart at every
edge, and evaluate a protocol strictly inside each segment, so no step ever
straddles a pulse (and a pulse shorter than any step is still seen).
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np


MAX_EDGES = 1_000_000  # integrator restarts one protocol may ask for


def _finite(**values):
    for name, v in values.items():
        if not np.isfinite(float(v)):
            raise ValueError(f"the protocol's {name} must be finite, got {v!r}")


class Protocol:
    """Base class.  ``piecewise_constant`` protocols are constant between edges."""

    piecewise_constant = True

    def value(self, t: float) -> float:
        raise NotImplementedError

    def values(self, t) -> np.ndarray:
        """``value`` at each of the times ``t`` (an array)."""
        return np.array([self.value(float(x)) for x in np.asarray(t, dtype=float)])

    def edges(self, t0: float, t1: float) -> list[float]:
        return []


@dataclass
class Constant(Protocol):
    """A constant input."""

    amplitude: float = 0.0

    def value(self, t):
        return self.amplitude

    def values(self, t):
        return np.full(np.shape(t), float(self.amplitude))


@dataclass
class PulseTimes(Protocol):
    """Rectangular pulses of ``amplitude`` and ``width`` starting at the given times."""

    times: Sequence[float]
    amplitude: float
    width: float
    baseline: float = 0.0

    def __post_init__(self):
        self.times = np.sort(np.asarray(self.times, dtype=float))
        _finite(amplitude=self.amplitude, width=self.width, baseline=self.baseline)
        if len(self.times) == 0:
            raise ValueError("give at least one pulse time")
        if not np.all(np.isfinite(self.times)):
            raise ValueError(f"pulse times must be finite, got {self.times[~np.isfinite(self.times)][0]!r}")
        if len(self.times) > MAX_EDGES // 2:
            raise ValueError(f"{len(self.times)} pulses: more than {MAX_EDGES // 2}, each an integrator restart")
        if self.width <= 0:
            raise ValueError(f"pulse width must be positive, got {self.width}")
        if len(self.times) > 1 and np.min(np.diff(self.times)) < self.width:
            raise ValueError("pulses overlap: the spacing of pulse times is less than the width")

    def value(self, t):
        k = bisect.bisect_right(self.times, t) - 1
        if k >= 0 and t < self.times[k] + self.width:
            return self.amplitude
        return self.baseline

    def values(self, t):
        t = np.asarray(t, dtype=float)
        k = np.searchsorted(self.times, t, side="right") - 1
        on = (k >= 0) & (t < self.times[np.maximum(k, 0)] + self.width) if len(self.times) else np.zeros(t.shape, bool)
        return np.where(on, float(self.amplitude), float(self.baseline))

    def edges(self, t0, t1):
        e = np.concatenate([self.times, self.times + self.width])
        return sorted(float(x) for x in e if t0 < x < t1)


def PulseTrain(amplitude: float, width: float, period: float, start: float = 0.0,
               count: int | None = None, stop: float | None = None, baseline: float = 0.0) -> PulseTimes:
    """``count`` pulses (or until ``stop``) every ``period`` from ``start``."""
    if not period > 0:
        raise ValueError(f"period must be positive, got {period}")
    if count is None:
        if stop is None:
            raise ValueError("give count or stop")
        count = int(np.floor((stop - start) / period + 1e-9)) + 1
    if count > MAX_EDGES // 2:
        raise ValueError(f"{count} pulses: more than {MAX_EDGES // 2}, each an integrator restart")
    times = start + period * np.arange(count)
    return PulseTimes(times, amplitude, width, baseline)


@dataclass
class Function(Protocol):
    """A user callable ``f(t)``; ``breakpoints`` are its discontinuities, if any."""

    func: Callable[[float], float]
    breakpoints: Sequence[float] = field(default_factory=tuple)
    piecewise_constant = False

    def value(self, t):
        return float(self.func(t))

    def edges(self, t0, t1):
        return sorted(float(x) for x in self.breakpoints if t0 < x < t1)


@dataclass
class Builtin(Protocol):
    """The model's own equation for the input (e.g. its built-in stimulus).

    Breakpoints come from the generated kernel (piecewise conditions in time,
    found at codegen time).
    """

    kernel: object
    index: int
    parameters: np.ndarray | None = None
    piecewise_constant = False

    def __post_init__(self):
        self._u = np.empty(len(self.kernel.input_names))
        if self.parameters is None:
            self.parameters = self.kernel.module.default_parameters()

    def value(self, t):
        self.kernel.module.inputs_default(t, self.parameters, self._u)
        return float(self._u[self.index])

    def values(self, t):
        t = np.ascontiguousarray(t, dtype=float)
        return self.kernel.module.inputs_default_trajectory(t, self.parameters)[:, self.index].copy()

    def edges(self, t0, t1):
        return self.kernel.breakpoints(t0, t1, self.parameters, owner=self.index)


def parse_protocol(text: str) -> Protocol:
    """Parse a CLI protocol: ``builtin``, ``constant:A``, ``pulses:A,WIDTH,PERIOD[,START[,COUNT]]``
    or ``times:A,WIDTH,T1;T2;...``."""
    kind, _, rest = text.partition(":")
    try:
        if kind == "constant":
            return Constant(float(rest))
        if kind == "pulses":
            f = [float(x) for x in rest.split(",")]
            if len(f) < 3:
                raise ValueError
            start = f[3] if len(f) > 3 else 0.0
            if len(f) > 4:
                return PulseTrain(f[0], f[1], f[2], start, count=int(f[4]))
            return OpenPulseTrain(f[0], f[1], f[2], start)
        if kind == "times":
            a, w, times = rest.split(",", 2)
            return PulseTimes([float(x) for x in times.split(";") if x], float(a), float(w))
    except ValueError:
        pass
    raise ValueError(
        f"cannot parse protocol '{text}'; use builtin, constant:A, pulses:A,WIDTH,PERIOD[,START[,COUNT]] "
        "or times:A,WIDTH,T1;T2;..."
    )


class OpenPulseTrain(Protocol):
    """A pulse train without end (pulses every period from start)."""

    def __init__(self, amplitude, width, period, start):
        _finite(amplitude=amplitude, width=width, period=period, start=start)
        if period <= 0 or width <= 0 or width > period:
            raise ValueError(f"need 0 < width <= period, got width {width:g} and period {period:g}")
        self.amplitude, self.width, self.period, self.start = amplitude, width, period, start

    def value(self, t):
        if t < self.start:
            return 0.0
        phase = (t - self.start) % self.period
        return self.amplitude if phase < self.width else 0.0

    def values(self, t):
        t = np.asarray(t, dtype=float)
        phase = np.mod(t - self.start, self.period)
        return np.where((t >= self.start) & (phase < self.width), float(self.amplitude), 0.0)

    def edges(self, t0, t1):
        count = 2 * (t1 - max(t0, self.start)) / self.period
        if count > MAX_EDGES:
            raise ValueError(f"the pulse train (period {self.period:g}, width {self.width:g}) has {count:.3g} edges in "
                             f"[{t0:g}, {t1:g}], more than {MAX_EDGES}: each is an integrator restart; use a longer "
                             "period or a shorter span")
        k0 = max(0, int(np.floor((t0 - self.start) / self.period)))
        out = []
        k = k0
        while True:
            on = self.start + k * self.period
            if on >= t1:
                break
            for e in (on, on + self.width):
                if t0 < e < t1:
                    out.append(e)
            k += 1
        return out


def pulse_times(protocol: Protocol, t0: float, t1: float) -> tuple[np.ndarray, float]:
    """(start times, width) of the pulses of ``protocol`` in [t0, t1): the stretches between its edges where
    it is nonzero, joined where they touch.  For a fibre driven by a model's own stimulus protocol
    (``simulate-fibre --own-stimulus``); pulses of different widths are refused (a fibre's pulses share one)."""
    edges = sorted({float(t0), float(t1), *(e for e in protocol.edges(t0, t1) if t0 < e < t1)})
    on = [protocol.value(0.5 * (a + b)) != 0.0 for a, b in zip(edges[:-1], edges[1:])]
    starts, widths, k = [], [], 0
    while k < len(on):
        if not on[k]:
            k += 1
            continue
        j = k
        while j + 1 < len(on) and on[j + 1]:
            j += 1
        starts.append(edges[k])
        widths.append(edges[j + 1] - edges[k])
        k = j + 1
    if not starts:
        raise ValueError(f"the model's own stimulus is never on between t = {t0:g} and {t1:g}")
    full = widths[:-1] if edges[-1] == t1 and on[-1] and len(widths) > 1 else widths  # the last may be cut at t1
    if max(full) - min(full) > 1e-9 * max(full):
        raise ValueError(f"the model's own stimulus has pulses of different widths ({min(full):g} to {max(full):g}); "
                         "a fibre's pulses share one width: give the times with --firing-times instead")
    return np.array(starts), float(full[0])

