/* The serial N_Vector's hot operations, compiled with the kernels' flags.

   A Shorten cell spends about half of CVODE's time in the serial vector's operations on its 56 states
   (benchmarks/cell.py under perf): the WRMS norm, the linear sums of the Nordsieck prediction and the
   fused linear combinations.  Debian's libsundials 6.4.1 is built without optimisation (its
   N_VProd_Serial keeps every value on the stack), so these loops run one element at a time, through
   memory, and the norm's sum waits on one addition per element.  SUNDIALS lets
   a vector's operations be replaced (the ops table of N_Vector); `mf_fast_vector_ops` replaces these
   few in a serial vector's table, and every clone CVODE makes of that vector inherits them.

   Each replacement computes every element as the serial vector does (the same operations in the same
   order, so the same bits; -ffp-contract=off keeps a*x + b*y from becoming an FMA), except the WRMS
   norm, whose sum of squares is split into four partial sums: it differs from SUNDIALS' in round-off.
   Where the arguments alias in a way the element-wise form would read differently from the serial
   vector's vector-by-vector loops, the serial vector's own operation is called. */
#include <math.h>
#include <string.h>

#include <nvector/nvector_serial.h>

#include "cvode_vector.h"

/* z = a x + b y, as the serial vector's special cases round it: a (x + y) where a == b, a (x - y)
   where a == -b (x + y, x - y, y - x and -(x + y) among them), else a x + b y. */
static void linear_sum(realtype a, N_Vector x, realtype b, N_Vector y, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x), *yd = NV_DATA_S(y);
    realtype *zd = NV_DATA_S(z);
    if (a == b)
        for (sunindextype j = 0; j < n; ++j) zd[j] = a * (xd[j] + yd[j]);
    else if (a == -b)
        for (sunindextype j = 0; j < n; ++j) zd[j] = a * (xd[j] - yd[j]);
    else
        for (sunindextype j = 0; j < n; ++j) zd[j] = a * xd[j] + b * yd[j];
}

static void scale(realtype c, N_Vector x, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = c * xd[j];
}

static void constant(realtype c, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = c;
}

static void absolute(N_Vector x, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = fabs(xd[j]);
}

static void inverse(N_Vector x, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = 1.0 / xd[j];
}

static void add_constant(N_Vector x, realtype b, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = xd[j] + b;
}

static void product(N_Vector x, N_Vector y, N_Vector z)
{
    const sunindextype n = NV_LENGTH_S(z);
    const realtype *xd = NV_DATA_S(x), *yd = NV_DATA_S(y);
    realtype *zd = NV_DATA_S(z);
    for (sunindextype j = 0; j < n; ++j) zd[j] = xd[j] * yd[j];
}

/* sqrt(sum_j (x_j w_j)^2 / n), the sum in four interleaved partial sums */
static realtype wrms_norm(N_Vector x, N_Vector w)
{
    const sunindextype n = NV_LENGTH_S(x);
    const realtype *xd = NV_DATA_S(x), *wd = NV_DATA_S(w);
    realtype s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    sunindextype j = 0;
    for (; j + 4 <= n; j += 4) {
        const realtype p0 = xd[j] * wd[j], p1 = xd[j + 1] * wd[j + 1];
        const realtype p2 = xd[j + 2] * wd[j + 2], p3 = xd[j + 3] * wd[j + 3];
        s0 += p0 * p0; s1 += p1 * p1; s2 += p2 * p2; s3 += p3 * p3;
    }
    for (; j < n; ++j) { const realtype p = xd[j] * wd[j]; s0 += p * p; }
    return sqrt(((s0 + s1) + (s2 + s3)) / (realtype)n);
}

/* z = sum_i c_i X_i, each element c_0 x_0 + c_1 x_1 + ... in that order */
static int linear_combination(int nvec, realtype *c, N_Vector *X, N_Vector z)
{
    if (nvec == 1) { scale(c[0], X[0], z); return 0; }
    if (nvec == 2) { linear_sum(c[0], X[0], c[1], X[1], z); return 0; }
    for (int i = 1; i < nvec; ++i)
        if (X[i] == z) return N_VLinearCombination_Serial(nvec, c, X, z);
    const sunindextype n = NV_LENGTH_S(z);
    realtype *zd = NV_DATA_S(z);
    const realtype *x0 = NV_DATA_S(X[0]);
    for (sunindextype j = 0; j < n; ++j) zd[j] = c[0] * x0[j];
    for (int i = 1; i < nvec; ++i) {
        const realtype ci = c[i], *xi = NV_DATA_S(X[i]);
        for (sunindextype j = 0; j < n; ++j) zd[j] += ci * xi[j];
    }
    return 0;
}

/* Z_i = a_i x + Y_i */
static int scale_add_multi(int nvec, realtype *a, N_Vector x, N_Vector *Y, N_Vector *Z)
{
    for (int i = 0; i < nvec; ++i)
        if (Z[i] == x) return N_VScaleAddMulti_Serial(nvec, a, x, Y, Z);
    const sunindextype n = NV_LENGTH_S(x);
    const realtype *xd = NV_DATA_S(x);
    for (int i = 0; i < nvec; ++i) {
        const realtype ai = a[i], *yd = NV_DATA_S(Y[i]);
        realtype *zd = NV_DATA_S(Z[i]);
        for (sunindextype j = 0; j < n; ++j) zd[j] = ai * xd[j] + yd[j];
    }
    return 0;
}

/* Z_i = c_i X_i */
static int scale_vector_array(int nvec, realtype *c, N_Vector *X, N_Vector *Z)
{
    for (int i = 0; i < nvec; ++i) scale(c[i], X[i], Z[i]);
    return 0;
}

void mf_fast_vector_ops(N_Vector v)
{
    v->ops->nvlinearsum = linear_sum;
    v->ops->nvscale = scale;
    v->ops->nvconst = constant;
    v->ops->nvabs = absolute;
    v->ops->nvinv = inverse;
    v->ops->nvaddconst = add_constant;
    v->ops->nvprod = product;
    v->ops->nvwrmsnorm = wrms_norm;
    v->ops->nvlinearcombination = linear_combination;
    v->ops->nvscaleaddmulti = scale_add_multi;
    v->ops->nvscalevectorarray = scale_vector_array;
}

/* ------------------------------------------------------------------------------------------------
   Self-check against the serial vector's own operations (tests/test_cell.py): every replaced
   operation on the same inputs, over the coefficient cases the serial vector treats specially (1,
   -1, a == b, a == -b, 0) and the aliasings CVODE uses (z = x, z = y, Z = Y).  Returns the number of
   elements whose bits differ; *norm_rel gets the largest relative difference of the WRMS norm. */

static double next_value(unsigned long long *s)
{
    *s = *s * 6364136223846793005ULL + 1442695040888963407ULL;
    return ((double)(*s >> 11) / 9007199254740992.0 - 0.5) * 8.0;
}

static long count_differences(N_Vector a, N_Vector b)
{
    long bad = 0;
    for (sunindextype j = 0; j < NV_LENGTH_S(a); ++j)
        if (memcmp(&NV_Ith_S(a, j), &NV_Ith_S(b, j), sizeof(double)) != 0) ++bad;
    return bad;
}

long mf_vector_ops_check(int n, unsigned long long seed, double *norm_rel)
{
    enum { NV = 6 };
    SUNContext ctx = NULL;
    if (SUNContext_Create(NULL, &ctx) != 0) return -1;
    N_Vector x[NV], y[NV], r[NV], m[NV];  /* inputs; results of SUNDIALS' operations (r) and ours (m) */
    for (int i = 0; i < NV; ++i) {
        x[i] = N_VNew_Serial(n, ctx); y[i] = N_VNew_Serial(n, ctx);
        r[i] = N_VNew_Serial(n, ctx); m[i] = N_VNew_Serial(n, ctx);
        for (int j = 0; j < n; ++j) { NV_Ith_S(x[i], j) = next_value(&seed); NV_Ith_S(y[i], j) = next_value(&seed); }
    }
    long bad = 0;
    *norm_rel = 0.0;
#define SAME(dst, src) memcpy(NV_DATA_S(dst), NV_DATA_S(src), sizeof(double) * (size_t)n)
    const double coef[][2] = {{1, 1}, {1, -1}, {-1, 1}, {-1, -1}, {0.3, 0.3}, {0.3, -0.3}, {2.5, 1}, {1, 2.5},
                              {-1, 2.5}, {2.5, -1}, {0.7, 1.9}, {0, 1.9}, {0, 0}};
    for (size_t k = 0; k < sizeof coef / sizeof coef[0]; ++k) {
        const double a = coef[k][0], b = coef[k][1];
        N_VLinearSum_Serial(a, x[0], b, y[0], r[0]); linear_sum(a, x[0], b, y[0], m[0]);
        bad += count_differences(r[0], m[0]);
        SAME(r[0], y[0]); SAME(m[0], y[0]);  /* z = y */
        N_VLinearSum_Serial(a, x[0], b, r[0], r[0]); linear_sum(a, x[0], b, m[0], m[0]);
        bad += count_differences(r[0], m[0]);
        SAME(r[0], x[0]); SAME(m[0], x[0]);  /* z = x */
        N_VLinearSum_Serial(a, r[0], b, y[0], r[0]); linear_sum(a, m[0], b, y[0], m[0]);
        bad += count_differences(r[0], m[0]);
        N_VScale_Serial(a, x[0], r[0]); scale(a, x[0], m[0]); bad += count_differences(r[0], m[0]);
        SAME(r[0], x[0]); SAME(m[0], x[0]);
        N_VScale_Serial(b, r[0], r[0]); scale(b, m[0], m[0]); bad += count_differences(r[0], m[0]);
        N_VConst_Serial(a, r[0]); constant(a, m[0]); bad += count_differences(r[0], m[0]);
        N_VAddConst_Serial(x[0], b, r[0]); add_constant(x[0], b, m[0]); bad += count_differences(r[0], m[0]);
    }
    N_VAbs_Serial(x[0], r[0]); absolute(x[0], m[0]); bad += count_differences(r[0], m[0]);
    N_VInv_Serial(x[0], r[0]); inverse(x[0], m[0]); bad += count_differences(r[0], m[0]);
    N_VProd_Serial(x[0], y[0], r[0]); product(x[0], y[0], m[0]); bad += count_differences(r[0], m[0]);
    {
        const double ref = N_VWrmsNorm_Serial(x[0], y[0]), ours = wrms_norm(x[0], y[0]);
        *norm_rel = fabs(ours - ref) / ref;
    }
    double c[NV] = {1.0, -0.4, 2.5, 1.0, -1.0, 0.125};
    for (int nvec = 1; nvec <= NV; ++nvec)
        for (int first = 0; first < 2; ++first) {  /* c_0 = 1, then c_0 != 1 */
            c[0] = first ? 0.75 : 1.0;
            N_VLinearCombination_Serial(nvec, c, x, r[0]); linear_combination(nvec, c, x, m[0]);
            bad += count_differences(r[0], m[0]);
            N_Vector Xr[NV], Xm[NV];  /* z = X_0 */
            SAME(r[0], x[0]); SAME(m[0], x[0]);
            Xr[0] = r[0]; Xm[0] = m[0];
            for (int i = 1; i < nvec; ++i) { Xr[i] = x[i]; Xm[i] = x[i]; }
            N_VLinearCombination_Serial(nvec, c, Xr, r[0]); linear_combination(nvec, c, Xm, m[0]);
            bad += count_differences(r[0], m[0]);
        }
    for (int nvec = 1; nvec <= NV; ++nvec) {
        N_VScaleAddMulti_Serial(nvec, c, x[0], y, r); scale_add_multi(nvec, c, x[0], y, m);
        for (int i = 0; i < nvec; ++i) bad += count_differences(r[i], m[i]);
        for (int i = 0; i < nvec; ++i) { SAME(r[i], y[i]); SAME(m[i], y[i]); }  /* Z = Y */
        N_VScaleAddMulti_Serial(nvec, c, x[0], r, r); scale_add_multi(nvec, c, x[0], m, m);
        for (int i = 0; i < nvec; ++i) bad += count_differences(r[i], m[i]);
        N_VScaleVectorArray_Serial(nvec, c, x, r); scale_vector_array(nvec, c, x, m);
        for (int i = 0; i < nvec; ++i) bad += count_differences(r[i], m[i]);
    }
#undef SAME
    for (int i = 0; i < NV; ++i) { N_VDestroy(x[i]); N_VDestroy(y[i]); N_VDestroy(r[i]); N_VDestroy(m[i]); }
    SUNContext_Free(&ctx);
    return bad;
}
