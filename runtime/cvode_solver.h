/* The C-level CVODE + KLU backend of myoforge.runtime (see cvode_solver.c). */
#ifndef MF_CVODE_SOLVER_H
#define MF_CVODE_SOLVER_H

#define MF_N_STATS 7 /* steps, rhs, jac, lu setups, error-test fails, nonlinear fails, segments */

typedef void (*mf_rhs_fn)(double t, const double *y, const double *p, const double *u, double *dydt);
typedef void (*mf_jac_fn)(double t, const double *y, const double *p, const double *u, double *jv);
typedef void (*mf_inputs_fn)(double t, const double *p, double *u);

typedef struct {
    mf_rhs_fn rhs;
    mf_jac_fn jac;
    mf_inputs_fn inputs;  /* NULL: inputs constant per segment, from u_seg */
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
} mf_problem;

/* Returns 0 on success, 1 on an integration failure (message, t_fail set), -1 on a set-up error.
   y: initial state in, last state out; y_out: n_out x n. */
int mf_cvode_solve(const mf_problem *pb, double *y, double *y_out, long stats[MF_N_STATS],
                   double *t_fail, char *message, int message_len);

#endif
