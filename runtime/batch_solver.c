/* See batch_solver.h.  One block of cells at a time (copied into contiguous
 * block-local SoA buffers), so the working set of a Newton iteration stays
 * in cache and every kernel call is one vectorised loop over the block.
 *
 * SDIRK2 is Alexander's two-stage, L-stable, stiffly accurate SDIRK of
 * order 2 (gamma = 1 - 1/sqrt 2):
 *     Z1 = y + gamma h f(t + gamma h, Z1)
 *     Z2 = y + (1 - gamma) h f(Z1) + gamma h f(t + h, Z2),   y_new = Z2,
 * both stages with the same Newton matrix I - gamma h J, factorised once
 * (simplified Newton).  f(Z1) is recovered from the stage equation,
 * (Z1 - y)/(gamma h), at no RHS cost.  Backward Euler is the one-stage case
 * with gamma = 1.
 *
 * Newton stops when the estimated remaining error, theta/(1 - theta) times
 * the last update with theta the observed contraction (Hairer & Wanner,
 * Solving ODEs II, IV.8), is below the tolerance; on the first iteration the
 * previous solve's theta is used.  A block keeps its Jacobian and LU for up
 * to max_jac_age steps of the same size; a slow or failed Newton solve with
 * an old Jacobian refreshes it and retries before the step is halved.
 */
#include "batch_solver.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    int nb;                 /* cells in this block */
    double *y0, *z, *z1, *base, *f, *d, *w, *save, *jv, *lu, *p, *u, *gam;
} mf_block;

static size_t atleast1(int v) { return v > 0 ? (size_t)v : 1; }

static int block_alloc(mf_block *b, const mf_batch_kernel *k, int cap)
{
    size_t ns = (size_t)k->ns * cap;
    size_t total = 8 * ns + (atleast1(k->nnz) + atleast1(k->lunnz) + atleast1(k->np) + atleast1(k->ni) + 1) * cap;
    double *m = malloc(total * sizeof(double));
    if (!m) return -1;
    b->y0 = m; m += ns;
    b->z = m; m += ns;
    b->z1 = m; m += ns;
    b->base = m; m += ns;
    b->f = m; m += ns;
    b->d = m; m += ns;
    b->w = m; m += ns;
    b->save = m; m += ns;
    b->jv = m; m += atleast1(k->nnz) * cap;
    b->lu = m; m += atleast1(k->lunnz) * cap;
    b->p = m; m += atleast1(k->np) * cap;
    b->u = m; m += atleast1(k->ni) * cap;
    b->gam = m;
    return 0;
}

static void gather(double *dst, const double *src, int rows, int n, int c0, int nb)
{
    for (int j = 0; j < rows; ++j) memcpy(dst + (size_t)j * nb, src + (size_t)j * n + c0, nb * sizeof(double));
}

static void scatter(double *dst, const double *src, int rows, int n, int c0, int nb)
{
    for (int j = 0; j < rows; ++j) memcpy(dst + (size_t)j * n + c0, src + (size_t)j * nb, nb * sizeof(double));
}

/* Newton on z = base + gh f(ts, z) with the factors in lu.  Returns the
 * iterations (> 0) or -1; updates *faccon.  *bad: the block-local cell with
 * the largest scaled update. */
static int newton(const mf_batch_kernel *k, const mf_implicit_opts *o, mf_block *b, const double *lu, double ts,
                  double gh, double *faccon, long *stats, int *bad)
{
    const int nb = b->nb;
    const size_t m = (size_t)k->ns * nb;
    double prev = 0.0;
    double fc = *faccon > 1e-4 ? *faccon : 1e-4;
    for (int it = 1; it <= o->max_newton; ++it) {
        k->rhs(nb, ts, b->z, b->p, b->u, b->f);
        stats[MF_ST_RHS_CELLS] += nb;
        double *restrict d = b->d;
        const double *restrict bs = b->base, *restrict f = b->f;
        double *restrict z = b->z;
        for (size_t i = 0; i < m; ++i) d[i] = bs[i] + gh * f[i] - z[i];
        k->solve(nb, lu, d);
        stats[MF_ST_SOLVE_CELLS] += nb;
        stats[MF_ST_NEWTON] += 1;
        const double *restrict w = b->w;
        double worst = 0.0;
        int nan = 0;
        /* max is exact and e >= 0, so the lanes' order does not change worst (bit for bit) */
#pragma omp simd reduction(max:worst) reduction(|:nan)
        for (size_t i = 0; i < m; ++i) {
            z[i] += d[i];
            const double e = fabs(d[i]) * w[i];
            nan |= (e != e);
            worst = e > worst ? e : worst;
        }
        if (nan || !isfinite(worst)) {
            *bad = 0;
            return -1;
        }
        if (it >= 2) {
            const double theta = worst / prev;
            if (theta >= 0.99) break;  /* not contracting */
            fc = theta / (1.0 - theta);
        }
        if (fc * worst <= 1.0 && (it >= 2 || worst <= 100.0)) {
            *faccon = fc;
            return it;
        }
        prev = worst;
    }
    /* the cell with the largest last update, for the error message */
    double worst = -1.0;
    for (size_t i = 0; i < m; ++i) {
        const double e = fabs(b->d[i]) * b->w[i];
        if (!(e <= worst)) { worst = e; *bad = (int)(i % nb); if (isnan(e)) break; }
    }
    *faccon = 1.0;
    return -1;
}

static void refresh(const mf_batch_kernel *k, mf_block *b, double *lu, double t, double gh, long *stats)
{
    const int nb = b->nb;
    k->jac(nb, t, b->y0, b->p, b->u, b->jv);
    stats[MF_ST_JAC_CELLS] += nb;
    for (int c = 0; c < nb; ++c) b->gam[c] = gh;
    k->factor(nb, b->gam, b->jv, lu);
    stats[MF_ST_FACTOR_CELLS] += nb;
}

/* Newton for one stage, refreshing a stale Jacobian once if it does not converge. */
static int stage(const mf_batch_kernel *k, const mf_implicit_opts *o, mf_block *b, mf_block_memory *mem, double *lu,
                 int *fresh, const double *guess, double t, double ts, double gh, long *stats, int *bad)
{
    const size_t m = (size_t)k->ns * b->nb;
    memcpy(b->z, guess, m * sizeof(double));
    if (newton(k, o, b, lu, ts, gh, &mem->faccon, stats, bad) > 0) return 0;
    if (*fresh) return -1;
    refresh(k, b, lu, t, gh, stats);
    stats[MF_ST_JAC_REFRESH] += 1;
    *fresh = 1;
    mem->gh = gh;
    mem->age = 0;
    memcpy(b->z, guess, m * sizeof(double));
    return newton(k, o, b, lu, ts, gh, &mem->faccon, stats, bad) > 0 ? 0 : -1;
}

/* One step of size h from t for the block (y0 -> y0).  0 or -1. */
static int step(const mf_batch_kernel *k, const mf_implicit_opts *o, mf_block *b, mf_block_memory *mem, double t,
                double h, long *stats, int *bad)
{
    const int nb = b->nb, ns = k->ns;
    const size_t m = (size_t)ns * nb;
    const double g = (o->method == MF_SDIRK2) ? 1.0 - sqrt(0.5) : 1.0;
    const double gh = g * h;
    double *lu = mem->lu ? mem->lu : b->lu;
    int fresh = 0;
    if (!mem->lu || mem->gh != gh || mem->age >= o->max_jac_age) {
        refresh(k, b, lu, t, gh, stats);
        fresh = 1;
        mem->gh = mem->lu ? gh : 0.0;
        mem->age = 0;
    }
    for (int j = 0; j < ns; ++j) {
        const double aj = o->atol[j];
        const double *restrict yj = b->y0 + (size_t)j * nb;
        double *restrict wj = b->w + (size_t)j * nb;
        for (int c = 0; c < nb; ++c) wj[c] = 1.0 / (aj + o->rtol * fabs(yj[c]));
    }
    memcpy(b->base, b->y0, m * sizeof(double));
    const double *guess1 = b->y0;
    if (mem->fprev) {  /* y0 + gh f(end of the last step); zeros before the first */
        for (size_t i = 0; i < m; ++i) b->z1[i] = b->y0[i] + gh * mem->fprev[i];
        guess1 = b->z1;
    }
    if (stage(k, o, b, mem, lu, &fresh, guess1, t, t + gh, gh, stats, bad) < 0) return -1;
    if (o->method == MF_SDIRK2) {
        /* base = y0 + (1-g) h f(Z1),  f(Z1) = (Z1 - y0)/(g h);  Z1 is the guess for Z2 */
        const double c1 = (1.0 - g) / g;
        for (size_t i = 0; i < m; ++i) b->base[i] = b->y0[i] + c1 * (b->z[i] - b->y0[i]);
        for (size_t i = 0; i < m; ++i) b->z1[i] = b->base[i] + (b->z[i] - b->y0[i]);  /* y0 + h f(Z1) */
        if (stage(k, o, b, mem, lu, &fresh, b->z1, t, t + h, gh, stats, bad) < 0) return -1;
    }
    if (mem->fprev) {  /* f(y_new) from the last stage equation: (Z - base)/(gh) */
        const double r = 1.0 / gh;
        for (size_t i = 0; i < m; ++i) mem->fprev[i] = (b->z[i] - b->base[i]) * r;
    }
    memcpy(b->y0, b->z, m * sizeof(double));
    mem->age += 1;
    stats[MF_ST_STEPS] += 1;
    return 0;
}

/* Advance the block over [t, t+h]; on failure halve (recursively, with a fresh Jacobian). */
static int advance(const mf_batch_kernel *k, const mf_implicit_opts *o, mf_block *b, mf_block_memory *mem, double t,
                   double h, int depth, long *stats, double *t_fail, int *bad)
{
    const size_t m = (size_t)k->ns * b->nb;
    /* the block's own buffer for a full step; deeper (halved) levels need their own */
    double *save = depth == 0 ? b->save : malloc(m * sizeof(double));
    if (!save) return -1;
    memcpy(save, b->y0, m * sizeof(double));
    int rc = step(k, o, b, mem, t, h, stats, bad);
    if (rc < 0) {
        memcpy(b->y0, save, m * sizeof(double));
        if (depth < o->max_halvings) {
            stats[MF_ST_HALVINGS] += 1;
            rc = advance(k, o, b, mem, t, 0.5 * h, depth + 1, stats, t_fail, bad);
            if (rc == 0) rc = advance(k, o, b, mem, t + 0.5 * h, 0.5 * h, depth + 1, stats, t_fail, bad);
        } else {
            *t_fail = t;
        }
    }
    if (depth > 0) free(save);
    return rc;
}

/* Cells [c0, c1) of the full arrays, in blocks of cap from c0 (memory index (c0 + i cap)/cap), over
 * [t0, t0 + h] in nsub steps.  0 or -1 (with *t_fail, *cell_fail). */
static int advance_range(const mf_batch_kernel *k, const mf_implicit_opts *o, mf_block *b, int cap, int n, int c0,
                         int c1, double t0, double h, int nsub, double *y, const double *p, const double *u,
                         long *stats, double *t_fail, int *cell_fail, mf_block_memory *memory)
{
    const double hs = h / nsub;
    int rc = 0;
    for (int cb = c0; cb < c1 && rc == 0; cb += cap) {
        mf_block_memory scratch = {NULL, NULL, 0.0, 0, 1.0};
        mf_block_memory *mem = memory ? &memory[cb / cap] : &scratch;
        b->nb = (c1 - cb < cap) ? c1 - cb : cap;
        gather(b->y0, y, k->ns, n, cb, b->nb);
        if (k->np) gather(b->p, p, k->np, n, cb, b->nb);
        if (k->ni) gather(b->u, u, k->ni, n, cb, b->nb);
        for (int s = 0; s < nsub && rc == 0; ++s) {
            int bad = 0;
            rc = advance(k, o, b, mem, t0 + s * hs, hs, 0, stats, t_fail, &bad);
            if (rc < 0) *cell_fail = cb + bad;
        }
        scatter(y, b->y0, k->ns, n, cb, b->nb);
    }
    return rc;
}

static int cap_of(const mf_implicit_opts *o, int n) { return o->block > 0 && o->block < n ? o->block : n; }

int mf_implicit_advance(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, double t0, double h, int nsub,
                        double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail,
                        mf_block_memory *memory)
{
    if (n == 0) return 0;
    if (!(k->rhs && k->jac && k->factor && k->solve && k->ns > 0) || n < 0 || nsub <= 0) return -1;
    const int cap = cap_of(o, n);
    mf_block b;
    if (block_alloc(&b, k, cap) < 0) return -1;
    int rc = advance_range(k, o, &b, cap, n, 0, n, t0, h, nsub, y, p, u, stats, t_fail, cell_fail, memory);
    free(b.y0);
    return rc;
}

int mf_implicit_advance_segments(const mf_batch_kernel *k, const mf_implicit_opts *o, int n, int nseg,
                                 const int *start, const int *end, const double *t0, const double *h, int nsub,
                                 double *y, const double *p, const double *u, long *stats, double *t_fail,
                                 int *cell_fail, mf_block_memory *memory)
{
    if (n == 0 || nseg == 0) return 0;
    if (!(k->rhs && k->jac && k->factor && k->solve && k->ns > 0) || n < 0 || nsub <= 0) return -1;
    const int cap = cap_of(o, n);
    for (int i = 0; i < nseg; ++i)
        if (start[i] < 0 || end[i] > n || start[i] > end[i] || start[i] % cap) return -1;
    mf_block b;
    if (block_alloc(&b, k, cap) < 0) return -1;
    int rc = 0;
    for (int i = 0; i < nseg && rc == 0; ++i)
        if (h[i] > 0.0)
            rc = advance_range(k, o, &b, cap, n, start[i], end[i], t0[i], h[i], nsub, y, p, u, stats, t_fail,
                               cell_fail, memory);
    free(b.y0);
    return rc;
}

int mf_heun_advance(const mf_batch_kernel *k, int block, int n, double t0, double h, int nsub,
                    double *y, const double *p, const double *u, long *stats, double *t_fail, int *cell_fail)
{
    if (n == 0) return 0;
    if (!k->rhs || n < 0 || nsub <= 0) return -1;
    const int cap = block > 0 && block < n ? block : n;
    mf_block b;
    if (block_alloc(&b, k, cap) < 0) return -1;
    const double hs = h / nsub;
    int rc = 0;
    for (int c0 = 0; c0 < n && rc == 0; c0 += cap) {
        const int nb = b.nb = (n - c0 < cap) ? n - c0 : cap;
        const size_t m = (size_t)k->ns * nb;
        gather(b.y0, y, k->ns, n, c0, nb);
        if (k->np) gather(b.p, p, k->np, n, c0, nb);
        if (k->ni) gather(b.u, u, k->ni, n, c0, nb);
        for (int s = 0; s < nsub; ++s) {
            const double t = t0 + s * hs;
            k->rhs(nb, t, b.y0, b.p, b.u, b.f);
            for (size_t i = 0; i < m; ++i) b.z[i] = b.y0[i] + hs * b.f[i];
            k->rhs(nb, t + hs, b.z, b.p, b.u, b.d);
            for (size_t i = 0; i < m; ++i) b.y0[i] += 0.5 * hs * (b.f[i] + b.d[i]);
            stats[MF_ST_RHS_CELLS] += 2 * nb;
            stats[MF_ST_STEPS] += 1;
        }
        for (size_t i = 0; i < m; ++i) {
            if (!isfinite(b.y0[i])) {
                rc = -1;
                *t_fail = t0;
                *cell_fail = c0 + (int)(i % nb);
                break;
            }
        }
        scatter(y, b.y0, k->ns, n, c0, nb);
    }
    free(b.y0);
    return rc;
}
