# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The fibre's work between two reaction steps in one compiled call each (runtime/fibre.py).

``FibreLinearAlgebra.diffuse``: the diffusion step (right-hand side, LAPACK's pttrs on the factors
``Fibre`` made with pttrf) and the extracellular solve that follows it; ``track_activation``: the
per-node bookkeeping of the activation times.  Both do what the NumPy code in ``Fibre`` does, in the
same order of operations, so that the two give the same numbers to the bit (tests/test_fibre.py); the
NumPy code stays for the banded solver and as the reference.  LAPACK and BLAS are SciPy's, reached
through the function pointers that scipy.linalg.cython_lapack / cython_blas export, so nothing of
SciPy is needed to build this module.
"""
import numpy as np

from cpython.pycapsule cimport PyCapsule_GetName, PyCapsule_GetPointer
from libc.math cimport fabs, isfinite

ctypedef void (*pttrs_fn)(int *n, int *nrhs, double *d, double *e, double *b, int *ldb, int *info) noexcept nogil
ctypedef double (*ddot_fn)(int *n, double *x, int *incx, double *y, int *incy) noexcept nogil

cdef pttrs_fn _pttrs = NULL
cdef ddot_fn _ddot = NULL


cdef void *_exported(module, str name) except NULL:
    cap = module.__pyx_capi__[name]
    return PyCapsule_GetPointer(cap, PyCapsule_GetName(cap))


def _load():
    global _pttrs, _ddot
    from scipy.linalg import cython_blas, cython_lapack

    _pttrs = <pttrs_fn>_exported(cython_lapack, "dpttrs")
    _ddot = <ddot_fn>_exported(cython_blas, "ddot")


_load()


cdef inline void _matvec(const double *d, const double *e, const double *x, double *y, int n) noexcept nogil:
    """y = A x for the symmetric tridiagonal (d, e), summed as fibre.tridiag_matvec does."""
    cdef int i
    for i in range(n):
        y[i] = d[i] * x[i]
    for i in range(n - 1):
        y[i] += e[i] * x[i + 1]
    for i in range(1, n):
        y[i] += e[i - 1] * x[i - 1]


cdef class FibreLinearAlgebra:
    """The fibre's tridiagonal matrices (mass M, the diffusion's stiffness K_diff, the lagged coupling's K) and
    the factors of the extracellular operator without its pinned first row (pttrf of L[1:, 1:])."""
    cdef double[::1] md, me, kdd, kde, kd, ke, ld, le, w, x, b, t
    cdef int n

    def __init__(self, M, K_diff, K, L_factors, mean_weights):
        self.md, self.me = [np.ascontiguousarray(a, dtype=float) for a in M]
        self.kdd, self.kde = [np.ascontiguousarray(a, dtype=float) for a in K_diff]
        self.kd, self.ke = [np.ascontiguousarray(a, dtype=float) for a in K]
        self.ld, self.le = [np.ascontiguousarray(a, dtype=float) for a in L_factors]
        self.w = np.ascontiguousarray(mean_weights, dtype=float)
        self.n = self.md.shape[0]
        if (self.me.shape[0] != self.n - 1 or self.kdd.shape[0] != self.n or self.kd.shape[0] != self.n
                or self.ld.shape[0] != self.n - 1 or self.w.shape[0] != self.n or self.n < 3):
            raise ValueError("inconsistent fibre matrices")
        self.x = np.empty(self.n)
        self.b = np.empty(self.n)
        self.t = np.empty(self.n)

    def diffuse(self, double[::1] v, double fV, double[::1] phi, double[::1] af, double[::1] ae, double theta,
                double dt, bint lagged, double[::1] V_out, int source_node=-1, double source=0.0):
        """One diffusion step and the extracellular solve after it, in place.

        ``v``: the model's V after the reaction (model units; ``fV`` converts to mV), overwritten with V after the
        diffusion; ``phi``: phi_e of the last step in, the new one out; (``af``, ``ae``): pttrf factors of
        M + theta dt K_diff; ``V_out``: V after the diffusion in mV (the activation sample); ``source`` [mV/ms]:
        a stimulus at node ``source_node`` given to this step, dt source M e_s on the right-hand side."""
        cdef int n = self.n, i, one = 1, info = 0, m = n - 1, s = source_node
        if v.shape[0] != n or phi.shape[0] != n or af.shape[0] != n or ae.shape[0] != n - 1 or V_out.shape[0] != n:
            raise ValueError(f"diffuse: arrays must have {n} nodes")
        if source != 0.0 and not 0 <= s < n:
            raise ValueError(f"diffuse: source node {s} is outside the grid of {n} nodes")
        cdef double *x = &self.x[0]
        cdef double *b = &self.b[0]
        cdef double *t = &self.t[0]
        cdef double c = (1.0 - theta) * dt, cs = dt * source
        cdef double mean
        with nogil:
            for i in range(n):
                x[i] = fV * v[i]
            _matvec(&self.md[0], &self.me[0], x, b, n)
            if theta < 1.0:
                _matvec(&self.kdd[0], &self.kde[0], x, t, n)
                for i in range(n):
                    b[i] -= c * t[i]
            if lagged:
                _matvec(&self.kd[0], &self.ke[0], &phi[0], t, n)
                for i in range(n):
                    b[i] -= dt * t[i]
            if source != 0.0:  # the column s of M, as fibre.Fibre.diffusion_step adds it
                b[s] += cs * self.md[s]
                if s > 0:
                    b[s - 1] += cs * self.me[s - 1]
                if s < n - 1:
                    b[s + 1] += cs * self.me[s]
            _pttrs(&n, &one, &af[0], &ae[0], b, &n, &info)
        if info != 0:
            raise _linalg_error(info)
        with nogil:
            for i in range(n):
                v[i] = b[i] / fV
                V_out[i] = fV * v[i]
            # phi_e: -K V on the nodes but the pinned first, then zero mean
            _matvec(&self.kd[0], &self.ke[0], &V_out[0], t, n)
            for i in range(1, n):
                phi[i] = -t[i]
            _pttrs(&m, &one, &self.ld[0], &self.le[0], &phi[1], &m, &info)
            phi[0] = 0.0
            mean = _ddot(&n, &self.w[0], &one, &phi[0], &one)
            for i in range(n):
                phi[i] = phi[i] - mean
        if info != 0:
            raise _linalg_error(info)


def _linalg_error(int info):
    return np.linalg.LinAlgError(f"pttrs info {info}")


def track_activation(const double[::1] V, double[::1] V_old, double h, long step, double[::1] best_rate,
                     long[::1] best_k, double[:, ::1] rates, double[::1] rate, unsigned char[::1] above,
                     unsigned char[::1] done, double[::1] peak, double threshold):
    """The activation bookkeeping of one step (Fibre.run): the rate (V - V_old)/h into ``rate`` (the last step's
    rate in, this one's out), the fastest rate of each node's first AP with the rates before and after it, the end
    of the first AP (V back below ``threshold``), the peak V; V_old becomes V.  Returns the first node whose V is
    not finite (nothing is updated then), or -1."""
    cdef Py_ssize_t n = V.shape[0], i, bad = -1
    cdef double r
    cdef bint live, now_above
    if not (V_old.shape[0] == n and best_rate.shape[0] == n and best_k.shape[0] == n and rates.shape[0] == 3
            and rates.shape[1] == n and rate.shape[0] == n and above.shape[0] == n and done.shape[0] == n
            and peak.shape[0] == n):
        raise ValueError(f"track_activation: arrays must have {n} nodes")
    with nogil:
        for i in range(n):
            if not isfinite(V[i]):
                bad = i
                break
    if bad >= 0:
        return bad
    with nogil:
        for i in range(n):
            r = (V[i] - V_old[i]) / h
            live = not done[i]
            if live and r > best_rate[i]:
                best_rate[i] = r
                best_k[i] = step
                rates[0, i] = rate[i]
                rates[1, i] = r
            if live and best_k[i] == step - 1:
                rates[2, i] = r
            now_above = V[i] > threshold
            if above[i] and not now_above:
                done[i] = 1
            above[i] = now_above
            rate[i] = r
            if V[i] > peak[i]:
                peak[i] = V[i]
            V_old[i] = V[i]
    return -1


# -- the adaptive run's block schedule (Fibre.run(adaptive=True)) ------------------------------------------------------
# The NumPy expressions in Fibre.run, one block at a time in C: the same integer decisions and the same doubles.

cdef inline long _grow(long m, long at, const long[::1] levels) noexcept nogil:
    """Fibre.run's grow(): the longest level, up to the one after ``m``, that divides ``at`` (1 if none does)."""
    cdef Py_ssize_t nl = levels.shape[0], i = 0, j
    cdef long best = 1
    while i < nl and levels[i] < m:  # np.searchsorted(levels, m) (side "left")
        i += 1
    if i + 1 < nl - 1:
        i = i + 1
    else:
        i = nl - 1
    for j in range(i + 1):  # np.maximum.accumulate(np.where(at % levels == 0, levels, 1))[i]
        if at % levels[j] == 0 and levels[j] > best:
            best = levels[j]
    return best


def grow_level(long m, long at, const long[::1] levels):
    """The next step after ``m`` (in dt, one of ``levels``) that starts aligned at tick ``at``."""
    if levels.shape[0] == 0:
        raise ValueError("grow_level: no levels")
    return _grow(m, at, levels)


cdef long _block_caps(const double[::1] rate, const long[::1] starts, const long[::1] levels, double dv_max, double dt,
                      long[::1] cap) noexcept nogil:
    """block_caps without its checks."""
    cdef Py_ssize_t n = rate.shape[0], nb = starts.shape[0], nl = levels.shape[0], b, i, k, stop
    cdef double fastest, x, r
    cdef long least = 0
    for b in range(nb):
        stop = starts[b + 1] if b + 1 < nb else n
        fastest = fabs(rate[starts[b]])
        for i in range(starts[b] + 1, stop):
            r = fabs(rate[i])
            if r > fastest:
                fastest = r
        if not (fastest >= 1e-300):  # np.maximum(..., 1e-300)
            fastest = 1e-300
        x = dv_max / (dt * fastest)
        k = 0
        while k < nl and levels[k] <= x:  # np.searchsorted(levels, x, side="right")
            k += 1
        cap[b] = levels[k - 1 if k > 0 else 0]
        if b == 0 or cap[b] < least:
            least = cap[b]
    return least


cdef int _check_blocks(Py_ssize_t n, const long[::1] starts, Py_ssize_t n_levels, Py_ssize_t n_cap) except -1:
    cdef Py_ssize_t nb = starts.shape[0], b, stop
    if n_cap != nb or n_levels == 0 or nb == 0:
        raise ValueError("block_caps: cap needs one entry per block, and levels must not be empty")
    for b in range(nb):
        stop = starts[b + 1] if b + 1 < nb else n
        if not (0 <= starts[b] < stop <= n):
            raise ValueError(f"block_caps: block {b} starts at {starts[b]}, not inside [0, {n}) before the next")
    return 0


def block_caps(const double[::1] rate, const long[::1] starts, const long[::1] levels, double dv_max, double dt,
               long[::1] cap):
    """Each block's longest step: cap[b] = the longest of ``levels`` with L <= dv_max / (dt max|rate|) over the
    block's nodes (from starts[b] to the next start; the first level if none).  Returns min(cap)."""
    _check_blocks(rate.shape[0], starts, levels.shape[0], cap.shape[0])
    cdef long least
    with nogil:
        least = _block_caps(rate, starts, levels, dv_max, dt, cap)
    return least


cdef Py_ssize_t _schedule(long end, bint flush, long[::1] level, long[::1] pend, const long[::1] cap,
                          const long[::1] levels, const int[::1] seg_start, const int[::1] seg_end, double step_unit,
                          int[::1] s_out, int[::1] e_out, double[::1] t0_out, double[::1] h_out, long[::1] idx_out,
                          bint mark, Py_ssize_t *n_due) noexcept nogil:
    """schedule_blocks without its checks; with ``mark``, each written block's pending start becomes ``end``."""
    cdef Py_ssize_t nb = level.shape[0], b, m = 0
    cdef long g
    n_due[0] = 0
    for b in range(nb):
        if not (flush or end % level[b] == 0 or end - pend[b] > cap[b]):
            continue
        n_due[0] += 1
        if pend[b] < end:
            s_out[m] = seg_start[b]
            e_out[m] = seg_end[b]
            t0_out[m] = <double>pend[b] * step_unit
            h_out[m] = <double>(end - pend[b]) * step_unit
            idx_out[m] = b
            m += 1
            if mark:
                pend[b] = end
        if cap[b] > 1:
            g = _grow(level[b], end, levels)
            level[b] = g if g < cap[b] else cap[b]
        else:
            level[b] = 1
    return m


def schedule_blocks(long end, bint flush, long[::1] level, long[::1] pend, const long[::1] cap,
                    const long[::1] levels, const int[::1] seg_start, const int[::1] seg_end, double step_unit,
                    int[::1] s_out, int[::1] e_out, double[::1] t0_out, double[::1] h_out, long[::1] idx_out):
    """One tick of the adaptive run's block schedule.  A block is due if ``flush``, if its step ends at ``end``
    (end % level == 0) or if its wait outgrew its cap (end - pend > cap).  The due blocks with a pending reaction
    (pend < end) are written to the out arrays: cells [s_out, e_out), from t0_out = pend step_unit over h_out =
    (end - pend) step_unit, and their block index.  Every due block's level becomes min(grow(level, end), cap), or
    1 where its cap is 1.  Returns (due blocks, segments written)."""
    cdef Py_ssize_t nb = level.shape[0], m, n_due
    if not (pend.shape[0] == nb and cap.shape[0] == nb and seg_start.shape[0] == nb and seg_end.shape[0] == nb
            and s_out.shape[0] >= nb and e_out.shape[0] >= nb and t0_out.shape[0] >= nb and h_out.shape[0] >= nb
            and idx_out.shape[0] >= nb and levels.shape[0] > 0):
        raise ValueError(f"schedule_blocks: arrays must have {nb} blocks and levels must not be empty")
    with nogil:
        m = _schedule(end, flush, level, pend, cap, levels, seg_start, seg_end, step_unit, s_out, e_out,
                      t0_out, h_out, idx_out, False, &n_due)
    return n_due, m


cdef class BlockSchedule:
    """schedule_blocks, block_caps and grow_level over one adaptive run's arrays, bound once (Fibre.run calls
    these every step; with their arrays passed each time, the calls cost more than their work).  ``level``,
    ``pend`` and ``cap`` are the run's own arrays, read and written in place; the segments due at a tick are in
    ``s_out``, ``e_out``, ``t0_out``, ``h_out`` (their first m entries).  ``done`` and ``deferred`` count the
    block reactions done and put off."""
    cdef long[::1] level, pend, cap, levels, starts, idx_out
    cdef int[::1] seg_start, seg_end, s_out_v, e_out_v
    cdef double[::1] t0_out_v, h_out_v, both
    cdef double step_unit, dv_max, dt
    cdef long stim_block, stim_level, longest
    cdef Py_ssize_t n
    cdef readonly object s_out, e_out, t0_out, h_out
    cdef public long done, deferred

    def __init__(self, long[::1] level, long[::1] pend, long[::1] cap, const long[::1] levels,
                 const int[::1] seg_start, const int[::1] seg_end, Py_ssize_t n, double step_unit, double dv_max,
                 double dt, long stim_block, long stim_level):
        cdef Py_ssize_t nb = level.shape[0], b
        if not (pend.shape[0] == nb and cap.shape[0] == nb and seg_start.shape[0] == nb and seg_end.shape[0] == nb
                and levels.shape[0] > 0 and 0 <= stim_block < nb):
            raise ValueError(f"BlockSchedule: arrays must have {nb} blocks and levels must not be empty")
        self.level, self.pend, self.cap = level, pend, cap
        self.levels = np.array(levels, dtype=np.int64)
        self.seg_start = np.array(seg_start, dtype=np.intc)
        self.seg_end = np.array(seg_end, dtype=np.intc)
        self.starts = np.array(seg_start, dtype=np.int64)
        _check_blocks(n, self.starts, levels.shape[0], nb)
        for b in range(nb):
            if seg_end[b] != (seg_start[b + 1] if b + 1 < nb else n):
                raise ValueError(f"BlockSchedule: block {b} does not end where the next starts")
        self.s_out, self.e_out = np.empty(nb, np.intc), np.empty(nb, np.intc)
        self.t0_out, self.h_out = np.empty(nb), np.empty(nb)
        self.s_out_v, self.e_out_v, self.t0_out_v, self.h_out_v = self.s_out, self.e_out, self.t0_out, self.h_out
        self.idx_out = np.empty(nb, np.int64)
        self.both = np.empty(n)
        self.n, self.step_unit, self.dv_max, self.dt = n, step_unit, dv_max, dt
        self.stim_block, self.stim_level, self.longest = stim_block, stim_level, self.levels[levels.shape[0] - 1]
        self.done = self.deferred = 0

    def plan(self, long end, bint flush):
        """schedule_blocks at tick ``end``; the written blocks' pending starts become ``end`` (their reactions are
        to be done now: a failed one ends the run).  Returns the number of segments written."""
        cdef Py_ssize_t m, n_due
        with nogil:
            m = _schedule(end, flush, self.level, self.pend, self.cap, self.levels, self.seg_start, self.seg_end,
                          self.step_unit, self.s_out_v, self.e_out_v, self.t0_out_v, self.h_out_v, self.idx_out, True,
                          &n_due)
        self.done += m
        self.deferred += self.level.shape[0] - n_due
        return m

    def caps(self, const double[::1] rate, a_term, long mult, long end):
        """The caps after a step of ``mult`` ending at tick ``end``: from V's ``rate`` (block_caps), then, with
        ``a_term`` (not None), from max(|rate|, a_term) per node; the stimulated block's at most ``stim_level``.
        Returns the next diffusion step: grow_level(mult, end) if every block's V allows the longest step, else
        1, and at most ``stim_level``."""
        cdef const double[::1] a
        cdef Py_ssize_t i
        cdef long least, grown
        if rate.shape[0] != self.n:
            raise ValueError(f"BlockSchedule.caps: rate must have {self.n} nodes")
        with nogil:
            least = _block_caps(rate, self.starts, self.levels, self.dv_max, self.dt, self.cap)
            grown = _grow(mult, end, self.levels) if least >= self.longest else 1
        if a_term is not None:
            a = a_term
            if a.shape[0] != self.n:
                raise ValueError(f"BlockSchedule.caps: a_term must have {self.n} nodes")
            with nogil:
                for i in range(self.n):  # np.maximum(np.abs(rate), a_term)
                    self.both[i] = fabs(rate[i]) if fabs(rate[i]) >= a[i] else a[i]
                _block_caps(self.both, self.starts, self.levels, self.dv_max, self.dt, self.cap)
        if self.cap[self.stim_block] > self.stim_level:
            self.cap[self.stim_block] = self.stim_level
        return grown if grown < self.stim_level else self.stim_level
