/* The serial N_Vector's hot operations compiled with the kernels' flags (cvode_vector.c). */
#ifndef MF_CVODE_VECTOR_H
#define MF_CVODE_VECTOR_H

#include <sundials/sundials_nvector.h>

/* Replace the hot operations in a serial vector's ops table; its clones inherit them. */
void mf_fast_vector_ops(N_Vector v);

/* Each replaced operation against the serial vector's own on random vectors of length n: the number
   of elements whose bits differ (-1: no SUNDIALS context); *norm_rel, the WRMS norm's relative difference. */
long mf_vector_ops_check(int n, unsigned long long seed, double *norm_rel);

#endif
