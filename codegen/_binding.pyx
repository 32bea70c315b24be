# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The Python face of every kernel module, compiled once with the package.

A generated kernel module is its C kernels (with the model's metadata, one
JSON string from ``<prefix>_metadata()``) plus a small Cython wrapper that
offers the kernels as PyCapsules (``c_functions()``); at import it calls
:func:`install` with the capsules and the parsed metadata, which
fills the module's namespace with the constants (``N_STATES``,
``STATE_NAMES``, ...) and the NumPy-facing functions (``rhs``,
``jacobian_values``, ``rhs_batch``, ...) defined here once, calling the
kernels through the capsules' function pointers.  The function types are
``kernel_abi.pxd``, written by the package build from ``codegen/abi.py``, as
for the runtime's C integrators; nothing here is per model, so a cold model
build compiles a few hundred lines of wrapper, not fifty thousand.

Each function checks array lengths, releases the GIL around the C call and
writes into ``out=`` when given (no allocation per call).
"""
import numpy as _np

from cpython.pycapsule cimport PyCapsule_GetPointer

from kernel_abi cimport (mf_dfdp_batch_fn, mf_dfdp_fn, mf_inputs_default_fn, mf_intermediates_fn, mf_jac_batch_fn,
                         mf_jac_fn, mf_lu_factor_batch_fn, mf_lu_solve_batch_fn, mf_output_derivatives_fn,
                         mf_outputs_fn, mf_rhs_batch_fn, mf_rhs_fn, mf_time_breakpoints_fn)

# the metadata keys a kernel module must carry (an entry built by an older myoforge may lack some)
REQUIRED = ("model", "source", "generator", "voi", "states", "parameters", "inputs", "outputs", "jac_indptr",
            "jac_indices", "dfdp_indptr", "dfdp_indices", "dout_indptr", "dout_indices", "parameters_in_breakpoints",
            "parameters_in_input_defaults", "time_breakpoints", "periodic_time_breakpoints", "time_breakpoint_owners",
            "periodic_breakpoint_owners", "unrecognised_time_switches", "intermediates", "lu_order", "roles",
            "role_candidates", "role_notes", "lu_nnz")


cdef inline void _check(const double[::1] a, Py_ssize_t n, str what) except *:
    if a.shape[0] != n:
        raise ValueError(f"{what} has length {a.shape[0]}, expected {n}")


cdef inline void _check_rows(const double[:, ::1] a, Py_ssize_t m, Py_ssize_t n, str what) except *:
    if a.shape[0] != m or a.shape[1] != n:
        raise ValueError(f"{what} must have shape ({m}, {n}), got ({a.shape[0]}, {a.shape[1]})")


cdef inline const double *_ptr(const double[::1] a) noexcept nogil:
    return &a[0] if a.shape[0] else NULL


cdef inline const double *_ptr2(const double[:, ::1] a) noexcept nogil:
    return &a[0, 0] if a.shape[0] and a.shape[1] else NULL


cdef void *_pointer(dict caps, str name) except NULL:
    return PyCapsule_GetPointer(caps[name], ("myoforge." + name).encode())


cdef class Kernels:
    """The kernels of one model, called through the module's capsules; its bound methods are the module's
    functions (``module.rhs`` is ``Kernels.rhs`` bound to that module's instance)."""
    cdef mf_rhs_fn _rhs
    cdef mf_jac_fn _jac
    cdef mf_outputs_fn _outputs
    cdef mf_inputs_default_fn _inputs_default
    cdef mf_rhs_batch_fn _rhs_batch
    cdef mf_jac_batch_fn _jac_batch
    cdef mf_lu_factor_batch_fn _lu_factor_batch
    cdef mf_lu_solve_batch_fn _lu_solve_batch
    cdef mf_time_breakpoints_fn _time_breakpoints
    cdef mf_intermediates_fn _intermediates
    cdef mf_dfdp_fn _dfdp
    cdef mf_dfdp_batch_fn _dfdp_batch
    cdef mf_output_derivatives_fn _output_derivatives
    cdef readonly int n_states, n_parameters, n_inputs, n_outputs, jac_nnz, lu_nnz, dfdp_nnz, dout_nnz
    cdef readonly int n_time_breakpoints, n_periodic_breakpoints, n_intermediates
    cdef readonly object default_p, zero_u, initial, jac_indptr, jac_indices, dfdp_indptr, dfdp_indices
    cdef readonly object dout_indptr, dout_indices
    cdef const double[::1] _p0, _u0  # the defaults as views: no buffer acquired per call for an omitted p, u

    def __init__(self, dict caps, dict meta):
        self._rhs = <mf_rhs_fn>_pointer(caps, "rhs")
        self._jac = <mf_jac_fn>_pointer(caps, "jac")
        self._outputs = <mf_outputs_fn>_pointer(caps, "outputs")
        self._inputs_default = <mf_inputs_default_fn>_pointer(caps, "inputs_default")
        self._rhs_batch = <mf_rhs_batch_fn>_pointer(caps, "rhs_batch")
        self._jac_batch = <mf_jac_batch_fn>_pointer(caps, "jac_batch")
        self._lu_factor_batch = <mf_lu_factor_batch_fn>_pointer(caps, "lu_factor_batch")
        self._lu_solve_batch = <mf_lu_solve_batch_fn>_pointer(caps, "lu_solve_batch")
        self._time_breakpoints = <mf_time_breakpoints_fn>_pointer(caps, "time_breakpoints")
        self._intermediates = <mf_intermediates_fn>_pointer(caps, "intermediates")
        self._dfdp = <mf_dfdp_fn>_pointer(caps, "dfdp")
        self._dfdp_batch = <mf_dfdp_batch_fn>_pointer(caps, "dfdp_batch")
        self._output_derivatives = <mf_output_derivatives_fn>_pointer(caps, "output_derivatives")
        self.n_states = len(meta["states"])
        self.n_parameters = len(meta["parameters"])
        self.n_inputs = len(meta["inputs"])
        self.n_outputs = len(meta["outputs"])
        self.jac_nnz = len(meta["jac_indices"])
        self.lu_nnz = meta["lu_nnz"]
        self.dfdp_nnz = len(meta["dfdp_indices"])
        self.dout_nnz = len(meta["dout_indices"])
        self.n_time_breakpoints = len(meta["time_breakpoints"])
        self.n_periodic_breakpoints = len(meta["periodic_time_breakpoints"])
        self.n_intermediates = len(meta["intermediates"])
        self.initial = _np.array([v["initial"] for v in meta["states"]], dtype=float)
        self.default_p = _np.array([v["default"] for v in meta["parameters"]], dtype=float)
        self.zero_u = _np.zeros(self.n_inputs)
        self._p0 = self.default_p
        self._u0 = self.zero_u
        self.jac_indptr = _readonly(meta["jac_indptr"])
        self.jac_indices = _readonly(meta["jac_indices"])
        self.dfdp_indptr = _readonly(meta["dfdp_indptr"])
        self.dfdp_indices = _readonly(meta["dfdp_indices"])
        self.dout_indptr = _readonly(meta["dout_indptr"])
        self.dout_indices = _readonly(meta["dout_indices"])

    def initial_state(self):
        """A new array holding the model's initial state."""
        return self.initial.copy()

    def default_parameters(self):
        """A new array holding the parameters' default values."""
        return self.default_p.copy()

    cdef inline void _point_args(self, const double[::1] y, const double[::1] p, const double[::1] u) except *:
        _check(y, self.n_states, "y")
        _check(p, self.n_parameters, "p")
        _check(u, self.n_inputs, "u")

    cdef object _point(self, mf_rhs_fn fn, double t, y, p, u, out, Py_ssize_t m):
        """A point kernel (rhs, jac, outputs, dfdp: one C type) writing ``m`` values; ``p``, ``u`` None: defaults."""
        cdef const double[::1] yy = y
        cdef const double[::1] pp = self._p0 if p is None else p
        cdef const double[::1] uu = self._u0 if u is None else u
        self._point_args(yy, pp, uu)
        if out is None:
            out = _np.empty(m)
        cdef double[::1] o = out
        _check(o, m, "out")
        if m == 0:
            return out
        with nogil:
            fn(t, _ptr(yy), _ptr(pp), _ptr(uu), &o[0])
        return out

    cdef object _batch(self, mf_rhs_batch_fn fn, double t, y, p, u, out, Py_ssize_t m):
        """A batch kernel (rhs, jac, dfdp of n cells: one C type) writing (``m``, n) values."""
        cdef const double[:, ::1] yy = y
        cdef const double[:, ::1] pp = p
        cdef const double[:, ::1] uu = u
        cdef int n = self._batch_shapes(yy, pp, uu)
        if out is None:
            out = _np.empty((m, n))
        cdef double[:, ::1] o = out
        _check_rows(o, m, n, "out")
        if n == 0 or m == 0:
            return out
        with nogil:
            fn(n, t, _ptr2(yy), _ptr2(pp), _ptr2(uu), &o[0, 0])
        return out

    def rhs(self, double t, y, p=None, u=None, out=None):
        """dy/dt at time ``t``; writes into ``out`` if given."""
        return self._point(self._rhs, t, y, p, u, out, self.n_states)

    def jacobian_values(self, double t, y, p=None, u=None, out=None):
        """The JAC_NNZ nonzero values of df/dy in CSR order (JAC_INDPTR, JAC_INDICES)."""
        return self._point(<mf_rhs_fn>self._jac, t, y, p, u, out, self.jac_nnz)

    def jacobian(self, double t, y, p=None, u=None, out=None):
        """df/dy as a dense (N_STATES, N_STATES) array; writes into ``out`` if given."""
        values = self.jacobian_values(t, y, p, u)
        if out is None:
            out = _np.zeros((self.n_states, self.n_states))
        else:
            out[...] = 0.0
        cdef double[:, ::1] o = out
        cdef const double[::1] v = values
        cdef const int[::1] indptr = self.jac_indptr
        cdef const int[::1] indices = self.jac_indices
        cdef int i, k
        for i in range(self.n_states):
            for k in range(indptr[i], indptr[i + 1]):
                o[i, indices[k]] = v[k]
        return out

    def outputs(self, double t, y, p=None, u=None, out=None):
        """The OUTPUT_NAMES variables at time ``t``."""
        return self._point(<mf_rhs_fn>self._outputs, t, y, p, u, out, self.n_outputs)

    def inputs_default(self, double t, p=None, out=None):
        """The model's own (built-in) values of the inputs at time ``t``, e.g. its stimulus."""
        cdef const double[::1] pp = self._p0 if p is None else p
        _check(pp, self.n_parameters, "p")
        if out is None:
            out = _np.empty(self.n_inputs)
        cdef double[::1] o = out
        _check(o, self.n_inputs, "out")
        if self.n_inputs == 0:
            return out
        with nogil:
            self._inputs_default(t, _ptr(pp), <double *>_ptr(o))
        return out

    def outputs_trajectory(self, t, y, p=None, u=None, out=None):
        """Outputs along a trajectory: row i of ``y`` (m, N_STATES) and ``u`` (m, N_INPUTS) at ``t[i]``."""
        cdef const double[::1] tt = t
        cdef const double[:, ::1] yy = y
        cdef Py_ssize_t m = tt.shape[0], i
        _check_rows(yy, m, self.n_states, "y")
        cdef const double[::1] pp = self._p0 if p is None else p
        _check(pp, self.n_parameters, "p")
        if u is None:
            u = _np.zeros((m, self.n_inputs))
        cdef const double[:, ::1] uu = u
        _check_rows(uu, m, self.n_inputs, "u")
        if out is None:
            out = _np.empty((m, self.n_outputs))
        cdef double[:, ::1] o = out
        _check_rows(o, m, self.n_outputs, "out")
        if m == 0 or self.n_outputs == 0:
            return out
        cdef int ns = self.n_states, ni = self.n_inputs
        with nogil:
            for i in range(m):
                self._outputs(tt[i], &yy[i, 0] if ns else NULL, _ptr(pp), &uu[i, 0] if ni else NULL, &o[i, 0])
        return out

    def inputs_default_trajectory(self, t, p=None, out=None):
        """The built-in input values at each of the times ``t``, shape (m, N_INPUTS)."""
        cdef const double[::1] tt = t
        cdef Py_ssize_t m = tt.shape[0], i
        cdef const double[::1] pp = self._p0 if p is None else p
        _check(pp, self.n_parameters, "p")
        if out is None:
            out = _np.empty((m, self.n_inputs))
        cdef double[:, ::1] o = out
        _check_rows(o, m, self.n_inputs, "out")
        if m == 0 or self.n_inputs == 0:
            return out
        with nogil:
            for i in range(m):
                self._inputs_default(tt[i], _ptr(pp), &o[i, 0])
        return out

    cdef int _batch_shapes(self, const double[:, ::1] y, const double[:, ::1] p, const double[:, ::1] u) except -1:
        cdef Py_ssize_t n = y.shape[1]
        if y.shape[0] != self.n_states:
            raise ValueError(f"y must have shape (N_STATES={self.n_states}, n), got ({y.shape[0]}, {n})")
        if p.shape[0] != self.n_parameters or p.shape[1] != n:
            raise ValueError(f"p must have shape ({self.n_parameters}, {n}), got ({p.shape[0]}, {p.shape[1]})")
        if u.shape[0] != self.n_inputs or u.shape[1] != n:
            raise ValueError(f"u must have shape ({self.n_inputs}, {n}), got ({u.shape[0]}, {u.shape[1]})")
        return n

    def rhs_batch(self, double t, y, p, u, out=None):
        """dy/dt of n cells, structure-of-arrays: y[j, c] is state j of cell c."""
        return self._batch(self._rhs_batch, t, y, p, u, out, self.n_states)

    def jacobian_batch(self, double t, y, p, u, out=None):
        """Jacobian values of n cells, shape (JAC_NNZ, n)."""
        return self._batch(<mf_rhs_batch_fn>self._jac_batch, t, y, p, u, out, self.jac_nnz)

    def lu_factor_batch(self, gamma, jv, out=None):
        """LU factors of I - gamma[c]*J for n cells (``jv`` of shape (JAC_NNZ, n)); shape (LU_NNZ, n)."""
        cdef const double[::1] g = gamma
        cdef const double[:, ::1] j = jv
        cdef int n = g.shape[0]
        _check_rows(j, self.jac_nnz, n, "jv")
        if out is None:
            out = _np.empty((self.lu_nnz, n))
        cdef double[:, ::1] o = out
        _check_rows(o, self.lu_nnz, n, "out")
        if n == 0 or self.lu_nnz == 0:
            return out
        with nogil:
            self._lu_factor_batch(n, &g[0], _ptr2(j), <double *>_ptr2(o))
        return out

    def lu_solve_batch(self, lu, x):
        """Overwrite ``x`` (N_STATES, n) with the solution of (I - gamma*J) z = x, given ``lu_factor_batch``'s
        factors."""
        cdef const double[:, ::1] f = lu
        cdef double[:, ::1] xx = x
        cdef int n = xx.shape[1]
        _check_rows(xx, self.n_states, n, "x")
        _check_rows(f, self.lu_nnz, n, "lu")
        if n == 0 or self.lu_nnz == 0:
            return
        with nogil:
            self._lu_solve_batch(n, &f[0, 0], &xx[0, 0])

    def intermediates(self, double t, y, p, u):
        """Every named intermediate (INTERMEDIATE_NAMES, dependency order) at one point: for failure reports."""
        cdef const double[::1] yy = y
        cdef const double[::1] pp = p
        cdef const double[::1] uu = u
        self._point_args(yy, pp, uu)
        out = _np.zeros(self.n_intermediates + 1)
        cdef double[::1] o = out
        with nogil:
            self._intermediates(t, _ptr(yy), _ptr(pp), _ptr(uu), &o[0])
        return out[:self.n_intermediates].copy()

    def time_breakpoints(self, p):
        """The model's own switch times at parameters ``p``: (finite times, (offset, period) rows).

        A periodic row stands for every ``offset + k*period``, ``k`` an integer."""
        cdef const double[::1] pp = p
        _check(pp, self.n_parameters, "p")
        cdef int nf = self.n_time_breakpoints, npd = self.n_periodic_breakpoints
        out = _np.zeros(nf + 2 * npd + 1)
        cdef double[::1] o = out
        with nogil:
            self._time_breakpoints(_ptr(pp), &o[0])
        return out[:nf].copy(), out[nf:nf + 2 * npd].reshape(-1, 2).copy()

    def dfdp_values(self, double t, y, p=None, u=None, out=None):
        """The DFDP_NNZ nonzero values of d rate / d parameter in CSC order (DFDP_INDPTR, DFDP_INDICES)."""
        return self._point(<mf_rhs_fn>self._dfdp, t, y, p, u, out, self.dfdp_nnz)

    def dfdp(self, double t, y, p=None, u=None):
        """d rate / d parameter as a dense (N_STATES, N_PARAMETERS) array."""
        values = self.dfdp_values(t, y, p, u)
        out = _np.zeros((self.n_states, self.n_parameters))
        ptr = self.dfdp_indptr
        for k in range(self.n_parameters):
            out[self.dfdp_indices[ptr[k]:ptr[k + 1]], k] = values[ptr[k]:ptr[k + 1]]
        return out

    def dfdp_batch(self, double t, y, p, u, out=None):
        """df/dp values of n cells, shape (DFDP_NNZ, n)."""
        return self._batch(<mf_rhs_batch_fn>self._dfdp_batch, t, y, p, u, out, self.dfdp_nnz)

    def output_derivatives(self, double t, y, p=None, u=None):
        """(d outputs / d states (N_OUTPUTS, N_STATES), d outputs / d parameters (N_OUTPUTS, N_PARAMETERS)),
        dense."""
        cdef const double[::1] yy = y
        cdef const double[::1] pp = self._p0 if p is None else p
        cdef const double[::1] uu = self._u0 if u is None else u
        self._point_args(yy, pp, uu)
        values = _np.empty(max(self.dout_nnz, 1))
        cdef double[::1] o = values
        if self.dout_nnz:
            with nogil:
                self._output_derivatives(t, _ptr(yy), _ptr(pp), _ptr(uu), &o[0])
        ns = self.n_states
        full = _np.zeros((self.n_outputs, ns + self.n_parameters))
        ptr = self.dout_indptr
        for i in range(self.n_outputs):
            full[i, self.dout_indices[ptr[i]:ptr[i + 1]]] = values[ptr[i]:ptr[i + 1]]
        return full[:, :ns].copy(), full[:, ns:].copy()


def _readonly(values):
    a = _np.array(values, dtype=_np.int32)
    a.setflags(write=False)
    return a


FUNCTIONS = ("initial_state", "default_parameters", "rhs", "jacobian_values", "jacobian", "outputs",
             "inputs_default", "outputs_trajectory", "inputs_default_trajectory", "rhs_batch", "jacobian_batch",
             "lu_factor_batch", "lu_solve_batch", "intermediates", "time_breakpoints", "dfdp_values", "dfdp",
             "dfdp_batch", "output_derivatives")


def install(dict namespace, dict caps, dict meta):
    """Fill a kernel module's ``namespace`` (its ``globals()``) from its capsules and metadata: the constants
    and the functions every kernel module offers (see :mod:`myoforge.codegen.printers.cython`)."""
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ImportError(f"kernel module {namespace.get('__name__')} was built by another myoforge (its metadata "
                          f"lacks {', '.join(missing)}): run 'myoforge cache clean --all' and build it again")
    k = Kernels(caps, meta)
    states, parameters, inputs, outputs = meta["states"], meta["parameters"], meta["inputs"], meta["outputs"]
    namespace.update(
        METADATA=meta,
        MODEL_NAME=meta["model"],
        SOURCE=meta["source"],
        GENERATOR=meta["generator"],
        VOI_NAME=meta["voi"]["name"],
        VOI_UNITS=meta["voi"]["units"],
        STATE_NAMES=tuple(v["name"] for v in states),
        STATE_UNITS=tuple(v["units"] for v in states),
        PARAMETER_NAMES=tuple(v["name"] for v in parameters),
        PARAMETER_UNITS=tuple(v["units"] for v in parameters),
        INPUT_NAMES=tuple(v["name"] for v in inputs),
        INPUT_UNITS=tuple(v["units"] for v in inputs),
        INPUT_HAS_DEFAULT=tuple(v["builtin"] for v in inputs),
        OUTPUT_NAMES=tuple(v["name"] for v in outputs),
        OUTPUT_UNITS=tuple(v["units"] for v in outputs),
        TIME_BREAKPOINTS=tuple(meta["time_breakpoints"]),
        PERIODIC_TIME_BREAKPOINTS=tuple(tuple(x) for x in meta["periodic_time_breakpoints"]),
        N_TIME_BREAKPOINTS=k.n_time_breakpoints,
        N_PERIODIC_BREAKPOINTS=k.n_periodic_breakpoints,
        # who owns each breakpoint: -1 the model's own equations, k the built-in equation of input k
        TIME_BREAKPOINT_OWNERS=tuple(meta["time_breakpoint_owners"]),
        PERIODIC_BREAKPOINT_OWNERS=tuple(meta["periodic_breakpoint_owners"]),
        UNRECOGNISED_TIME_SWITCHES=tuple(meta["unrecognised_time_switches"]),
        INTERMEDIATE_NAMES=tuple(meta["intermediates"]),
        # role -> name, kind, units, runtime_units, factor (runtime = factor * model), source
        ROLES=meta["roles"],
        ROLE_CANDIDATES=meta["role_candidates"],  # role not given -> [(name, units)] whose units would convert
        ROLE_NOTES=tuple(meta["role_notes"]),  # file annotations not usable as roles, and why
        N_STATES=k.n_states,
        N_PARAMETERS=k.n_parameters,
        N_INPUTS=k.n_inputs,
        N_OUTPUTS=k.n_outputs,
        JAC_NNZ=k.jac_nnz,
        LU_NNZ=k.lu_nnz,
        LU_ORDER=tuple(meta["lu_order"]),
        JAC_INDPTR=k.jac_indptr,
        JAC_INDICES=k.jac_indices,
        # d rate / d parameter, CSC over the parameters: rows DFDP_INDICES[DFDP_INDPTR[k]:DFDP_INDPTR[k + 1]]
        DFDP_NNZ=k.dfdp_nnz,
        DFDP_INDPTR=k.dfdp_indptr,
        DFDP_INDICES=k.dfdp_indices,
        # d output / d (states, parameters), CSR over the outputs; column j < N_STATES is a state, else a parameter
        DOUT_NNZ=k.dout_nnz,
        DOUT_INDPTR=k.dout_indptr,
        DOUT_INDICES=k.dout_indices,
        # parameters whose sensitivity the generated df/dp does not carry whole: they move a time breakpoint of
        # the model's own equations, or enter an input's built-in equation (a stimulus written into the model)
        PARAMETERS_IN_BREAKPOINTS=tuple(meta["parameters_in_breakpoints"]),
        PARAMETERS_IN_INPUT_DEFAULTS={name: tuple(v) for name, v in meta["parameters_in_input_defaults"].items()},
        KERNELS=k,
    )
    for name in FUNCTIONS:
        namespace[name] = getattr(k, name)
