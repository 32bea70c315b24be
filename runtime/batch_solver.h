/* Batched implicit (and explicit reference) integration of many cells at once.
 *
 * All arrays are structure-of-arrays: state j of cell c is y[j*n + c].  The
 * kernels are the generated *_batch functions of one model (see
 * codegen/printers/c.py); this file knows nothing of any model.
 */
#ifndef MF_BATCH_SOLVER_H
#define MF_BATCH_SOLVER_H

#include "kernel_abi.h" /* the kernels' function types, written by the build from codegen/abi.py */

typedef struct {
    mf_rhs_batch_fn rhs;
    mf_jac_batch_fn jac;
    mf_lu_factor_batch_fn factor;
    mf_lu_solve_batch_fn solve;
    int ns, np, ni, nnz, lunnz;
} mf_batch_kernel;

enum { MF_BACKWARD_EULER = 1, MF_SDIRK2 = 2 };

typedef struct {
    int method;          /* MF_BACKWARD_EULER or MF_SDIRK2 */
    int block;           /* cells per block (cache blocking) */
    int max_newton;      /* Newton iterations per stage before the step is halved */
    int max_halvings;    /* depth of step halving after a Newton failure */
    double rtol;         /* Newton converged when the estimated error max |e_j|/(atol_j + rtol|y_j|) <= 1 */
    const double *atol;  /* per state */
    int max_jac_age;     /* steps a block keeps its Jacobian and LU (0: fresh every step) */
} mf_implicit_opts;

/* What a block keeps from one call to the next: its LU factors (of I - gh J)
 * with the gh they were made for and their age, and the last Newton
 * contraction factor.  One per block of a fixed cell layout; zeroed = none. */
typedef struct {
    double *lu;          /* lunnz x block */
    double *fprev;       /* ns x block: f at the end of the last step (the next stage-1 guess), or NULL */
    double gh;
    int age;
    double faccon;       /* theta/(1-theta) of the last Newton solve */
} mf_block_memory;

enum {
    MF_ST_STEPS = 0,      /* block steps taken (of any size) */
    MF_ST_NEWTON,         /* Newton iterations, summed over blocks */
    MF_ST_RHS_CELLS,      /* cells x RHS evaluations */
    MF_ST_JAC_CELLS,      /* cells x Jacobian evaluations */
    MF_ST_FACTOR_CELLS,   /* cells x LU factorisations */
    MF_ST_SOLVE_CELLS,    /* cells x LU solves */
    MF_ST_HALVINGS,       /* block steps halved after a Newton failure */
    MF_ST_JAC_REFRESH,    /* stale Jacobians refreshed after a slow Newton solve */
    MF_N_BATCH_STATS
};

/* Advance y (ns x n) from t0 by nsub steps of h/nsub, inputs u held
 * constant.  Returns 0, or -1 with the failing time and cell in *t_fail,
 * *cell_fail (y is then partly advanced).  ``memory`` holds
 * ceil(n/block) entries kept between calls (NULL: nothing is kept). */
int mf_implicit_advance(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, double t0, double h, int nsub,
                        double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail,
                        mf_block_memory *memory);

/* The same on segments of the full arrays: cells [start[i], end[i]) advance over [t0[i], t0[i] + h[i]]
 * (segments with h[i] <= 0 are skipped; each start a multiple of the block size, so that each block of
 * cells keeps its own ``memory`` entry whatever the segments).  Returns 0, or -1 (bad segments, or a
 * failed step with *t_fail, *cell_fail as above). */
int mf_implicit_advance_segments(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, int nseg,
                                 const int *start, const int *end, const double *t0, const double *h, int nsub,
                                 double *y, const double *p, const double *u, long *stats, double *t_fail,
                                 int *cell_fail, mf_block_memory *memory);

/* Explicit Heun (trapezoidal predictor-corrector) on the same layout; returns
 * -1 if the result is not finite. */
int mf_heun_advance(const mf_batch_kernel *k, int block, int n, double t0, double h, int nsub,
                    double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail);

#endif
