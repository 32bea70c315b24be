/* C-level stiff backend: SUNDIALS CVODE (BDF, Newton) on a myoforge kernel's
   analytic CSR Jacobian, its Newton systems solved with the kernel's own
   generated sparse LU (a linear-system function and a direct SUNLinearSolver
   of our own), or with KLU where the kernel has no LU plan.  No Python in the
   loop: the kernel's C functions are called directly.

   The span is cut at `edges`; CVODE is re-initialised at each edge (so no
   step straddles a stimulus edge), with a stop time at the segment's end.
   Inputs are either constant per segment (`u_seg`), or the kernel's built-in
   input function evaluated at t clipped strictly inside the segment.

   Built against CVODES (MF_CVODES), the same solver also integrates forward
   sensitivities: ds_i/dt = J s_i + df/dp_i, from the kernel's analytic CSR
   Jacobian and its generated df/dp (CSC over the parameters), all
   sensitivities in one callback, re-initialised with the state at every edge
   (the edges are fixed times, so s is continuous across them). */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef MF_CVODES
#include <cvodes/cvodes.h> /* CVODE with forward sensitivities; without them it runs as CVODE does */
#else
#include <cvode/cvode.h>
#endif
#include <nvector/nvector_serial.h>
#include <sunlinsol/sunlinsol_klu.h>
#include <sunmatrix/sunmatrix_sparse.h>

#include "cvode_solver.h"
#include "cvode_vector.h"

typedef struct {
    mf_rhs_fn rhs;
    mf_jac_fn jac;
    mf_inputs_default_fn inputs;
    const double *p;
    double *u;
    double lo, hi;
    const int *indptr, *indices;
    int n, nnz;
    double *bad_y, *bad_t;
    int *bad_count;
    const mf_sensitivities *sens;
    double *jv, *dv;  /* scratch: Jacobian and df/dp values, for the sensitivity right-hand side */
    /* the generated-LU linear solver: the Jacobian it was made from, its factors, evaluations made */
    mf_lu_factor_batch_fn lu_factor;
    mf_lu_solve_batch_fn lu_solve;
    double *jl, *lu;
    long n_jac;
    /* the Jacobian's repair where it is not finite: the absolute tolerances (the difference steps' floor),
       scratch for one differenced column, and how many columns were differenced */
    const double *atol;
    double *fd_y, *fd_f;
    long n_fd;
} mf_data;

int mf_cvode_has_sensitivities(void)
{
#ifdef MF_CVODES
    return 1;
#else
    return 0;
#endif
}

/* SUNDIALS prints its errors to stderr by default; keep the last one for our own message instead. */
static void err_handler(int error_code, const char *module, const char *function, char *msg, void *eh_data)
{
    (void)error_code; (void)module; (void)function;
    snprintf((char *)eh_data, 256, "%s", msg);
}

/* The time at which the model is evaluated: t clipped strictly inside the
   segment, so a switch of the model's own at a segment's edge (a stimulus
   written into its equations) has the value it has inside the segment. */
static double set_inputs(mf_data *d, double t)
{
    double tc = t < d->lo ? d->lo : (t > d->hi ? d->hi : t);
    if (d->inputs) d->inputs(tc, d->p, d->u);
    return tc;
}

static int f_cb(sunrealtype t, N_Vector y, N_Vector ydot, void *user)
{
    mf_data *d = (mf_data *)user;
    double tc = set_inputs(d, t);
    double *out = N_VGetArrayPointer(ydot);
    d->rhs(tc, N_VGetArrayPointer(y), d->p, d->u, out);
    for (int i = 0; i < d->n; ++i)
        if (!isfinite(out[i])) {
            /* keep where it happened, so the failure report can re-evaluate the model there */
            if (d->bad_y) memcpy(d->bad_y, N_VGetArrayPointer(y), sizeof(double) * d->n);
            if (d->bad_t) *d->bad_t = tc;
            if (d->bad_count) ++*d->bad_count;
            return 1; /* recoverable: CVODE cuts the step */
        }
    return 0;
}

/* An analytic Jacobian entry that is not finite where the right-hand side is (a state at 0 under a
   fractional power: d sqrt(x)/dx at x = 0, as in metabolic models that start from zero concentrations)
   would stop the Newton iteration for good.  Its column is replaced by a forward difference of the
   right-hand side, with CVODE's step max(sqrt(eps) |y_j|, atol_j); the other columns stay analytic. */
static void repair_jacobian(mf_data *d, double tc, const double *y, const double *fy, double *jv)
{
    int n = d->n;
    for (int k = 0; k < d->nnz; ++k) {
        if (isfinite(jv[k])) continue;
        int j = d->indices[k];
        if (!d->fd_y) return;  /* no scratch: leave it to CVODE's own recovery */
        memcpy(d->fd_y, y, sizeof(double) * n);
        double inc = fmax(sqrt(DBL_EPSILON) * fabs(y[j]), d->atol ? d->atol[j] : 1e-8);
        d->fd_y[j] += inc;
        d->rhs(tc, d->fd_y, d->p, d->u, d->fd_f);
        for (int i = 0; i < n; ++i)
            for (int q = d->indptr[i]; q < d->indptr[i + 1]; ++q)
                if (d->indices[q] == j) jv[q] = (d->fd_f[i] - fy[i]) / inc;
        d->n_fd += 1;
    }
}

static int jac_cb(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix J, void *user,
                  N_Vector t1, N_Vector t2, N_Vector t3)
{
    (void)t1; (void)t2; (void)t3;
    mf_data *d = (mf_data *)user;
    sunindextype *ptr = SM_INDEXPTRS_S(J), *idx = SM_INDEXVALS_S(J);
    for (int i = 0; i <= d->n; ++i) ptr[i] = d->indptr[i];
    for (int k = 0; k < d->nnz; ++k) idx[k] = d->indices[k];
    double tc = set_inputs(d, t);
    d->jac(tc, N_VGetArrayPointer(y), d->p, d->u, SM_DATA_S(J));
    repair_jacobian(d, tc, N_VGetArrayPointer(y), N_VGetArrayPointer(fy), SM_DATA_S(J));
    return 0;
}

/* The Newton matrix I - gamma J from the kernel's own Jacobian and sparse LU (CVodeSetLinSysFn): J is
   evaluated when CVODE says it is stale (jok false), and kept otherwise; the factors are made for the
   current gamma every time.  The SUNMatrix A is not used.  Returns 1 (recoverable: CVODE cuts the step)
   if a factor is not finite. */
static int linsys_cb(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix A, sunbooleantype jok,
                     sunbooleantype *jcur, sunrealtype gamma, void *user, N_Vector t1, N_Vector t2, N_Vector t3)
{
    (void)A; (void)t1; (void)t2; (void)t3;
    mf_data *d = (mf_data *)user;
    if (!jok) {
        double tc = set_inputs(d, t);
        d->jac(tc, N_VGetArrayPointer(y), d->p, d->u, d->jl);
        repair_jacobian(d, tc, N_VGetArrayPointer(y), N_VGetArrayPointer(fy), d->jl);
        d->n_jac += 1;
        *jcur = SUNTRUE;
    } else {
        *jcur = SUNFALSE;
    }
    double g = gamma;
    d->lu_factor(1, &g, d->jl, d->lu);
    return 0;
}

/* A SUNLinearSolver of the direct kind whose set-up is done by linsys_cb: solve x = (LU)^-1 b. */
static SUNLinearSolver_Type lu_gettype(SUNLinearSolver S) { (void)S; return SUNLINEARSOLVER_DIRECT; }
static SUNLinearSolver_ID lu_getid(SUNLinearSolver S) { (void)S; return SUNLINEARSOLVER_CUSTOM; }
static int lu_setup(SUNLinearSolver S, SUNMatrix A) { (void)S; (void)A; return 0; }
static int lu_solve(SUNLinearSolver S, SUNMatrix A, N_Vector x, N_Vector b, sunrealtype tol)
{
    (void)A; (void)tol;
    mf_data *d = (mf_data *)S->content;
    double *xx = N_VGetArrayPointer(x);
    N_VScale(1.0, b, x);
    d->lu_solve(1, d->lu, xx);
    for (int i = 0; i < d->n; ++i)
        if (!isfinite(xx[i])) return SUNLS_PACKAGE_FAIL_REC; /* a singular pivot: CVODE cuts the step */
    return 0;
}
static int lu_free(SUNLinearSolver S)
{
    if (S) { S->content = NULL; SUNLinSolFreeEmpty(S); }
    return 0;
}

static SUNLinearSolver generated_lu_solver(mf_data *d, SUNContext ctx)
{
    SUNLinearSolver S = SUNLinSolNewEmpty(ctx);
    if (!S) return NULL;
    S->ops->gettype = lu_gettype;
    S->ops->getid = lu_getid;
    S->ops->setup = lu_setup;
    S->ops->solve = lu_solve;
    S->ops->free = lu_free;
    S->content = d;
    return S;
}

#ifdef MF_CVODES
/* ds_i/dt = J s_i + df/dp_i for all i at once: one Jacobian and one df/dp evaluation per call. */
static int fs_cb(int ns, sunrealtype t, N_Vector y, N_Vector ydot, N_Vector *ys, N_Vector *ysdot, void *user,
                 N_Vector t1, N_Vector t2)
{
    (void)ydot; (void)t1; (void)t2;
    mf_data *d = (mf_data *)user;
    const mf_sensitivities *sp = d->sens;
    double tc = set_inputs(d, t);
    const double *yy = N_VGetArrayPointer(y);
    d->jac(tc, yy, d->p, d->u, d->jv);
    if (sp->dfdp_nnz) sp->dfdp(tc, yy, d->p, d->u, d->dv);
    for (int i = 0; i < ns; ++i) {
        const double *s = N_VGetArrayPointer(ys[i]);
        double *o = N_VGetArrayPointer(ysdot[i]);
        for (int r = 0; r < d->n; ++r) {
            double acc = 0.0;
            for (int k = d->indptr[r]; k < d->indptr[r + 1]; ++k) acc += d->jv[k] * s[d->indices[k]];
            o[r] = acc;
        }
        int q = sp->param[i];
        if (q >= 0)
            for (int k = sp->dfdp_indptr[q]; k < sp->dfdp_indptr[q + 1]; ++k) o[sp->dfdp_indices[k]] += d->dv[k];
        for (int r = 0; r < d->n; ++r)
            if (!isfinite(o[r])) return 1; /* recoverable: CVODES cuts the step */
    }
    return 0;
}
#endif

int mf_cvode_solve(const mf_problem *pb, double *y, double *y_out, long stats[MF_N_STATS],
                   double *t_fail, char *message, int message_len)
{
    int n = pb->n, status = 0;
    SUNContext ctx = NULL;
    void *mem = NULL;
    N_Vector yv = NULL, atol = NULL;
    SUNMatrix A = NULL;
    SUNLinearSolver LS = NULL;
    const mf_sensitivities *sp = pb->sens && pb->sens->n_sens > 0 ? pb->sens : NULL;
    int ns = sp ? sp->n_sens : 0;
    N_Vector *ys = NULL;
    double *scratch = NULL;
    double *lu_store = NULL;
    int own_lu = pb->lu_factor && pb->lu_solve && pb->lu_nnz > 0;
    mf_data d = {pb->rhs, pb->jac, pb->inputs, pb->p, pb->u, 0.0, 0.0, pb->indptr, pb->indices, n, pb->nnz,
                 pb->bad_y, pb->bad_t, pb->bad_count, sp, NULL, NULL, pb->lu_factor, pb->lu_solve, NULL, NULL, 0,
                 pb->atol, NULL, NULL, 0};
    double *fd_store = (double *)malloc(sizeof(double) * 2 * (size_t)(n > 0 ? n : 1));
    if (fd_store) { d.fd_y = fd_store; d.fd_f = fd_store + n; }
    if (pb->bad_count) *pb->bad_count = 0;
    memset(stats, 0, sizeof(long) * MF_N_STATS);
    message[0] = '\0';
    *t_fail = pb->edges[0];

#define CHECK(call, what) do { int _f = (call); if (_f < 0) { snprintf(message, message_len, "%s failed (flag %d)", what, _f); status = -1; goto done; } } while (0)
    if (SUNContext_Create(NULL, &ctx) != 0) { snprintf(message, message_len, "SUNContext_Create failed"); return -1; }
    yv = N_VMake_Serial(n, y, ctx);
    atol = N_VNew_Serial(n, ctx);
    if (!yv || !atol) { snprintf(message, message_len, "cannot allocate vectors"); status = -1; goto done; }
    /* fused vector operations: one pass instead of several for CVODE's
       linear combinations (prediction, correction), fewer calls per step */
    N_VEnableFusedOps_Serial(yv, SUNTRUE);
    if (!pb->sundials_vector_ops) { mf_fast_vector_ops(yv); mf_fast_vector_ops(atol); }
    for (int i = 0; i < n; ++i) NV_Ith_S(atol, i) = pb->atol[i];
    mem = CVodeCreate(CV_BDF, ctx);
    if (!mem) { snprintf(message, message_len, "CVodeCreate failed"); status = -1; goto done; }
    CHECK(CVodeInit(mem, f_cb, pb->edges[0], yv), "CVodeInit");
    CHECK(CVodeSVtolerances(mem, pb->rtol, atol), "CVodeSVtolerances");
    CHECK(CVodeSetUserData(mem, &d), "CVodeSetUserData");
    char last_error[256] = "";
    CHECK(CVodeSetErrHandlerFn(mem, err_handler, last_error), "CVodeSetErrHandlerFn");
    A = SUNSparseMatrix(n, n, pb->nnz > 0 ? pb->nnz : 1, CSR_MAT, ctx);
    if (own_lu) {
        /* the kernel's sparse LU: no matrix assembly (copy, scale, add I) and no KLU per set-up; the
           matrix A is only what CVLS asks for */
        lu_store = (double *)malloc(sizeof(double) * ((size_t)(pb->nnz > 0 ? pb->nnz : 1) + (size_t)pb->lu_nnz));
        if (!lu_store) { snprintf(message, message_len, "cannot allocate the LU factors"); status = -1; goto done; }
        d.jl = lu_store;
        d.lu = lu_store + (pb->nnz > 0 ? pb->nnz : 1);
        LS = generated_lu_solver(&d, ctx);
    } else {
        LS = SUNLinSol_KLU(yv, A, ctx);
    }
    if (!A || !LS) { snprintf(message, message_len, "cannot create the linear solver"); status = -1; goto done; }
    CHECK(CVodeSetLinearSolver(mem, LS, A), "CVodeSetLinearSolver");
    if (own_lu) CHECK(CVodeSetLinSysFn(mem, linsys_cb), "CVodeSetLinSysFn");
    else CHECK(CVodeSetJacFn(mem, jac_cb), "CVodeSetJacFn");
    if (sp) {
#ifdef MF_CVODES
        scratch = (double *)malloc(sizeof(double) * ((size_t)(pb->nnz > 0 ? pb->nnz : 1) + (size_t)(sp->dfdp_nnz > 0 ? sp->dfdp_nnz : 1)));
        ys = N_VCloneVectorArray(ns, yv);
        if (!scratch || !ys) { snprintf(message, message_len, "cannot allocate the sensitivity vectors"); status = -1; goto done; }
        d.jv = scratch;
        d.dv = scratch + (pb->nnz > 0 ? pb->nnz : 1);
        for (int i = 0; i < ns; ++i) memcpy(N_VGetArrayPointer(ys[i]), sp->s + (size_t)i * n, sizeof(double) * n);
        CHECK(CVodeSensInit(mem, ns, sp->staggered ? CV_STAGGERED : CV_SIMULTANEOUS, fs_cb, ys), "CVodeSensInit");
        CHECK(CVodeSetSensParams(mem, NULL, (sunrealtype *)sp->pbar, NULL), "CVodeSetSensParams");
        CHECK(CVodeSensEEtolerances(mem), "CVodeSensEEtolerances");
        CHECK(CVodeSetSensErrCon(mem, sp->error_control ? SUNTRUE : SUNFALSE), "CVodeSetSensErrCon");
#else
        snprintf(message, message_len, "this build of the CVODE backend has no sensitivities (built without CVODES)");
        status = -1;
        goto done;
#endif
    }
    CHECK(CVodeSetMaxNumSteps(mem, pb->max_steps), "CVodeSetMaxNumSteps");
    if (pb->max_step > 0) CHECK(CVodeSetMaxStep(mem, pb->max_step), "CVodeSetMaxStep");
    if (pb->max_order > 0) CHECK(CVodeSetMaxOrd(mem, pb->max_order), "CVodeSetMaxOrd");
    if (pb->jac_eval_frequency > 0) CHECK(CVodeSetJacEvalFrequency(mem, pb->jac_eval_frequency), "CVodeSetJacEvalFrequency");
    if (pb->lsetup_frequency > 0) CHECK(CVodeSetLSetupFrequency(mem, pb->lsetup_frequency), "CVodeSetLSetupFrequency");

    int k_out = 0;
    while (k_out < pb->n_out && pb->t_out[k_out] <= pb->edges[0]) {
        memcpy(y_out + (size_t)k_out * n, y, sizeof(double) * n);
        if (sp) memcpy(sp->s_out + (size_t)k_out * ns * n, sp->s, sizeof(double) * (size_t)ns * n);
        ++k_out;
    }
    for (int s = 0; s + 1 < pb->n_edges; ++s) {
        double a = pb->edges[s], b = pb->edges[s + 1], t = a;
        d.lo = a + 1e-9 * (b - a);
        d.hi = b - 1e-9 * (b - a);
        if (pb->u_seg) memcpy(d.u, pb->u_seg + (size_t)s * pb->n_inputs, sizeof(double) * pb->n_inputs);
        if (s > 0) CHECK(CVodeReInit(mem, a, yv), "CVodeReInit");
#ifdef MF_CVODES
        if (s > 0 && sp) CHECK(CVodeSensReInit(mem, sp->staggered ? CV_STAGGERED : CV_SIMULTANEOUS, ys), "CVodeSensReInit");
#endif
        CHECK(CVodeSetStopTime(mem, b), "CVodeSetStopTime");
        for (;;) {
            int has_out = k_out < pb->n_out && pb->t_out[k_out] <= b;
            double tout = has_out ? pb->t_out[k_out] : b;
            /* the step budget is the segment's (CVODE's own is per call, i.e. per output time) */
            long used = 0;
            CVodeGetNumSteps(mem, &used);
            CHECK(CVodeSetMaxNumSteps(mem, used < pb->max_steps ? pb->max_steps - used : 1), "CVodeSetMaxNumSteps");
            int flag = CVode(mem, tout, yv, &t, CV_NORMAL);
            if (flag == CV_TOO_MUCH_WORK) {
                snprintf(message, message_len, "CV_TOO_MUCH_WORK: %ld steps in the segment [%g, %g] ms without "
                         "reaching its end (max_steps_per_segment)", pb->max_steps, a, b);
                *t_fail = t;
                status = 1;
                goto segment_stats;
            }
            if (flag < 0) {
                snprintf(message, message_len, "%s%s%s", CVodeGetReturnFlagName(flag),
                         last_error[0] ? ": " : "", last_error);
                *t_fail = t;
                status = 1;
                goto segment_stats;
            }
#ifdef MF_CVODES
            if (sp && (has_out || tout >= b)) {
                /* the sensitivities at t (= tout), kept in ys for the next segment's re-initialisation */
                double tq;
                CHECK(CVodeGetSens(mem, &tq, ys), "CVodeGetSens");
                if (has_out)
                    for (int i = 0; i < ns; ++i)
                        memcpy(sp->s_out + ((size_t)k_out * ns + i) * n, N_VGetArrayPointer(ys[i]), sizeof(double) * n);
            }
#endif
            if (has_out) {
                memcpy(y_out + (size_t)k_out * n, y, sizeof(double) * n);
                ++k_out;
            }
            if (tout >= b) break;
        }
    segment_stats:
        {
            long v;
            CVodeGetNumSteps(mem, &v); stats[0] += v;
            CVodeGetNumRhsEvals(mem, &v); stats[1] += v;
            CVodeGetNumJacEvals(mem, &v); stats[2] += own_lu ? d.n_jac : v;
            d.n_jac = 0;
            CVodeGetNumLinSolvSetups(mem, &v); stats[3] += v;
            CVodeGetNumErrTestFails(mem, &v); stats[4] += v;
            CVodeGetNumNonlinSolvConvFails(mem, &v); stats[5] += v;
            stats[6] += 1;
#ifdef MF_CVODES
            if (sp) {
                CVodeGetSensNumRhsEvals(mem, &v); stats[7] += v;
                CVodeGetSensNumErrTestFails(mem, &v); stats[8] += v;
            }
#endif
        }
        if (status) goto done;
    }
done:
    if (ys) {
        for (int i = 0; i < ns; ++i) memcpy(sp->s + (size_t)i * n, N_VGetArrayPointer(ys[i]), sizeof(double) * n);
        N_VDestroyVectorArray(ys, ns);
    }
    free(scratch);
    free(fd_store);
    if (LS) SUNLinSolFree(LS);
    free(lu_store);
    if (A) SUNMatDestroy(A);
    if (mem) CVodeFree(&mem);
    if (atol) N_VDestroy(atol);
    if (yv) N_VDestroy(yv);
    if (ctx) SUNContext_Free(&ctx);
    return status;
#undef CHECK
}
