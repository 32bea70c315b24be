"""The C kernel printer: IR -> one C99 source file and its header.

Kernel ABI: the functions ``P_<name>`` of :data:`..abi.KERNELS` (``P`` is
the module prefix), e.g. ``void P_rhs(double t, const double *y, const
double *p, const double *u, double *dydt)``, and the sparsity arrays
``P_jac_indptr``/``P_jac_indices``, ``P_dfdp_indptr``/``P_dfdp_indices`` and
``P_dout_indptr``/``P_dout_indices``.

``dfdp`` gives d rate / d parameter of the declared parameters in CSC order
(``P_dfdp_indptr`` over parameters, ``P_dfdp_indices`` the rows), and
``output_derivatives`` d output / d (states, parameters) in CSR order over the
outputs (column ``j < N_STATES`` is state ``j``, ``N_STATES + k`` parameter
``k``): the pieces of forward sensitivities and of output sensitivities.

``lu_factor_batch`` factorises ``I - gamma[c]*J`` of each cell (``jv`` from
``jac_batch``) into ``lu`` (LU_NNZ values per cell, SoA) by the static plan of
:mod:`..passes.sparse_lu`, as straight-line code; ``lu_solve_batch``
overwrites ``x`` (SoA, like ``y``) with the solution of ``(I - gamma*J) z = x``.

Batch arrays are structure-of-arrays: state ``j`` of cell ``c`` is
``y[j*n + c]`` (likewise ``p``, ``u``, ``dydt``; Jacobian entry ``k`` is
``jv[k*n + c]``).  The cell loop carries ``#pragma omp simd`` and the math
functions are declared with GCC's ``simd`` attribute so gcc vectorises it
with glibc's libmvec (``-fopenmp-simd -lmvec``).
"""
from __future__ import annotations

import math
import re

import sympy as sp
from sympy.printing.c import C99CodePrinter

from ..errors import CodegenError
from ..functions import NlaSolveBase
from .. import abi
from ..ir import dependency_order

PREAMBLE = r"""
#if defined(MYOFORGE_SIMD_MATH) && defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(__FAST_MATH__)
/* glibc's <math.h> declares the libmvec vector variants of exp, log, pow, ...
   (with GCC's simd attribute) only under __FAST_MATH__.  We want those
   declarations, so gcc can vectorise the batch loops, without -ffast-math's
   change of semantics: define the macro around the include only. */
#define __FAST_MATH__ 1
#include <math.h>
#undef __FAST_MATH__
#else
#include <math.h>
#endif

#ifndef MF_HELPERS
#define MF_HELPERS
/* The debug evaluation (<prefix>_intermediates) runs only after a failure: compile it cheaply. */
#if defined(__GNUC__) && !defined(__clang__)
#define MF_RARELY_CALLED __attribute__((cold, optimize("O1")))
#else
#define MF_RARELY_CALLED
#endif
/* z/(exp(z)-1), continued by 1 at z = 0 (Hodgkin-Huxley / GHK singularities). */
#pragma omp declare simd notinbranch
static inline double mf_zexpm1(double z)
{
    if (fabs(z) < 1e-5) return 1.0 - 0.5*z + z*z/12.0;
    return z/expm1(z);
}
/* d/dz of z/(exp(z)-1), -1/2 at z = 0. */
#pragma omp declare simd notinbranch
static inline double mf_dzexpm1(double z)
{
    if (fabs(z) < 1e-3) return -0.5 + z/6.0 - z*z*z/180.0;
    double s = z/expm1(z);
    double q = z > 0.0 ? 1.0/(-expm1(-z)) : exp(z)/expm1(z);  /* exp(z)/(exp(z)-1) without overflow */
    return s*(1.0/z - q);
}
#endif
"""


def c_identifier(name: str, taken: set) -> str:
    """A C identifier derived from ``name``, unique within ``taken`` (which it updates)."""
    base = "v_" + re.sub(r"[^A-Za-z0-9_]", "_", name.encode("ascii", "replace").decode("ascii"))
    base = re.sub(r"_+", "_", base)[:60]
    ident, k = base, 1
    while ident in taken:
        ident = f"{base}_{k}"
        k += 1
    taken.add(ident)
    return ident


def comment_safe(text: str) -> str:
    """Text that can stand inside a C block comment."""
    return re.sub(r"[^A-Za-z0-9_./ \[\]();,:=+-]", "?", text).replace("*/", "?/")


class CKernelPrinter(C99CodePrinter):
    """C99 printer with symbol mapping and the IR's own functions."""

    def __init__(self, symbol_map: dict, settings=None, nla_prefix: str = "mf"):
        super().__init__(settings or {"strict": True})
        self.symbol_map = symbol_map
        self.nla_prefix = nla_prefix

    def _print_Symbol(self, expr):
        try:
            return self.symbol_map[expr]
        except KeyError:
            raise ValueError(f"symbol {expr.name!r} has no C binding") from None

    def _print_Dummy(self, expr):
        return self._print_Symbol(expr)

    def _print_IfElse(self, expr):
        c, a, b = expr.args
        return f"(({self._print(c)}) ? ({self._print(a)}) : ({self._print(b)}))"

    def _print_Exp(self, expr):
        return f"exp({self._print(expr.args[0])})"

    def _print_NlaSolveBase(self, expr):
        args = ", ".join(self._print(a) for a in expr.args)
        return f"{self.nla_prefix}_nla{expr.index}({args})"

    def _print_PowInt(self, expr):
        b, n = expr.args
        return f"pow({self._print(b)}, {self._literal(float(n), n)})"

    def _print_ZOverExpm1(self, expr):
        return f"mf_zexpm1({self._print(expr.args[0])})"

    def _print_DZOverExpm1(self, expr):
        return f"mf_dzexpm1({self._print(expr.args[0])})"

    def _print_BooleanTrue(self, expr):
        return "1"

    def _print_BooleanFalse(self, expr):
        return "0"

    def _print_NaN(self, expr):
        return "NAN"

    def _print_Infinity(self, expr):
        return "INFINITY"

    def _print_NegativeInfinity(self, expr):
        return "-INFINITY"

    def _literal(self, value: float, expr) -> str:
        if not math.isfinite(value):  # never an identifier 'inf' in C
            raise CodegenError(f"the number {expr} is beyond the range of a C double")
        return repr(value)

    def _print_Float(self, expr):
        return self._literal(float(expr), expr)

    def _print_Rational(self, expr):
        return f"({self._literal(float(expr.p), expr)}/{self._literal(float(expr.q), expr)})"

    def _print_Integer(self, expr):
        return f"{int(expr)}.0" if abs(int(expr)) < 2**53 else self._literal(float(expr), expr)

    def _print_Mod(self, expr):
        a, b = expr.args
        return f"fmod({self._print(a)}, {self._print(b)})"

    def _print_sign(self, expr):
        a = self._print(expr.args[0])
        return f"(({a}) > 0.0 ? 1.0 : (({a}) < 0.0 ? -1.0 : 0.0))"


def _is_logical(expr) -> bool:
    return expr is sp.true or expr is sp.false or isinstance(
        expr, (sp.logic.boolalg.BooleanFunction, sp.core.relational.Relational)
    )


class KernelSource:
    """Prints all kernels of one IR.  ``prefix`` names the C functions."""

    def __init__(self, ir, prefix: str):
        self.ir = ir
        self.prefix = prefix
        taken = {"t", "y", "p", "u", "n", "c", "dydt", "jv", "out"}
        self.locals = {}
        for s, _ in ir.assignments:
            self.locals[s] = c_identifier(s.name, taken)
        if ir.jacobian is not None:
            for s, _ in ir.jacobian.derivatives:
                self.locals[s] = c_identifier(s.name, taken)

    def _map(self, batch: bool) -> dict:
        ir = self.ir
        m = dict(self.locals)
        idx = "*n + c]" if batch else "]"
        m[ir.voi.symbol] = "t"
        for j, v in enumerate(ir.states):
            m[v.symbol] = f"y[{j}{idx}"
        for j, v in enumerate(ir.parameters):
            m[v.symbol] = f"p[{j}{idx}"
        for j, v in enumerate(ir.inputs):
            m[v.symbol] = f"u[{j}{idx}"
        for sym, value in ir.constants.items():  # constants kept unfolded (fold_constants: range)
            m[sym] = f"({value!r})"
        return m

    def _definitions(self):
        defs = list(self.ir.assignments)
        if self.ir.jacobian is not None:
            defs += list(self.ir.jacobian.derivatives)
        return defs

    def _body(self, results, batch: bool, indent: str):
        """Lines computing ``results`` = [(lhs C text template, expr)]."""
        printer = CKernelPrinter(self._map(batch), nla_prefix=self.prefix)
        defs = dependency_order(self._definitions(), [e for _, e in results])
        lines = []
        for s, e in defs:
            ctype = "const int" if _is_logical(e) else "const double"
            lines.append(f"{indent}{ctype} {self.locals[s]} = {printer.doprint(e)};")
        for lhs, e in results:
            lines.append(f"{indent}{lhs} = {printer.doprint(e)};")
        return lines

    def signatures(self) -> dict:
        """``{kernel name: C signature}`` of every kernel, from the one ABI table (:mod:`..abi`)."""
        return {k.name: abi.c_signature(self.prefix, k.name) for k in abi.KERNELS}

    def header(self, banner: str) -> str:
        ir = self.ir
        nnz = ir.jacobian.nnz if ir.jacobian is not None else 0
        guard = self.prefix.upper() + "_H"
        lines = [f"/* {comment_safe(banner)} */", f"#ifndef {guard}", f"#define {guard}", ""]
        lines += [
            f"#define {self.prefix.upper()}_N_STATES {ir.n_states}",
            f"#define {self.prefix.upper()}_N_PARAMETERS {len(ir.parameters)}",
            f"#define {self.prefix.upper()}_N_INPUTS {len(ir.inputs)}",
            f"#define {self.prefix.upper()}_N_OUTPUTS {len(ir.outputs)}",
            f"#define {self.prefix.upper()}_JAC_NNZ {nnz}",
            f"#define {self.prefix.upper()}_DFDP_NNZ {ir.jacobian.p_nnz if ir.jacobian is not None else 0}",
            f"#define {self.prefix.upper()}_DOUT_NNZ {ir.jacobian.out_nnz if ir.jacobian is not None else 0}",
            f"#define {self.prefix.upper()}_LU_NNZ {ir.lu.nnz if ir.lu is not None else 0}",
            f"#define {self.prefix.upper()}_N_TIME_BREAKPOINTS {len(ir.breakpoints)}",
            f"#define {self.prefix.upper()}_N_PERIODIC_BREAKPOINTS {len(ir.periodic_breakpoints)}",
            "",
        ]
        lines += [sig + ";" for sig in self.signatures().values()]
        lines += [f"extern const int {self.prefix}_jac_indptr[{ir.n_states + 1}];",
                  f"extern const int {self.prefix}_jac_indices[{max(nnz, 1)}];"]
        for name, ptr, idx in self._sensitivity_patterns():
            lines += [f"extern const int {self.prefix}_{name}_indptr[{len(ptr)}];",
                      f"extern const int {self.prefix}_{name}_indices[{len(idx)}];"]
        lines += ["", "#endif", ""]
        return "\n".join(lines)

    def _sensitivity_patterns(self):
        """(name, pointers, indices) of df/dp (CSC over parameters) and d output/d(y, p) (CSR over outputs)."""
        ir, jac = self.ir, self.ir.jacobian
        n_p, n_o = len(ir.parameters), len(ir.outputs)
        if jac is None:
            return [("dfdp", [0] * (n_p + 1), [0]), ("dout", [0] * (n_o + 1), [0])]
        return [("dfdp", jac.pointers(jac.p_cols, n_p), list(jac.p_rows) or [0]),
                ("dout", jac.pointers(jac.out_rows, n_o), list(jac.out_cols) or [0])]

    def source(self, banner: str, header_name: str) -> str:
        ir = self.ir
        sig = self.signatures()
        out = [f"/* {comment_safe(banner)} */", f'#include "{header_name}"', PREAMBLE]
        jac = ir.jacobian
        nnz = jac.nnz if jac is not None else 0
        indptr = jac.indptr(ir.n_states) if jac is not None else [0] * (ir.n_states + 1)
        indices = list(jac.cols) if jac is not None and nnz else [0]
        out.append(f"const int {self.prefix}_jac_indptr[{ir.n_states + 1}] = {{{', '.join(map(str, indptr))}}};")
        out.append(f"const int {self.prefix}_jac_indices[{max(nnz, 1)}] = {{{', '.join(map(str, indices))}}};")
        for name, ptr, idx in self._sensitivity_patterns():
            out.append(f"const int {self.prefix}_{name}_indptr[{len(ptr)}] = {{{', '.join(map(str, ptr))}}};")
            out.append(f"const int {self.prefix}_{name}_indices[{len(idx)}] = {{{', '.join(map(str, idx))}}};")
        out.append("")
        out += self._emit_nla()

        rhs = [(f"dydt[{i}]", e) for i, e in enumerate(ir.rates)]
        rhs_b = [(f"dydt[{i}*n + c]", e) for i, e in enumerate(ir.rates)]
        jv = [(f"jv[{k}]", e) for k, e in enumerate(jac.values)] if jac is not None else []
        jv_b = [(f"jv[{k}*n + c]", e) for k, e in enumerate(jac.values)] if jac is not None else []
        outs = [(f"out[{k}]", v.symbol) for k, v in enumerate(ir.outputs)]
        out += self._emit(sig["rhs"], rhs, False)
        out += self._emit(sig["jac"], jv, False)
        out += self._emit(sig["outputs"], outs, False)
        out += self._emit_defaults(sig["inputs_default"])
        out += self._emit(sig["rhs_batch"], rhs_b, True)
        out += self._emit(sig["jac_batch"], jv_b, True)
        out += self._emit_lu(sig["lu_factor_batch"], sig["lu_solve_batch"])
        out += self._emit_breakpoints(sig["time_breakpoints"])
        inter = [(f"out[{k}]", sym) for k, (sym, _) in enumerate(ir.assignments)]
        out += ["/* every named intermediate, in dependency order: what a failure report looks through */",
                "MF_RARELY_CALLED"] + self._emit(sig["intermediates"], inter, False)
        pv = list(jac.p_values) if jac is not None else []
        ov = list(jac.out_values) if jac is not None else []
        out += ["/* d rate / d parameter (CSC over the declared parameters): forward sensitivities */"]
        out += self._emit(sig["dfdp"], [(f"dv[{k}]", e) for k, e in enumerate(pv)], False)
        out += self._emit(sig["dfdp_batch"], [(f"dv[{k}*n + c]", e) for k, e in enumerate(pv)], True)
        out += ["/* d output / d (states, parameters) (CSR over the outputs) */"]
        out += self._emit(sig["output_derivatives"], [(f"dv[{k}]", e) for k, e in enumerate(ov)], False)
        return "\n".join(out) + "\n"

    def _emit_lu(self, factor_sig, solve_sig):
        """Straight-line factorisation and solve of I - gamma*J by the static plan."""
        lu = self.ir.lu
        if lu is None or self.ir.n_states == 0:
            return [factor_sig, "{", "    (void)n; (void)gamma; (void)jv; (void)lu;", "}", "",
                    solve_sig, "{", "    (void)n; (void)lu; (void)x;", "}", ""]
        index = lu.slot_map()
        from_jac = {s: k for k, s in enumerate(lu.jac_slot)}
        diag = set(lu.diag_slot)
        a = [f"a{s}" for s in range(lu.nnz)]
        lines = [factor_sig, "{", "    #pragma omp simd", "    for (int c = 0; c < n; ++c) {",
                 "        const double g = gamma[c];"]
        for s in range(lu.nnz):
            k = from_jac.get(s)
            term = f"-g*jv[{k}*n + c]" if k is not None else ""
            if s in diag:
                term = "1.0" + (f" {term[0]} {term[1:]}" if term else "")
            lines.append(f"        double {a[s]} = {term or '0.0'};")
        for piv, below, right in lu.steps():
            d = index[(piv, piv)]
            lines.append(f"        {a[d]} = 1.0/{a[d]};")
            for r in below:
                lrk = index[(r, piv)]
                lines.append(f"        {a[lrk]} *= {a[d]};")
                for cc in right:
                    lines.append(f"        {a[index[(r, cc)]]} -= {a[lrk]}*{a[index[(piv, cc)]]};")
        for s in range(lu.nnz):
            lines.append(f"        lu[{s}*n + c] = {a[s]};")
        lines += ["    }", "}", ""]

        steps = lu.steps()
        lines += [solve_sig, "{", "    #pragma omp simd", "    for (int c = 0; c < n; ++c) {"]
        for i in range(self.ir.n_states):
            lines.append(f"        double x{i} = x[{i}*n + c];")
        for piv, below, _ in steps:  # forward: L z = x (unit diagonal)
            for r in below:
                lines.append(f"        x{r} -= lu[{index[(r, piv)]}*n + c]*x{piv};")
        for piv, _, right in reversed(steps):  # backward: U x = z
            acc = "".join(f" - lu[{index[(piv, cc)]}*n + c]*x{cc}" for cc in right)
            lines.append(f"        x{piv} = (x{piv}{acc})*lu[{index[(piv, piv)]}*n + c];")
        for i in range(self.ir.n_states):
            lines.append(f"        x[{i}*n + c] = x{i};")
        lines += ["    }", "}", ""]
        return lines

    def _emit(self, signature, results, batch):
        lines = [signature, "{"]
        lines += ["    (void)t; (void)y; (void)p; (void)u;"]
        if batch:
            lines.append("    #pragma omp simd")
            lines.append("    for (int c = 0; c < n; ++c) {")
            lines += self._body(results, True, "        ")
            lines.append("    }")
        else:
            lines += self._body(results, False, "    ")
        lines += ["}", ""]
        return lines

    def _nla_loops(self) -> list:
        """The NlaSolveBase classes the kernels call, by loop index."""
        found = {}
        for _, e in self._definitions():
            for call in e.atoms(NlaSolveBase):
                found[call.index] = type(call)
        for e in self.ir.rates:
            for call in e.atoms(NlaSolveBase):
                found[call.index] = type(call)
        return [found[k] for k in sorted(found)]

    def _emit_nla(self) -> list[str]:
        """Per algebraic loop: residual, its derivative and a damped Newton iteration.

        The last root (per thread) is the next start, so a solve along a
        trajectory takes one or two iterations; from the model's guess if that
        fails.  Converged when the step is below 1e-13 relative; NaN if
        Newton fails from both starts (the integrator then reports the time
        and state)."""
        lines = []
        for cls in self._nla_loops():
            k, pre = cls.index, f"{self.prefix}_nla{cls.index}"
            names = {cls.z: "z", **{a: f"a{i}" for i, a in enumerate(cls.params)}}
            printer = CKernelPrinter(names, nla_prefix=self.prefix)
            params = "".join(f", double a{i}" for i in range(len(cls.params)))
            call = "".join(f", a{i}" for i in range(len(cls.params)))
            lines += [
                f"/* algebraic loop {k}: the root of R(z) = 0 for {comment_safe(cls.unknown)} */",
                f"static double {pre}_r(double z{params})",
                "{", f"    return {printer.doprint(cls.residual)};", "}",
                f"static double {pre}_dr(double z{params})",
                "{", f"    return {printer.doprint(sp.diff(cls.residual, cls.z))};", "}",
                f"static double {pre}_newton(double z{params})",
                "{",
                f"    double r = {pre}_r(z{call});",
                "    for (int it = 0; it < 100 && isfinite(r); ++it) {",
                "        if (r == 0.0) return z;",
                f"        const double dr = {pre}_dr(z{call});",
                "        if (!isfinite(dr) || dr == 0.0) break;",
                "        const double step = r / dr;",
                "        double lam = 1.0, zn = z - step, rn = NAN;",
                "        for (int h = 0; h < 40; ++h) {",
                "            zn = z - lam * step;",
                f"            rn = {pre}_r(zn{call});",
                "            if (isfinite(rn) && fabs(rn) <= fabs(r)) break;",
                "            lam *= 0.5;",
                "        }",
                "        if (!isfinite(rn)) break;",
                "        z = zn;",
                "        r = rn;",
                "        if (fabs(lam * step) <= 1e-13 * fabs(z) + 1e-300) return z;",
                "    }",
                "    return NAN;",
                "}",
                f"static double {pre}({params[2:] or 'void'})",
                "{",
                f"    static _Thread_local double last = {cls.guess!r};",
                f"    double z = {pre}_newton(last{call});",
                f"    if (!isfinite(z)) z = {pre}_newton({cls.guess!r}{call});",
                "    if (isfinite(z)) last = z;",
                "    return z;",
                "}",
                "",
            ]
        return lines

    def _emit_breakpoints(self, signature):
        """The finite breakpoints, then (offset, period) per periodic family, from the parameters."""
        ir = self.ir
        printer = CKernelPrinter(self._map(False), nla_prefix=self.prefix)
        values = list(ir.breakpoints) + [e for pair in ir.periodic_breakpoints for e in pair]
        lines = [signature, "{", "    (void)p; (void)out;"]
        for k, e in enumerate(values):
            lines.append(f"    out[{k}] = {printer.doprint(sp.sympify(e))};")
        lines += ["}", ""]
        return lines

    def _emit_defaults(self, signature):
        ir = self.ir
        printer = CKernelPrinter(self._map(False), nla_prefix=self.prefix)
        lines = [signature, "{", "    (void)t; (void)p; (void)u;"]
        for k, (v, e) in enumerate(zip(ir.inputs, ir.input_defaults)):
            value = e if e is not None else sp.Float(v.value or 0.0)
            lines.append(f"    u[{k}] = {printer.doprint(value)};")
        lines += ["}", ""]
        return lines
