"""The muscle force trace: the thesis' analysis (5.2 "Data Analysis", 5.4) and the run folder's files.

* :func:`polyfit6`: the 6th-order least-squares polynomial of eq. 5.1 and the R^2 of eq. 5.2,
  ``R^2 = 1 - sum (Y - Yhat)^2 / (sum Y^2 - (sum Y)^2 / n)``; time is scaled to [0, 1] before the fit
  (the same polynomial, better conditioned).
* :func:`rms_difference`: eq. 5.5, the root mean square of the difference of two traces on the same
  times, after normalising each by its own maximum (so traces of different absolute size compare by
  shape, as the thesis' normalised traces do; ``normalise=False`` keeps newtons).
* :func:`write_force_csv` / :func:`read_force_csv`: ``time_ms, Fx_N, Fy_N, Fz_N, F_N`` (+ ``fibre_sum_N``).
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..io import atomic_write

COLUMNS = ("time_ms", "Fx_N", "Fy_N", "Fz_N", "F_N", "fibre_sum_N")


def polyfit6(t, y, order: int = 6):
    """(coefficients in scaled time s = (t - t0)/(t1 - t0), fitted values, R^2 of eq. 5.2)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if len(t) != len(y) or len(t) <= order:
        raise ValueError(f"a fit of order {order} needs more than {order} points of equal length")
    s = (t - t[0]) / (t[-1] - t[0]) if t[-1] > t[0] else np.zeros_like(t)
    coef = np.polynomial.polynomial.polyfit(s, y, order)
    fit = np.polynomial.polynomial.polyval(s, coef)
    denom = np.sum(y ** 2) - np.sum(y) ** 2 / len(y)
    r2 = 1.0 - np.sum((y - fit) ** 2) / denom if denom > 0 else float("nan")
    return coef, fit, float(r2)


def rms_difference(a, b, normalise: bool = True) -> float:
    """Eq. 5.5: sqrt(mean((a - b)^2)), each trace first divided by its maximum when ``normalise``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"the traces differ in length ({len(a)} and {len(b)}): compare runs on the same times")
    if normalise:
        if not (np.max(np.abs(a), initial=0.0) > 0 and np.max(np.abs(b), initial=0.0) > 0):
            raise ValueError("a trace is zero throughout: it has no maximum to normalise by")
        a = a / np.max(np.abs(a))
        b = b / np.max(np.abs(b))
    return float(np.sqrt(np.mean((a - b) ** 2)))


def write_force_csv(path, t, force, fibre_sum=None) -> Path:
    force = np.asarray(force, dtype=float)
    mag = np.linalg.norm(force, axis=1)
    cols = [np.asarray(t, float), force[:, 0], force[:, 1], force[:, 2], mag]
    header = list(COLUMNS[:5])
    if fibre_sum is not None:
        cols.append(np.asarray(fibre_sum, float))
        header.append(COLUMNS[5])
    data = np.column_stack(cols)

    def write(f):
        w = csv.writer(f)
        w.writerow(header)
        for row in data:
            w.writerow([repr(float(x)) for x in row])

    return atomic_write(path, write, text=True)


def read_force_csv(path) -> dict:
    """Columns of a force.csv by name (arrays), read row by row into floats (a 41 MB file no longer takes
    1.35 GB of Python lists).  Refused: a file that is not a regular file, non-numbers, non-finite values,
    and times that do not increase (naming the row)."""
    from ..io import regular_file

    path = regular_file(path, "force table")
    try:
        with open(path, newline="") as f:
            header = next(csv.reader([f.readline()]), [])
            if header[:5] != list(COLUMNS[:5]):
                raise ValueError(f"{path}: not a myoforge force.csv (expected the header {', '.join(COLUMNS[:5])})")
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an empty table: refused below
                data = np.loadtxt(f, delimiter=",", dtype=float, ndmin=2)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise ValueError(f"{path}: a value is not a number ({exc})") from None
    if data.size == 0:
        data = data.reshape(0, len(header))
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: {data.shape[1]} columns under a header of {len(header)}")
    bad = np.flatnonzero(~np.isfinite(data).all(axis=1))
    if bad.size:
        raise ValueError(f"{path}: row {bad[0] + 2} has a value that is not finite (NaN or inf)")
    back = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if back.size:
        raise ValueError(f"{path}: the times do not increase at row {back[0] + 3} "
                         f"({data[back[0], 0]:g} then {data[back[0] + 1, 0]:g} ms)")
    return {name: data[:, i] for i, name in enumerate(header)}


def plot_force(path, t, magnitude, spikes, slow, title: str = "") -> float:
    """Force trace with its 6th-order fit over a spike raster (as thesis Figs. 5.2-5.3); returns R^2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, fit, r2 = polyfit6(t, magnitude)
    fig, (ax, rax) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    ax.plot(t, magnitude, color="k", lw=1.2, label="muscle force |F| (distal face)")
    ax.plot(t, fit, color="tab:red", lw=1.0, ls="--", label=f"6th-order fit (eq. 5.1), R$^2$ = {r2:.4f}")
    ax.set_ylabel("force [N]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    for u, times in enumerate(spikes):
        colour = "tab:blue" if slow[u] else "tab:orange"
        rax.vlines(times, u + 0.6, u + 1.4, color=colour, lw=0.8)
    rax.set_ylim(0.4, len(spikes) + 0.6)
    rax.set_ylabel("motor unit (1 = smallest)")
    rax.set_xlabel("time [ms]")
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    rax.yaxis.set_major_locator(MaxNLocator(integer=True))  # units are whole numbers

    rax.legend(handles=[Line2D([], [], color="tab:blue", label="slow unit: spike"),
                        Line2D([], [], color="tab:orange", label="fast unit: spike")], fontsize=8,
               loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # outside: it hid spikes
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return r2

