/* The C-level CVODE backend of myoforge.runtime, with KLU or the kernel's own sparse LU (see cvode_solver.c). */
#ifndef MF_CVODE_SOLVER_H
#define MF_CVODE_SOLVER_H

#define MF_N_STATS 9 /* steps, rhs, jac, lu setups, error-test fails, nonlinear fails, segments,
                        sensitivity rhs evaluations, sensitivity error-test fails */

#include "kernel_abi.h" /* the kernels' function types, written by the build from codegen/abi.py */

/* Forward sensitivities (built against CVODES, MF_CVODES defined): s_i = dy/dq_i for a parameter
   (q_i = p[param[i]], ds/dt = J s + df/dp_i) or an initial value (param[i] = -1, ds/dt = J s). */
typedef struct {
    int n_sens;              /* 0: no sensitivities (the plain CVODE run) */
    mf_dfdp_fn dfdp;         /* the kernel's d rate / d parameter, CSC over the parameters */
    const int *dfdp_indptr, *dfdp_indices;
    int dfdp_nnz;
    const int *param;        /* n_sens: the parameter index, or -1 for an initial value */
    const double *pbar;      /* n_sens: the scale of each q_i (its magnitude), for the error weights */
    double *s;               /* n_sens x n: the initial sensitivities in, the last out */
    double *s_out;           /* n_out x n_sens x n */
    int staggered;           /* 0: simultaneous corrector, 1: staggered */
    int error_control;       /* 1: the sensitivities take part in the local error test */
} mf_sensitivities;

typedef struct {
    mf_rhs_fn rhs;
    mf_jac_fn jac;
    mf_inputs_default_fn inputs;  /* NULL: inputs constant per segment, from u_seg */
    int n, nnz, n_inputs;
    const int *indptr, *indices;
    const double *p;
    double *u;             /* n_inputs scratch */
    const double *u_seg;   /* (n_edges - 1) x n_inputs, or NULL */
    int n_edges;
    const double *edges;
    int n_out;
    const double *t_out;
    double rtol;
    const double *atol;
    double max_step;
    long max_steps;
    int max_order;          /* 0: CVODE's default (5) */
    long jac_eval_frequency; /* steps between Jacobian evaluations, 0: CVODE's default (51) */
    long lsetup_frequency;   /* steps between linear-solver set-ups, 0: CVODE's default (20) */
    double *bad_y;           /* out, n (or NULL): the last state at which the right-hand side was non-finite */
    double *bad_t;           /* out: its time */
    int *bad_count;          /* out: how many non-finite right-hand-side evaluations there were */
    const mf_sensitivities *sens; /* NULL: none */
    /* the kernel's generated sparse LU of I - gamma J (one cell of the batch kernels), for CVODE's Newton
       systems in place of KLU; NULL: KLU */
    mf_lu_factor_batch_fn lu_factor;
    mf_lu_solve_batch_fn lu_solve;
    int lu_nnz;
    int sundials_vector_ops; /* 1: the serial vector's own operations; 0: those of cvode_vector.c */
} mf_problem;

/* 1 if this build carries forward sensitivities (SUNDIALS' CVODES), else 0 (CVODE). */
int mf_cvode_has_sensitivities(void);

/* Returns 0 on success, 1 on an integration failure (message, t_fail set), -1 on a set-up error.
   y: initial state in, last state out; y_out: n_out x n. */
int mf_cvode_solve(const mf_problem *pb, double *y, double *y_out, long stats[MF_N_STATS],
                   double *t_fail, char *message, int message_len);

#endif
