# cython: language_level=3, boundscheck=False, wraparound=False
"""Thin wrapper of batch_solver.c: takes a kernel module's C capsules, no Python in the loop."""
import numpy as np

from cpython.pycapsule cimport PyCapsule_GetPointer

from kernel_abi cimport mf_jac_batch_fn, mf_lu_factor_batch_fn, mf_lu_solve_batch_fn, mf_rhs_batch_fn

cdef extern from "batch_solver.h" nogil:
    ctypedef struct mf_batch_kernel:
        mf_rhs_batch_fn rhs
        mf_jac_batch_fn jac
        mf_lu_factor_batch_fn factor
        mf_lu_solve_batch_fn solve
        int ns, np, ni, nnz, lunnz
    ctypedef struct mf_implicit_opts:
        int method
        int block
        int max_newton
        int max_halvings
        double rtol
        const double *atol
        int max_jac_age
    ctypedef struct mf_block_memory:
        double *lu
        double *fprev
        double gh
        int age
        double faccon
    int MF_BACKWARD_EULER, MF_SDIRK2, MF_N_BATCH_STATS
    int mf_implicit_advance(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, double t0, double h, int nsub,
                            double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail,
                            mf_block_memory *memory)
    int mf_implicit_advance_segments(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, int nseg,
                                     const int *start, const int *end, const double *t0, const double *h, int nsub,
                                     double *y, const double *p, const double *u, long *stats, double *t_fail,
                                     int *cell_fail, mf_block_memory *memory)
    int mf_heun_advance(const mf_batch_kernel *k, int block, int n, double t0, double h, int nsub,
                        double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail)

STAT_NAMES = ("steps", "newton_iterations", "rhs_cells", "jacobian_cells", "factor_cells", "solve_cells", "halvings",
              "jacobian_refreshes")
METHODS = {"backward_euler": 1, "sdirk2": 2}


cdef class BatchStepper:
    """Advances n cells of one kernel module (SoA arrays, y[j, c]) in place."""
    cdef mf_batch_kernel k
    cdef mf_implicit_opts o
    cdef double[::1] atol
    cdef long stats[16]
    cdef object module
    cdef public str method
    cdef object _lu_store
    cdef object _f_store
    cdef object _mem_store
    cdef int _mem_n

    def __init__(self, module, str method="sdirk2", int block=16, int max_newton=6, int max_halvings=6,
                 double rtol=1e-6, atol=None, int max_jac_age=5):
        if method not in METHODS and method != "heun":
            raise ValueError(f"method must be one of {sorted(METHODS) + ['heun']}, got {method!r}")
        caps = module.c_functions()
        if method != "heun" and ("lu_factor_batch" not in caps or module.LU_NNZ == 0):
            raise ValueError(f"{module.MODEL_NAME}: the kernel has no sparse LU (regenerate it with plan_sparse_lu)")
        self.module = module
        self.method = method
        self.k.rhs = <mf_rhs_batch_fn>PyCapsule_GetPointer(caps["rhs_batch"], b"myoforge.rhs_batch")
        self.k.jac = <mf_jac_batch_fn>PyCapsule_GetPointer(caps["jac_batch"], b"myoforge.jac_batch")
        if method != "heun":
            self.k.factor = <mf_lu_factor_batch_fn>PyCapsule_GetPointer(caps["lu_factor_batch"], b"myoforge.lu_factor_batch")
            self.k.solve = <mf_lu_solve_batch_fn>PyCapsule_GetPointer(caps["lu_solve_batch"], b"myoforge.lu_solve_batch")
        else:
            self.k.factor = NULL
            self.k.solve = NULL
        self.k.ns = module.N_STATES
        self.k.np = module.N_PARAMETERS
        self.k.ni = module.N_INPUTS
        self.k.nnz = module.JAC_NNZ
        self.k.lunnz = module.LU_NNZ
        a = np.full(self.k.ns, 1e-8) if atol is None else np.broadcast_to(np.asarray(atol, float), (self.k.ns,)).copy()
        if np.any(a <= 0) or rtol < 0:
            raise ValueError("Newton tolerances must be positive")
        self.atol = np.ascontiguousarray(a)
        self.o.method = METHODS.get(method, 0)
        self.o.block = block
        self.o.max_newton = max_newton
        self.o.max_halvings = max_halvings
        self.o.rtol = rtol
        self.o.atol = &self.atol[0]
        self.o.max_jac_age = max_jac_age
        self._mem_n = -1
        self.reset_stats()

    def forget(self):
        """Drop the Jacobians and LU factors kept between calls (e.g. after changing states by hand)."""
        self._mem_n = -1

    def reset_stats(self):
        cdef int i
        for i in range(16):
            self.stats[i] = 0

    @property
    def stats(self):
        return {name: int(self.stats[i]) for i, name in enumerate(STAT_NAMES)}

    cdef mf_block_memory *_memory(self, int n) except? NULL:
        """The per-block memory for a layout of n cells (made anew when n changes), or NULL if none is kept."""
        cdef int cap = self.o.block if 0 < self.o.block < n else n
        cdef int nblocks = (n + cap - 1) // cap
        cdef double[::1] lus, fs
        cdef char[::1] raw
        cdef mf_block_memory *mem
        cdef int ib, c0
        if not (self.o.method and self.o.max_jac_age > 0):
            return NULL
        if self._mem_n != n:
            self._lu_store = np.zeros(max(self.k.lunnz, 1) * n)
            self._f_store = np.zeros(self.k.ns * n)
            fs = self._f_store
            self._mem_store = np.zeros(nblocks * sizeof(mf_block_memory), dtype=np.int8)
            lus = self._lu_store
            raw = self._mem_store
            mem = <mf_block_memory *>&raw[0]
            for ib in range(nblocks):
                c0 = ib * cap
                mem[ib].lu = &lus[c0 * self.k.lunnz]
                mem[ib].fprev = &fs[c0 * self.k.ns]
                mem[ib].gh = 0.0
                mem[ib].age = 0
                mem[ib].faccon = 1.0
            self._mem_n = n
        raw = self._mem_store
        return <mf_block_memory *>&raw[0]

    cdef int _check(self, double[:, ::1] y, const double[:, ::1] p, const double[:, ::1] u) except -1:
        cdef int n = y.shape[1]
        if y.shape[0] != self.k.ns:
            raise ValueError(f"y must have shape ({self.k.ns}, n)")
        if (self.k.np and (p.shape[0] != self.k.np or p.shape[1] != n)) or (self.k.ni and (u.shape[0] != self.k.ni or u.shape[1] != n)):
            raise ValueError("p and u must have shapes (N_PARAMETERS, n) and (N_INPUTS, n)")
        return 0

    def advance(self, double t0, double h, double[:, ::1] y, const double[:, ::1] p, const double[:, ::1] u,
                int nsub=1):
        """Advance y (N_STATES, n) over [t0, t0 + h] in nsub steps; inputs u (N_INPUTS, n) held constant.

        Returns None, or (t_fail, cell) where the step could not be completed."""
        cdef int n = y.shape[1]
        self._check(y, p, u)
        if n == 0:
            return None
        cdef double t_fail = t0
        cdef int cell = -1, rc
        cdef const double *pp = &p[0, 0] if self.k.np else NULL
        cdef const double *uu = &u[0, 0] if self.k.ni else NULL
        cdef mf_block_memory *mem = self._memory(n)
        with nogil:
            if self.o.method:
                rc = mf_implicit_advance(&self.k, &self.o, n, t0, h, nsub, &y[0, 0], pp, uu, self.stats, &t_fail, &cell,
                                         mem)
            else:
                rc = mf_heun_advance(&self.k, self.o.block, n, t0, h, nsub, &y[0, 0], pp, uu, self.stats, &t_fail, &cell)
        if rc != 0:
            return (t_fail, cell)
        return None

    def advance_segments(self, const int[::1] start, const int[::1] end, const double[::1] t0, const double[::1] h,
                         double[:, ::1] y, const double[:, ::1] p, const double[:, ::1] u, int nsub=1,
                         int count=-1):
        """Advance the cells [start[i], end[i]) of y (N_STATES, n) over [t0[i], t0[i] + h[i]], in place, for every
        segment with h[i] > 0 (implicit methods only).  Each start must be a multiple of the block size; each block
        of cells keeps its Jacobian and LU between calls as with :meth:`advance` on the same n.  ``count`` >= 0:
        the first ``count`` segments only (the arrays may be longer).

        Returns None, or (t_fail, cell) where a step could not be completed (cell: a column of y)."""
        cdef int n = y.shape[1], nseg = start.shape[0], i
        cdef int cap = self.o.block if 0 < self.o.block < n else n
        self._check(y, p, u)
        if not self.o.method:
            raise ValueError("advance_segments needs an implicit method")
        if count >= 0:
            if count > nseg or end.shape[0] < count or t0.shape[0] < count or h.shape[0] < count:
                raise ValueError(f"count {count} is more than the segments given")
            nseg = count
        elif end.shape[0] != nseg or t0.shape[0] != nseg or h.shape[0] != nseg:
            raise ValueError("start, end, t0 and h must have one entry per segment")
        for i in range(nseg):
            if not (0 <= start[i] <= end[i] <= n) or start[i] % cap:
                raise ValueError(f"segment {i}: [{start[i]}, {end[i]}) is not within [0, {n}) from a multiple of the "
                                 f"block size {cap}")
        if n == 0 or nseg == 0:
            return None
        cdef double t_fail = t0[0]
        cdef int cell = -1, rc
        cdef const double *pp = &p[0, 0] if self.k.np else NULL
        cdef const double *uu = &u[0, 0] if self.k.ni else NULL
        cdef mf_block_memory *mem = self._memory(n)
        with nogil:
            rc = mf_implicit_advance_segments(&self.k, &self.o, n, nseg, &start[0], &end[0], &t0[0], &h[0], nsub,
                                              &y[0, 0], pp, uu, self.stats, &t_fail, &cell, mem)
        if rc != 0:
            return (t_fail, cell)
        return None
