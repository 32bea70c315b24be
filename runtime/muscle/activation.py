"""Activation of the motor-unit pool (thesis 4.5): physiological recruitment and rate coding, or FES.

Physiological recruitment follows Fuglevand, Winter & Patla 1993 as the
thesis adapts it:

* thresholds, eq. 4.17: ``RTE_i = exp(ln(RR)/n * i)``, i = 1..n, so RTE_1 =
  RR^(1/n) and RTE_n = RR;
* normalisation, eq. 4.22: every threshold is divided by
  ``E_max = (PFR_n - MFR_n)/G_e + RR``, the drive at which the last unit
  reaches its peak rate; E(t) is then a number in [0, 1] (above 1 nothing
  changes) and, "from this point on", RTE_i means the normalised value;
* rate coding, eq. 4.18 (which writes "ISI" but means a *rate*, in Hz):
  ``rate_i = G_e (E E_max - RTE_i E_max) + MFR_i`` for ``E >= RTE_i``, with
  a minimum firing rate ``MFR_i`` that may vary linearly from ``MFR_1`` to
  ``MFR_n`` over the pool (the thesis allows it; Fuglevand: uniform), capped
  at the peak rate, eq. 4.19: ``PFR_i = PFR_1 - PFRD RTE_i/RTE_n``;
* firing times, eqs. 4.20-4.21, with ``ISI_i = 1000/rate_i`` ms and ``Z``
  standard normal: the first spike after recruitment at
  ``t_r + ISI (0.5 + CV Z)``, each next one ``ISI (1 + CV Z)`` after the last.
  A factor below 0.1 (Z < -4.5 at CV 0.2, once in 3e5 intervals) is clipped
  to 0.1, so a spike never precedes the last one.

Defaults are Fuglevand 1993's: RR 30, G_e 1 (Hz per unit of drive), MFR 8 Hz,
PFR_1 35 Hz, PFRD 10 Hz, CV 0.2.  The thesis names the same quantities and
gives no other values.

Beyond the thesis, **trains keep their history**: the next spike follows from
the last (the thesis restarted every T_phys interval at eq. 4.20, which is why
it could not go below T_phys = 100 ms without breaking a 10 Hz train).  Each
unit draws from its own random stream (``numpy`` ``SeedSequence(seed).spawn``),
so a unit's train does not depend on how the run is cut into intervals, nor
on the other units.  :meth:`FiringTrains.state` / ``from_state`` carry the
streams across a checkpoint.

FES (inverse recruitment, eq. 4.23): a unit is recruited when
``E >= RTE_inv_i = 1 - RTE_i`` (the largest units first), and every recruited
unit fires at each pulse of the stimulator, ``1/frequency`` apart
(synchronously; no rate coding, no jitter).

The drive E(t) (and, for FES, the stimulation frequency) comes from a
:class:`Drive`: the thesis' step function (:class:`StepRamp`), a continuous
ramp, a table of (time, E, frequency) rows as in Tables 5.3-5.4, or a
constant (5.3.4).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MIN_INTERVAL_FACTOR = 0.1


# -- the drive ---------------------------------------------------------------------------------------

class Drive:
    """The excitatory drive E(t) (normalised, 0..1) and the stimulation frequency (Hz, FES only)."""

    def E(self, t: float) -> float:
        raise NotImplementedError

    def frequency(self, t: float) -> float:
        raise ValueError("this drive has no stimulation frequency (FES needs a table with a frequency column, "
                         "or a frequency)")

    def describe(self) -> dict:
        return {"kind": type(self).__name__}


@dataclass
class ConstantDrive(Drive):
    value: float
    hz: float | None = None

    def E(self, t):
        return self.value

    def frequency(self, t):
        if self.hz is None:
            return super().frequency(t)
        return self.hz

    def describe(self):
        return {"kind": "constant", "E": self.value, "frequency": self.hz}


@dataclass
class Ramp(Drive):
    """E rises linearly from ``start_value`` at ``t_start`` to ``end_value`` at ``t_end`` (ms), constant outside."""

    start_value: float
    end_value: float
    t_start: float
    t_end: float
    hz: float | None = None

    def E(self, t):
        if t <= self.t_start:
            return self.start_value
        if t >= self.t_end:
            return self.end_value
        s = (t - self.t_start) / (self.t_end - self.t_start)
        return self.start_value + s * (self.end_value - self.start_value)

    def frequency(self, t):
        if self.hz is None:
            return super().frequency(t)
        return self.hz

    def describe(self):
        return {"kind": "ramp", "from": self.start_value, "to": self.end_value, "t_start": self.t_start,
                "t_end": self.t_end, "frequency": self.hz}


@dataclass
class StepRamp(Drive):
    """The thesis' step approximation of a ramp (Fig. 5.1): E held constant on each interval of
    ``interval`` ms, at the ramp's value at the interval's midpoint (the step function nearest the line)."""

    ramp: Ramp
    interval: float

    def E(self, t):
        k = math.floor((t - self.ramp.t_start) / self.interval + 1e-9)
        return self.ramp.E(self.ramp.t_start + (k + 0.5) * self.interval)

    def frequency(self, t):
        return self.ramp.frequency(t)

    def describe(self):
        return {"kind": "step_ramp", "interval": self.interval, **{k: v for k, v in self.ramp.describe().items()
                                                                   if k != "kind"}}


@dataclass
class TableDrive(Drive):
    """Rows of (time ms, E, frequency Hz): each row holds from its time to the next (Tables 5.3, 5.4)."""

    times: np.ndarray
    values: np.ndarray
    hz: np.ndarray | None = None

    def __post_init__(self):
        self.times = np.asarray(self.times, dtype=float)
        self.values = np.asarray(self.values, dtype=float)
        if self.hz is not None:
            self.hz = np.asarray(self.hz, dtype=float)
        if len(self.times) == 0 or np.any(np.diff(self.times) <= 0):
            raise ValueError("a drive table needs rows with increasing times")

    def _row(self, t):
        return max(int(np.searchsorted(self.times, t, side="right")) - 1, 0)

    def E(self, t):
        return float(self.values[self._row(t)])

    def frequency(self, t):
        if self.hz is None:
            return super().frequency(t)
        return float(self.hz[self._row(t)])

    def describe(self):
        return {"kind": "table", "rows": [[float(a), float(b)] + ([float(self.hz[i])] if self.hz is not None else [])
                                          for i, (a, b) in enumerate(zip(self.times, self.values))]}


@dataclass
class ClosedLoopDrive(Drive):
    """E(t) from a PI controller on a target force (step 5 of thesis 5.1: "comparison with F_in").

    E is held constant over each interval; at the interval's end the run reports the force it
    measured (:meth:`update`), and the next interval's drive is
    ``E = clip(E_start + Kp e + Ki sum(e dt), 0, 1)`` with ``e = target(t) - F`` in newtons and dt in
    seconds.  ``target`` is a :class:`Drive`-like callable of time (ms) giving newtons; the integral is
    not wound up while E is clipped (conditional integration)."""

    target: object
    Kp: float = 0.01          # 1/N
    Ki: float = 0.1           # 1/(N s)
    E_start: float = 0.0
    value: float = None
    integral: float = 0.0
    history: list = field(default_factory=list)  # (t ms, measured N, target N, next E)

    def __post_init__(self):
        if self.value is None:
            self.value = self.E_start

    def E(self, t):
        return self.value

    def update(self, t: float, force: float, dt: float) -> float:
        goal = float(self.target(t))
        e = goal - float(force)
        trial = self.integral + e * dt / 1000.0
        raw = self.E_start + self.Kp * e + self.Ki * trial
        new = min(max(raw, 0.0), 1.0)
        if new == raw:  # conditional integration: no wind-up at the limits
            self.integral = trial
        self.value = new
        self.history.append((float(t), float(force), goal, new))
        return new

    def state(self) -> dict:
        return {"value": self.value, "integral": self.integral, "history": self.history}

    def restore(self, state: dict) -> None:
        self.value, self.integral = float(state["value"]), float(state["integral"])
        self.history = [tuple(h) for h in state["history"]]

    def describe(self):
        return {"kind": "closed_loop", "Kp": self.Kp, "Ki": self.Ki, "E_start": self.E_start,
                "target": getattr(self.target, "describe", lambda: {"kind": "callable"})()}


@dataclass
class TargetTable:
    """A target force (N) linear between (time ms, force N) points, constant outside."""

    times: np.ndarray
    forces: np.ndarray

    def __call__(self, t):
        return float(np.interp(t, self.times, self.forces))

    def describe(self):
        return {"kind": "table", "rows": [[float(a), float(b)] for a, b in zip(self.times, self.forces)]}


# -- the recruitment model ----------------------------------------------------------------------------

@dataclass
class Recruitment:
    """Fuglevand 1993 recruitment and rate coding of ``n`` units (thesis eqs. 4.17-4.22), normalised."""

    n: int
    RR: float = 30.0          # range of recruitment thresholds (Fuglevand 1993)
    Ge: float = 1.0           # gain, Hz per unit of (unnormalised) drive
    MFR_first: float = 8.0    # minimum firing rate of unit 1, Hz
    MFR_last: float = 8.0     # ... of unit n (linear in between; Fuglevand: uniform)
    PFR_first: float = 35.0   # peak firing rate of unit 1, Hz
    PFRD: float = 10.0        # peak firing rate difference, Hz
    CV: float = 0.2           # coefficient of variation of the inter-spike intervals

    def __post_init__(self):
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"the number of motor units must be a positive integer, got {self.n!r}")
        for name in ("RR", "Ge", "MFR_first", "MFR_last", "PFR_first"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.PFRD) and 0 <= self.PFRD < self.PFR_first):
            raise ValueError(f"PFRD must lie in [0, PFR_first), got {self.PFRD!r}")
        if not (math.isfinite(self.CV) and 0 <= self.CV < 1):
            raise ValueError(f"CV must lie in [0, 1), got {self.CV!r}")
        if self.RR < 1:
            raise ValueError(f"RR must be >= 1 (RTE_n / RTE_1), got {self.RR!r}")
        if np.any(self.mfr > self.pfr):
            raise ValueError("a unit's minimum firing rate exceeds its peak rate (MFR > PFR_first - PFRD RTE_i/RTE_n)")

    @property
    def rte_raw(self) -> np.ndarray:
        """Eq. 4.17, not normalised: exp(ln(RR)/n * i), i = 1..n."""
        i = np.arange(1, self.n + 1)
        return np.exp(np.log(self.RR) / self.n * i)

    @property
    def pfr(self) -> np.ndarray:
        """Eq. 4.19: PFR_1 - PFRD RTE_i / RTE_n (Hz)."""
        r = self.rte_raw
        return self.PFR_first - self.PFRD * r / r[-1]

    @property
    def mfr(self) -> np.ndarray:
        return np.linspace(self.MFR_first, self.MFR_last, self.n) if self.n > 1 else np.array([self.MFR_first])

    @property
    def E_max(self) -> float:
        """Eq. 4.22: the drive at which unit n reaches its peak rate, (PFR_n - MFR_n)/G_e + RR."""
        return float((self.pfr[-1] - self.mfr[-1]) / self.Ge + self.RR)

    @property
    def thresholds(self) -> np.ndarray:
        """Normalised recruitment thresholds RTE_i / E_max."""
        return self.rte_raw / self.E_max

    def rates(self, E: float) -> np.ndarray:
        """Firing rate (Hz) of every unit at normalised drive ``E`` (0 below its threshold), eqs. 4.18-4.19."""
        rte = self.thresholds
        r = self.Ge * (E - rte) * self.E_max + self.mfr
        return np.where(E >= rte, np.minimum(r, self.pfr), 0.0)


# -- firing trains with history -----------------------------------------------------------------------

@dataclass
class FiringTrains:
    """The spike trains of the pool, generated interval by interval with history (see the module docstring).

    ``mode`` "physiological" (Fuglevand rate coding) or "fes" (inverse recruitment, synchronous pulses)."""

    recruitment: Recruitment
    drive: Drive
    mode: str = "physiological"
    seed: int = 0
    tick: float = 1.0                 # ms: how often a non-firing unit's recruitment is checked
    next_spike: np.ndarray = None     # per unit: the pending spike (NaN: none)
    next_pulse: float = 0.0           # FES: the stimulator's next pulse
    spikes: list = field(default_factory=list)  # per unit: every spike so far (ms)
    _rngs: list = None

    def __post_init__(self):
        if self.mode not in ("physiological", "fes"):
            raise ValueError(f"mode must be 'physiological' or 'fes', got {self.mode!r}")
        n = self.recruitment.n
        if self.next_spike is None:
            self.next_spike = np.full(n, np.nan)
        if not self.spikes:
            self.spikes = [[] for _ in range(n)]
        if self._rngs is None:
            self._rngs = [np.random.Generator(np.random.PCG64(s))
                          for s in np.random.SeedSequence(self.seed).spawn(n)]

    @property
    def thresholds(self) -> np.ndarray:
        rte = self.recruitment.thresholds
        return 1.0 - rte if self.mode == "fes" else rte

    def advance(self, t0: float, t1: float) -> list:
        """The spikes of every unit in [t0, t1) (a list of arrays, ms), appended to ``spikes``."""
        out = self._advance_fes(t0, t1) if self.mode == "fes" else self._advance_physiological(t0, t1)
        for i, s in enumerate(out):
            self.spikes[i].extend(float(x) for x in s)
        return [np.asarray(s, dtype=float) for s in out]

    def _interval(self, i, E, first):
        rate = self.recruitment.rates(E)[i]
        isi = 1000.0 / rate
        z = self._rngs[i].standard_normal()
        factor = (0.5 if first else 1.0) + self.recruitment.CV * z
        return isi * max(factor, MIN_INTERVAL_FACTOR if not first else 0.5 * MIN_INTERVAL_FACTOR)

    def _advance_physiological(self, t0, t1):
        rte = self.thresholds
        out = [[] for _ in range(self.recruitment.n)]
        for i in range(self.recruitment.n):
            t = t0
            while t < t1:
                pending = self.next_spike[i]
                if np.isnan(pending):
                    # not firing: recruited at the first tick (on the global tick grid) where E >= RTE_i
                    k = math.ceil(t / self.tick - 1e-9)
                    tr = k * self.tick
                    while tr < t1 and self.drive.E(tr) < rte[i]:
                        tr += self.tick
                    if tr >= t1:
                        break
                    self.next_spike[i] = tr + self._interval(i, self.drive.E(tr), first=True)
                    t = tr
                    continue
                if pending >= t1:
                    break
                E = self.drive.E(pending)
                if E < rte[i]:  # de-recruited before the spike: the train stops
                    self.next_spike[i] = np.nan
                    t = pending
                    continue
                out[i].append(pending)
                self.next_spike[i] = pending + self._interval(i, E, first=False)
                t = pending
        return out

    def _advance_fes(self, t0, t1):
        rte = self.thresholds
        out = [[] for _ in range(self.recruitment.n)]
        tp = self.next_pulse  # intervals are contiguous: the stimulator's next pulse is never before t0
        while tp < t1:
            E = self.drive.E(tp)
            for i in np.flatnonzero(E >= rte):
                out[i].append(tp)
            f = self.drive.frequency(tp)
            if not (math.isfinite(f) and f > 0):
                raise ValueError(f"the stimulation frequency at t = {tp:g} ms must be positive, got {f!r}")
            tp = tp + 1000.0 / f
        self.next_pulse = tp
        return out

    # -- checkpoints --------------------------------------------------------------------------------
    def state(self) -> dict:
        """JSON-able state: pending spikes, the stimulator, every unit's random stream, the spikes so far,
        and the drive's own state (a closed-loop controller's)."""
        return {"next_spike": [None if np.isnan(v) else float(v) for v in self.next_spike],
                "next_pulse": self.next_pulse, "spikes": self.spikes,
                "rngs": [g.bit_generator.state for g in self._rngs],
                "drive": self.drive.state() if hasattr(self.drive, "state") else None}

    def restore(self, state: dict) -> None:
        self.next_spike = np.array([np.nan if v is None else v for v in state["next_spike"]], dtype=float)
        self.next_pulse = float(state["next_pulse"])
        self.spikes = [list(s) for s in state["spikes"]]
        for g, s in zip(self._rngs, state["rngs"]):
            g.bit_generator.state = s
        if state.get("drive") is not None and hasattr(self.drive, "restore"):
            self.drive.restore(state["drive"])
