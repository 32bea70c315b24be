# cython: language_level=3, boundscheck=False, wraparound=False
"""Thin wrapper of cvode_solver.c: takes a kernel module's C capsules, no Python in the loop."""
import numpy as np

from cpython.pycapsule cimport PyCapsule_GetPointer

from kernel_abi cimport (mf_dfdp_fn, mf_inputs_default_fn, mf_jac_fn, mf_lu_factor_batch_fn, mf_lu_solve_batch_fn,
                        mf_rhs_fn)

cdef extern from "cvode_solver.h" nogil:
    ctypedef struct mf_sensitivities:
        int n_sens
        mf_dfdp_fn dfdp
        const int *dfdp_indptr
        const int *dfdp_indices
        int dfdp_nnz
        const int *param
        const double *pbar
        double *s
        double *s_out
        int staggered
        int error_control
    ctypedef struct mf_problem:
        mf_rhs_fn rhs
        mf_jac_fn jac
        mf_inputs_default_fn inputs
        int n, nnz, n_inputs
        const int *indptr
        const int *indices
        const double *p
        double *u
        const double *u_seg
        int n_edges
        const double *edges
        int n_out
        const double *t_out
        double rtol
        const double *atol
        double max_step
        long max_steps
        int max_order
        long jac_eval_frequency
        long lsetup_frequency
        double *bad_y
        double *bad_t
        int *bad_count
        const mf_sensitivities *sens
        mf_lu_factor_batch_fn lu_factor
        mf_lu_solve_batch_fn lu_solve
        int lu_nnz
        int sundials_vector_ops
    int MF_N_STATS
    int mf_cvode_has_sensitivities()
    int mf_cvode_solve(const mf_problem *pb, double *y, double *y_out, long *stats,
                       double *t_fail, char *message, int message_len)

cdef extern from "cvode_vector.h" nogil:
    long mf_vector_ops_check(int n, unsigned long long seed, double *norm_rel)


def vector_ops_check(int n, unsigned long long seed=1):
    """(elements whose bits differ, WRMS norm's relative difference): cvode_vector.c's operations against
    the serial vector's own on random vectors of length n (see mf_vector_ops_check)."""
    cdef double rel = 0.0
    cdef long bad = mf_vector_ops_check(n, seed, &rel)
    if bad < 0:
        raise RuntimeError("SUNContext_Create failed")
    return int(bad), float(rel)


STAT_NAMES = ("steps", "rhs_evaluations", "jacobian_evaluations", "lu_factorisations",
              "error_test_failures", "nonlinear_convergence_failures", "segments",
              "sensitivity_rhs_evaluations", "sensitivity_error_test_failures")
HAS_SENSITIVITIES = bool(mf_cvode_has_sensitivities())


def solve(module, const double[::1] y0, const double[::1] p, u_seg, bint builtin_inputs, const double[::1] edges,
          const double[::1] t_out, double rtol, const double[::1] atol, double max_step, long max_steps,
          int max_order=0, long jac_eval_frequency=0, long lsetup_frequency=0, sens=None, str linear_solver="lu",
          str vector_ops="compiled"):
    """Integrate; returns (states at t_out, last state, stats dict, None) or (..., (t_fail, message, bad)),
    bad = (t, state) of the last non-finite right-hand side (or None).

    ``sens``: None, or a dict with ``param`` (int per sensitivity: a parameter index, -1 for an initial
    value), ``pbar`` (scales), ``s0`` (n_sens x n, overwritten with the last sensitivities), ``s_out``
    (n_out x n_sens x n, filled), ``staggered`` and ``error_control``: forward sensitivities (CVODES).
    ``linear_solver``: ``"lu"`` (the kernel's generated sparse LU; KLU where the kernel has none) or ``"klu"``.
    ``vector_ops``: ``"compiled"`` (the serial vector's hot operations from cvode_vector.c) or ``"sundials"``
    (the library's own)."""
    caps = module.c_functions()
    cdef mf_problem pb
    cdef int n = module.N_STATES
    cdef int n_inputs = module.N_INPUTS
    cdef const int[::1] indptr = np.ascontiguousarray(module.JAC_INDPTR, dtype=np.int32)
    cdef const int[::1] indices = np.ascontiguousarray(module.JAC_INDICES, dtype=np.int32) if module.JAC_NNZ else np.zeros(1, np.int32)
    cdef double[::1] u = np.zeros(max(n_inputs, 1))
    cdef double[:, ::1] useg = np.ascontiguousarray(u_seg, dtype=float) if u_seg is not None else np.zeros((1, 1))
    cdef double[::1] y = np.array(y0, dtype=float)
    out = np.empty((t_out.shape[0], n))
    cdef double[:, ::1] yo = out
    cdef const double[::1] pp = p if p.shape[0] else np.zeros(1)
    cdef long stats[16]
    cdef double t_fail = 0.0
    cdef char msg[512]
    pb.rhs = <mf_rhs_fn>PyCapsule_GetPointer(caps["rhs"], b"myoforge.rhs")
    pb.jac = <mf_jac_fn>PyCapsule_GetPointer(caps["jac"], b"myoforge.jac")
    pb.inputs = <mf_inputs_default_fn>PyCapsule_GetPointer(caps["inputs_default"], b"myoforge.inputs_default") if builtin_inputs else NULL
    pb.n = n
    pb.nnz = module.JAC_NNZ
    pb.n_inputs = n_inputs
    pb.indptr = &indptr[0]
    pb.indices = &indices[0]
    pb.p = &pp[0]
    pb.u = &u[0]
    pb.u_seg = &useg[0, 0] if u_seg is not None and n_inputs else NULL
    pb.n_edges = edges.shape[0]
    pb.edges = &edges[0]
    pb.n_out = t_out.shape[0]
    pb.t_out = &t_out[0] if t_out.shape[0] else NULL
    pb.rtol = rtol
    pb.atol = &atol[0]
    pb.max_step = max_step
    pb.max_steps = max_steps
    pb.max_order = max_order
    pb.jac_eval_frequency = jac_eval_frequency
    pb.lsetup_frequency = lsetup_frequency
    if linear_solver not in ("lu", "klu"):
        raise ValueError(f"linear_solver must be 'lu' or 'klu', got {linear_solver!r}")
    use_lu = linear_solver == "lu" and "lu_factor_batch" in caps and module.LU_NNZ > 0
    pb.lu_factor = <mf_lu_factor_batch_fn>PyCapsule_GetPointer(caps["lu_factor_batch"], b"myoforge.lu_factor_batch") if use_lu else NULL
    pb.lu_solve = <mf_lu_solve_batch_fn>PyCapsule_GetPointer(caps["lu_solve_batch"], b"myoforge.lu_solve_batch") if use_lu else NULL
    pb.lu_nnz = module.LU_NNZ if use_lu else 0
    if vector_ops not in ("compiled", "sundials"):
        raise ValueError(f"vector_ops must be 'compiled' or 'sundials', got {vector_ops!r}")
    pb.sundials_vector_ops = vector_ops == "sundials"
    bad = np.zeros(max(n, 1))
    cdef double[::1] bad_y = bad
    cdef double bad_t = 0.0
    cdef int bad_count = 0
    pb.bad_y = &bad_y[0]
    pb.bad_t = &bad_t
    pb.bad_count = &bad_count
    cdef mf_sensitivities sp
    cdef const int[::1] s_param
    cdef const double[::1] s_pbar
    cdef double[:, ::1] s_s
    cdef double[:, :, ::1] s_out
    cdef const int[::1] dfdp_indptr
    cdef const int[::1] dfdp_indices
    pb.sens = NULL
    if sens is not None:
        s_param = np.ascontiguousarray(sens["param"], dtype=np.int32)
        s_pbar = np.ascontiguousarray(sens["pbar"], dtype=float)
        s_s = sens["s0"]
        s_out = sens["s_out"]
        dfdp_indptr = np.ascontiguousarray(module.DFDP_INDPTR, dtype=np.int32)
        dfdp_indices = np.ascontiguousarray(module.DFDP_INDICES, dtype=np.int32) if module.DFDP_NNZ else np.zeros(1, np.int32)
        sp.n_sens = s_param.shape[0]
        sp.dfdp = <mf_dfdp_fn>PyCapsule_GetPointer(caps["dfdp"], b"myoforge.dfdp")
        sp.dfdp_indptr = &dfdp_indptr[0]
        sp.dfdp_indices = &dfdp_indices[0]
        sp.dfdp_nnz = module.DFDP_NNZ
        sp.param = &s_param[0]
        sp.pbar = &s_pbar[0]
        sp.s = &s_s[0, 0]
        sp.s_out = &s_out[0, 0, 0] if t_out.shape[0] else NULL
        sp.staggered = 1 if sens.get("staggered") else 0
        sp.error_control = 1 if sens.get("error_control", True) else 0
        pb.sens = &sp
    cdef int status
    with nogil:
        status = mf_cvode_solve(&pb, &y[0], &yo[0, 0] if t_out.shape[0] else NULL, stats, &t_fail, msg, 512)
    result_stats = {name: int(stats[i]) for i, name in enumerate(STAT_NAMES)}
    if status < 0:
        raise RuntimeError("CVODE set-up failed: " + msg.decode())
    failure = (t_fail, msg.decode(), (bad_t, bad[:n].copy()) if bad_count else None) if status else None
    return out, np.asarray(y), result_stats, failure
