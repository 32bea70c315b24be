"""Motor units: their sizes (thesis 4.3.2), fibre types, and territories (4.3.3).

Sizes.  The extracted eq. 4.10, ``Mu_i = Mu_1 + exp(ln(Mu_n/Mu_1) / ((MU-1) i))``, is garbled (it
is not 1 at i = 1 relative to Mu_1, and decreases with i).  The Enoka-type exponential it describes,
with the first and last units exactly Mu_1 and Mu_n, is

    Mu_i = Mu_1 * exp( ln(Mu_n / Mu_1) * (i - 1) / (MU - 1) ),   i = 1 .. MU.          (4.10, used)

Its exact sum is geometric, T = Mu_1 (R^(MU/(MU-1)) - 1) / (R^(1/(MU-1)) - 1) with R = Mu_n/Mu_1.
Eq. 4.11, ``Mu_1 = T ln R / (MU (R - exp(ln R / MU)))``, is *not* a rearrangement of that sum: it
is the integral int_1^MU a exp(i ln R / MU) di = T solved for a, i.e. a continuum approximation of a
shifted form a R^(i/MU) (whose own last-to-first ratio is R^((MU-1)/MU), not R).  So "rearranging
4.10 leads to 4.11" holds only in that approximate sense (docs/muscle.md shows the numbers: 23.8
against the exact 22.1 for 903 fibres, 10 units, ratio 10).  We use 4.11 as the thesis does: as the
starting value of the integer iteration (steps 1-6), whose result does not depend on it.

Two methods give integer sizes that sum exactly to the number of fibres:

* ``"thesis"``: steps 1-6 of 4.3.2 as written: iterate Mu_1 with Mu_n = R Mu_1, then Mu_n, round
  4.10, and put the remaining difference on Mu_n (step 6).  That last step can move Mu_n by many
  fibres (e.g. 134 instead of 140 for 556 fibres), so Mu_n / Mu_1 ends off the ratio, and for
  small totals it fails (an error says so);
* ``"balanced"`` (default): integer Mu_1, Mu_n = round(R Mu_1) (the ratio within half a fibre),
  and the units between them 4.10 scaled by one common factor c so the sum is exact
  (largest-remainder rounding), with the Mu_1 whose c is nearest 1.  Both of the thesis' stated
  criteria (exact total, ratio as close as possible) hold, and the difference is spread over the
  middle units by a fraction of a per cent instead of landing on the last one.  With too few
  fibres for the ratio it takes the largest ratio that fits.

Territories.  Eq. 4.13 as printed, d = R_Gauss * 100/3 * WTFN, makes the bin index's standard
deviation 100/3 * WTFN bins, so a larger WTFN spreads territories *further* from the weighting
centre.  Fig. 4.11's caption says the same; the list in 4.3.1 ("the larger this value, the more
likely the fibres are to be located near the specified weighting point") and the sentence after
4.13 say the opposite.  We implement the equation (WTFN = 1: 68 % of draws in the nearest third of
the bins) and take |d|; draws beyond the last bin or into an empty bin are redrawn.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def exponential_sizes(mu1: float, mun: float, n_units: int) -> np.ndarray:
    """Eq. 4.10 (as used): real sizes from Mu_1 to Mu_n."""
    if n_units == 1:
        return np.array([float(mu1)])
    i = np.arange(1, n_units + 1)
    return mu1 * np.exp(np.log(mun / mu1) * (i - 1) / (n_units - 1))


def eq_4_11(total: int, n_units: int, ratio: float) -> float:
    """Eq. 4.11: the thesis' starting value of Mu_1 (at MU_ratio = 1 its limit, T / (MU - 1))."""
    if ratio == 1.0 or n_units == 1:
        return total / max(n_units - 1, 1)
    return total * math.log(ratio) / (n_units * (ratio - math.exp(math.log(ratio) / n_units)))


def geometric_mu1(total: int, n_units: int, ratio: float) -> float:
    """Mu_1 for which the exact sum of eq. 4.10 (real sizes) is ``total``."""
    if n_units == 1:
        return float(total)
    r = ratio ** (1.0 / (n_units - 1))
    return total * (r - 1.0) / (r ** n_units - 1.0) if r != 1.0 else total / n_units


def _rounded(mu1, mun, n_units):
    """Rounded eq. 4.10 between integer Mu_1 and Mu_n, vectorised over arrays of (mu1, mun)."""
    mu1 = np.asarray(mu1, dtype=float)[..., None]
    mun = np.asarray(mun, dtype=float)[..., None]
    i = np.arange(1, n_units + 1)
    frac = (i - 1) / max(n_units - 1, 1)
    return np.rint(mu1 * np.exp(np.log(mun / mu1) * frac)).astype(np.int64)


def _finish(sizes, total):
    sizes = sizes.copy()
    sizes[-1] += total - sizes.sum()                      # step 6
    return sizes


def motor_unit_sizes(total: int, n_units: int, ratio: float, method: str = "balanced") -> np.ndarray:
    """Fibres per motor unit (smallest first), summing exactly to ``total``; see the module text."""
    total, n_units = int(total), int(n_units)
    if n_units < 1:
        raise ValueError(f"number of motor units must be >= 1, got {n_units}")
    if total < n_units:
        raise ValueError(f"{n_units} motor units need at least {n_units} fibres; the mesh has {total}")
    if not ratio >= 1:
        raise ValueError(f"MU_ratio must be >= 1, got {ratio!r}")
    if n_units == 1:
        return np.array([total], dtype=np.int64)
    if method == "thesis":
        return _thesis_iteration(total, n_units, ratio)
    if method != "balanced":
        raise ValueError(f"method must be 'balanced' or 'thesis', got {method!r}")
    return _balanced(total, n_units, ratio)


def _largest_remainder(values, total):
    """Integers summing to ``total`` closest to ``values`` (whose sum is ``total``)."""
    ints = np.floor(values).astype(np.int64)
    short = int(total - ints.sum())
    if short > 0:
        ints[np.argsort(-(values - ints), kind="stable")[:short]] += 1
    return ints


def _balanced(total, n_units, ratio):
    """Integer Mu_1, Mu_n = round(R Mu_1), the units between them eq. 4.10 scaled by one factor c so
    the sum is exact (largest-remainder rounding); the Mu_1 whose c is nearest 1.  Where no Mu_1
    admits Mu_n = round(R Mu_1) (too few fibres), the largest achievable ratio."""
    est = geometric_mu1(total, n_units, ratio)

    def candidate(mu1, mun):
        if n_units == 2:
            return (np.array([mu1, mun]), 1.0) if mu1 + mun == total else None
        exact = exponential_sizes(mu1, mun, n_units)[1:-1]
        rest = total - mu1 - mun
        if rest < (n_units - 2) * mu1 or rest > (n_units - 2) * mun:
            return None
        c = rest / exact.sum()
        sizes = np.r_[mu1, _largest_remainder(exact * c, rest), mun]
        return (sizes, c) if np.all(np.diff(sizes) >= 0) else None

    def ratio_error(mu1, mun):
        err = abs(mun - ratio * mu1)
        return 0.0 if err <= 0.5 else err                # within rounding, the shape decides

    best = None
    for mu1 in range(1, total // n_units + 1):
        mun = total - mu1 if n_units == 2 else max(mu1, int(round(ratio * mu1)))
        got = candidate(mu1, mun)
        if got is not None:
            key = (ratio_error(mu1, mun), abs(got[1] - 1.0), abs(mu1 - est))
            if best is None or key < best[0]:
                best = (key, got[0])
    if best is None or best[0][0] > 0.5:
        # too few fibres (or a ratio the integers cannot meet): for each Mu_1 the Mu_n nearest R Mu_1
        # that fits, searched outward while it can still beat the best so far
        for mu1 in range(1, total // n_units + 1):
            centre = int(round(ratio * mu1))
            for k in range(0, total + 1):
                if best is not None and k > best[0][0] + 1:
                    break
                hit = None
                for mun in (centre - k, centre + k) if k else (centre,):
                    if mu1 <= mun <= total:
                        got = candidate(mu1, mun)
                        if got is not None:
                            key = (ratio_error(mu1, mun), abs(got[1] - 1.0), abs(mu1 - est))
                            if best is None or key < best[0]:
                                best = (key, got[0])
                            hit = True
                if hit:
                    break
    if best is None:
        raise ValueError(f"no distribution of {total} fibres into {n_units} growing motor units")
    return best[1].astype(np.int64)


def _thesis_iteration(total, n_units, ratio):
    """Steps 1-6 of 4.3.2."""
    def diff(mu1, mun):
        return total - int(_rounded(mu1, mun, n_units).sum())

    mu1 = max(1, int(round(eq_4_11(total, n_units, ratio))))
    seen = {}
    while mu1 not in seen:                                   # steps 1-4
        seen[mu1] = abs(diff(mu1, ratio * mu1))
        d = diff(mu1, ratio * mu1)
        if d == 0:
            break
        mu1 = max(1, mu1 + (1 if d > 0 else -1))
    mu1 = min(seen, key=lambda m: (seen[m], m))
    mun = max(mu1, int(round(ratio * mu1)))
    seen = {}
    while mun not in seen:                                   # step 5
        d = diff(mu1, mun)
        seen[mun] = abs(d)
        if d == 0:
            break
        mun = max(mu1, mun + (1 if d > 0 else -1))
    mun = min(seen, key=lambda m: (seen[m], m))
    sizes = _finish(_rounded(mu1, mun, n_units), total)      # step 6
    if sizes[-1] < sizes[-2] or sizes[0] < 1:
        raise ValueError(f"the thesis' iteration (4.3.2 steps 1-6) gives no valid distribution of {total} fibres "
                         f"into {n_units} units at MU_ratio {ratio:g} (step 6 leaves the last unit at {sizes[-1]}); "
                         f"use method 'balanced'")
    return sizes


def slow_unit_count(sizes, slow_percent: float) -> int:
    """Number of the smallest units that are slow: cumulative fibres closest to the percentage."""
    if not 0 <= slow_percent <= 100:
        raise ValueError(f"slow percentage must lie in [0, 100], got {slow_percent!r}")
    cum = np.r_[0, np.cumsum(sizes)]
    target = slow_percent / 100.0 * cum[-1]
    return int(np.argmin(np.abs(cum - target)))


@dataclass
class Weighting:
    """Location weighting of one fibre type's territories (4.3.1): ``percent`` of that type's
    fibres (by whole motor units) get a Gaussian-weighted territory centre near ``centre`` [mm]."""

    percent: float = 0.0
    centre: np.ndarray | None = None
    wtfn: float = 1.0
    bins: int = 100

    def check(self, label):
        if not 0 <= self.percent <= 100:
            raise ValueError(f"{label}: percent must lie in [0, 100], got {self.percent!r}")
        if self.percent > 0:
            if self.centre is None or np.shape(self.centre) != (3,):
                raise ValueError(f"{label}: a weighting needs a centre (three coordinates)")
            if not self.wtfn > 0:
                raise ValueError(f"{label}: WTFN must be > 0, got {self.wtfn!r}")
        if int(self.bins) < 1:
            raise ValueError(f"{label}: bins must be >= 1")


@dataclass
class MotorUnits:
    """Motor units 1..MU (index 0..MU-1, smallest first) and the fibre assignment."""

    sizes: np.ndarray
    slow: np.ndarray                # bool per unit
    fibre_unit: np.ndarray          # unit index per fibre
    centre: np.ndarray              # (MU, 3) territory centres
    centre_fibre: np.ndarray        # the fibre whose centre is the territory centre
    radius_nominal: np.ndarray      # eq. 4.15
    radius: np.ndarray              # after the 5 % growth steps
    growth_steps: np.ndarray
    weighted: np.ndarray            # bool: centre drawn by the Gaussian bin scheme
    density: float
    seed: int | None
    stats: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.sizes)

    def fibres_of(self, unit: int) -> np.ndarray:
        return np.nonzero(self.fibre_unit == unit)[0]

    def actual_density(self) -> np.ndarray:
        """Fibres per mm^2 of each territory's final circle (Mu_i / (pi R_i^2))."""
        return self.sizes / (np.pi * self.radius ** 2)

    def table(self) -> str:
        rows = ["| unit | type | fibres | weighted | R nominal mm | R final mm | 5 % steps | density /mm^2 |",
                "|---|---|---|---|---|---|---|---|"]
        dens = self.actual_density()
        for i in range(len(self)):
            rows.append(f"| {i + 1} | {'slow' if self.slow[i] else 'fast'} | {self.sizes[i]} | "
                        f"{'yes' if self.weighted[i] else 'no'} | {self.radius_nominal[i]:.2f} | "
                        f"{self.radius[i]:.2f} | {self.growth_steps[i]} | {dens[i]:.4f} |")
        return "\n".join(rows)


def _weighted_units(sizes, members, percent, rng):
    """Units of one type that are weighted: a random order, taken while the weighted fibres get
    closer to ``percent`` of the type's fibres."""
    if percent <= 0 or not len(members):
        return np.zeros(0, dtype=np.int64)
    order = rng.permutation(members)
    cum = np.r_[0, np.cumsum(sizes[order])]
    k = int(np.argmin(np.abs(cum - percent / 100.0 * cum[-1])))
    return np.sort(order[:k])


def _distance_bins(dist, nb):
    """Eq. 4.12's distances into ``nb`` equal bins between their minimum and maximum."""
    lo, hi = float(dist.min()), float(dist.max())
    width = (hi - lo) / nb if hi > lo else 1.0
    return np.minimum(((dist - lo) / width).astype(np.int64), nb - 1)


def _draw_weighted_centre(bins, w: Weighting, rng):
    """Eqs. 4.13-4.14: draw a bin index |N(0,1)| * bins/3 * WTFN, then a fibre centre uniformly in
    that bin (redraw if past the last bin or empty); ``bins`` from :func:`_distance_bins`."""
    nb = int(w.bins)
    for _ in range(10000):
        d = abs(rng.standard_normal()) * nb / 3.0 * w.wtfn
        k = int(d)
        if k >= nb:
            continue
        members = np.nonzero(bins == k)[0]
        if len(members):
            return int(members[int(rng.random() * len(members)) % len(members)])
    raise RuntimeError("could not draw a weighted territory centre (no fibre centre in the drawn bins)")


def assign_motor_units(centres, sizes, n_slow: int, density: float, slow_weighting: Weighting | None = None,
                       fast_weighting: Weighting | None = None, seed: int | None = 0) -> MotorUnits:
    """Territories and fibre assignment (4.3.3), units in order 1..MU (smallest first, so the
    largest unit, last, takes the rest).  ``centres``: (F, 3) fibre centre points [mm];
    ``density``: rho_MUT [fibres/mm^2]; ``seed``: of numpy's default generator (reproducible)."""
    centres = np.asarray(centres, dtype=float)
    sizes = np.asarray(sizes, dtype=np.int64)
    nf, nu = len(centres), len(sizes)
    if sizes.sum() != nf:
        raise ValueError(f"motor-unit sizes sum to {sizes.sum()}, but there are {nf} fibres")
    if not density > 0:
        raise ValueError(f"territory density must be > 0 fibres/mm^2, got {density!r}")
    slow_weighting = slow_weighting or Weighting()
    fast_weighting = fast_weighting or Weighting()
    slow_weighting.check("slow weighting")
    fast_weighting.check("fast weighting")
    rng = np.random.default_rng(seed)
    slow = np.arange(nu) < n_slow
    weighted = np.zeros(nu, dtype=bool)
    which = {}
    for is_slow, w in ((True, slow_weighting), (False, fast_weighting)):
        members = np.nonzero(slow == is_slow)[0]
        chosen = _weighted_units(sizes, members, w.percent, rng)
        weighted[chosen] = True
        for u in chosen:
            which[int(u)] = w
    bins = {id(w): _distance_bins(np.linalg.norm(centres - np.asarray(w.centre, dtype=float), axis=1), int(w.bins))
            for w in (slow_weighting, fast_weighting) if w.percent > 0}               # eq. 4.12
    fibre_unit = -np.ones(nf, dtype=np.int64)
    free = np.ones(nf, dtype=bool)
    centre_fibre = np.zeros(nu, dtype=np.int64)
    r_nom = np.sqrt(sizes / (density * np.pi))            # eq. 4.15
    radius = r_nom.copy()
    steps = np.zeros(nu, dtype=np.int64)
    for u in range(nu):
        if weighted[u]:
            c = _draw_weighted_centre(bins[id(which[u])], which[u], rng)
        else:
            c = int(rng.integers(nf))
        centre_fibre[u] = c
        free_idx = np.nonzero(free)[0]
        d = np.linalg.norm(centres[free_idx] - centres[c], axis=1)
        R = r_nom[u]
        while np.count_nonzero(d <= R) < sizes[u]:
            R *= 1.05
            steps[u] += 1
        pool = free_idx[d <= R]
        pick = rng.choice(pool, size=int(sizes[u]), replace=False)
        fibre_unit[pick] = u
        free[pick] = False
        radius[u] = R
    return MotorUnits(sizes, slow, fibre_unit, centres[centre_fibre], centre_fibre, r_nom, radius, steps,
                      weighted, float(density), seed)
