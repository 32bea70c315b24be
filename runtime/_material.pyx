# cython: language_level=3, boundscheck=False, wraparound=False
"""The generated constitutive kernel (codegen/material.py), over NumPy arrays."""
import numpy as np

cdef extern from "material_thesis.h" nogil:
    void mf_material_thesis(int n, const double *C6, const double *p, const double *a0, const double *A1,
                            const double *A2, const double *prm, double *S6, double *CC)


def thesis(const double[:, ::1] C6, const double[::1] p, const double[:, ::1] a0, const double[::1] A1,
           const double[::1] A2, const double[::1] prm):
    """S (n, 6) and CC (n, 6, 6) in Voigt order at n points (see codegen/material.py)."""
    cdef int n = C6.shape[0]
    if C6.shape[1] != 6 or a0.shape[0] != n or a0.shape[1] != 3 or p.shape[0] != n or A1.shape[0] != n \
            or A2.shape[0] != n or prm.shape[0] != 7:
        raise ValueError("C6 (n, 6), p (n,), a0 (n, 3), A1 (n,), A2 (n,), prm (7,)")
    S = np.empty((n, 6))
    CC = np.empty((n, 6, 6))
    cdef double[:, ::1] s = S
    cdef double[:, :, ::1] c = CC
    if n == 0:
        return S, CC
    with nogil:
        mf_material_thesis(n, &C6[0, 0], &p[0], &a0[0, 0], &A1[0], &A2[0], &prm[0], &s[0, 0], &c[0, 0, 0])
    return S, CC
