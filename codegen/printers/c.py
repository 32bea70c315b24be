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
from .text import c_string_literals, comment_safe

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

#include <stdlib.h>

#ifndef MF_HELPERS
#define MF_HELPERS
/* The scratch of a split batch kernel's parts (printers/c.py, _emit_parts): at least size doubles, one
   buffer per thread, grown as needed and kept for the next call; NULL if out of memory. */
static inline double *mf_scratch(size_t size)
{
    static _Thread_local double *buf = NULL;
    static _Thread_local size_t cap = 0;
    if (size > cap) {
        double *b = (double *)realloc(buf, size * sizeof(double));
        if (!b) return NULL;
        buf = b;
        cap = size;
    }
    return buf;
}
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
    /* both sides, then a select: a call or a division under a condition stops gcc vectorising a batch loop */
    const double far = z/expm1(z);
    const double near = 1.0 - 0.5*z + z*z/12.0;
    return fabs(z) < 1e-5 ? near : far;
}
/* d/dz of z/(exp(z)-1), -1/2 at z = 0. */
#pragma omp declare simd notinbranch
static inline double mf_dzexpm1(double z)
{
    const double em = expm1(z);
    const double s = z/em;
    const double q_pos = 1.0/(-expm1(-z)), q_neg = exp(z)/em;  /* exp(z)/(exp(z)-1) without overflow */
    const double far = s*(1.0/z - (z > 0.0 ? q_pos : q_neg));
    const double near = -0.5 + z/6.0 - z*z*z/180.0;
    return fabs(z) < 1e-3 ? near : far;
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


# gcc's time on a straight-line function grows faster than its length (register allocation, the
# combiner, post-reload CSE; worst inside the vectorised cell loops: 1500 statements of a batch loop took
# 17 s, 350 took 0.6 s), and one model's kernel crashed cc1.  Longer kernels are emitted in parts.
SPLIT_SCALAR = 2000  # statements of a scalar kernel above which it is split
PART_SCALAR = 500
SPLIT_BATCH = 600  # statements of a vectorised cell loop above which it is split
PART_BATCH = 300
# lines of the straight-line LU factorisation or solve above which tables are used.  Shorten's 1300-line
# plan: as tables it compiles in a fraction of the 5.2 s of the straight-line function, gives the same bits,
# and ran faster in the fibre (a 20 ms fixed-step MURF, 2.37 -> 2.15 s CPU; AMD EPYC, gcc 12)
SPLIT_LU = 500
# operations of the one-cell LU (CVODE's Newton matrix) above which the tables serve it too: below, the
# table form's n == 1 branch calls straight-line scalar code (Shorten's 966 operations: the solve 4.5x
# faster than the table loop, about 0.3 s more gcc time)
SPLIT_LU_ONE = 6000
_INV, _SCALE, _UPDATE = 0, 1, 2  # LU plan operations


_BATCH_INDEX = re.compile(r"\b([ypu])\[(\d+)\]")  # a state, parameter or input in scalar C text
UNITS_MARKER = "myoforge translation units:"  # the first comment line after the banner says how many
MAX_UNITS = 4
UNIT_COST = 2500.0  # estimated ms of gcc time per translation unit before another one is opened


def _compile_cost(lines, simd: bool) -> float:
    """gcc's time on a block, roughly, in ms: per line about 3 ms in a vectorised cell loop, 0.4 ms
    in scalar code (measured on Shorten's kernels, -O3, this project's 2-core machine)."""
    return len(lines) * (3.0 if simd else 0.4)


def translation_units(costs) -> tuple[list, int]:
    """(unit of each block, number of units): blocks balanced over units by estimated compile time,
    largest first, so that the C compiler runs on the units in parallel (codegen/build.py)."""
    n_units = max(1, min(MAX_UNITS, math.ceil(sum(costs) / UNIT_COST)))
    load = [0.0] * n_units
    unit_of = [0] * len(costs)
    for k in sorted(range(len(costs)), key=lambda k: -costs[k]):
        u = min(range(n_units), key=load.__getitem__)
        unit_of[k] = u
        load[u] += costs[k]
    return unit_of, n_units


def _kernel_name(signature: str, prefix: str) -> str:
    return signature.split("(", 1)[0].split()[-1][len(prefix) + 1:]


def _arg_name(decl: str) -> str:
    """``p`` of the C parameter declaration ``const double *restrict p``."""
    return re.findall(r"[A-Za-z_][A-Za-z0-9_]*", decl)[-1]


class KernelSource:
    """Prints all kernels of one IR.  ``prefix`` names the C functions."""

    def __init__(self, ir, prefix: str):
        self.ir = ir
        self.prefix = prefix
        taken = {"t", "y", "p", "u", "n", "c", "dydt", "jv", "out", "dv", "mf_w"}
        self._texts = {}
        self._printer = None
        self._defs_by_symbol = None
        self._uses_scratch = False
        self.lu_one = []  # set by _lu_tables: the straight-line one-cell LU, a scalar block of its own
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

    def _text(self, e, batch: bool) -> str:
        """The C text of ``e``, printed once: the batch form differs from the scalar one only in how
        states, parameters and inputs are indexed (``y[3]`` -> ``y[3*n + c]``, see :meth:`_map`)."""
        text = self._texts.get(e)
        if text is None:
            if self._printer is None:
                self._printer = CKernelPrinter(self._map(False), nla_prefix=self.prefix)
            text = self._texts[e] = self._printer.doprint(e)
        return _BATCH_INDEX.sub(r"\1[\2*n + c]", text) if batch else text

    def _statements(self, results, batch: bool, grouped: bool = False):
        """``[(defined symbol or None, C statement, used intermediates)]`` computing ``results``.

        All intermediates first, in dependency order; or, ``grouped``, each
        result right after the intermediates it is the first to need (the
        order of a split kernel: fewer values live across its parts)."""
        defs = dependency_order(self._definitions(), [e for _, e in results])
        local = self.locals

        def define(s, e):
            ctype = "const int" if _is_logical(e) else "const double"
            return (s, f"{ctype} {local[s]} = {self._text(e, batch)};", sorted((d for d in e.free_symbols if d in local), key=local.get))

        def result(lhs, e):
            return (None, f"{lhs} = {self._text(e, batch)};", sorted((d for d in e.free_symbols if d in local), key=local.get))

        if not grouped:
            return [define(s, e) for s, e in defs] + [result(lhs, e) for lhs, e in results]
        order = {s: i for i, (s, _) in enumerate(defs)}
        expr = dict(defs)
        done, stmts = set(), []
        for lhs, e in results:
            need, stack = [], [d for d in e.free_symbols if d in order and d not in done]
            while stack:
                d = stack.pop()
                if d in done:
                    continue
                done.add(d)
                need.append(d)
                stack.extend(x for x in expr[d].free_symbols if x in order and x not in done)
            stmts += [define(d, expr[d]) for d in sorted(need, key=order.get)]
            stmts.append(result(lhs, e))
        return stmts

    def _body(self, results, batch: bool, indent: str):
        """Lines computing ``results`` = [(lhs C text template, expr)]."""
        return [indent + line for _, line, _ in self._statements(results, batch)]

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
        lines += [abi.metadata_signature(self.prefix) + ";"]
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

    def source(self, banner: str, header_name: str, metadata_json: str = "{}") -> str:
        """The kernel source; ``metadata_json`` (ASCII JSON) is what ``<prefix>_metadata()`` returns."""
        ir = self.ir
        sig = self.signatures()
        out = [f"/* {comment_safe(banner)} */", f'#include "{header_name}"', PREAMBLE]
        jac = ir.jacobian
        nnz = jac.nnz if jac is not None else 0
        indptr = jac.indptr(ir.n_states) if jac is not None else [0] * (ir.n_states + 1)
        indices = list(jac.cols) if jac is not None and nnz else [0]
        out.append("#if !defined(MF_TU) || MF_TU <= 0  /* the sparsity patterns: in unit 0 of several */")
        out.append(f"const int {self.prefix}_jac_indptr[{ir.n_states + 1}] = {{{', '.join(map(str, indptr))}}};")
        out.append(f"const int {self.prefix}_jac_indices[{max(nnz, 1)}] = {{{', '.join(map(str, indices))}}};")
        for name, ptr, idx in self._sensitivity_patterns():
            out.append(f"const int {self.prefix}_{name}_indptr[{len(ptr)}] = {{{', '.join(map(str, ptr))}}};")
            out.append(f"const int {self.prefix}_{name}_indices[{len(idx)}] = {{{', '.join(map(str, idx))}}};")
        out.append("/* the module's metadata, for the wrapper (codegen/printers/metadata.py) */")
        out.append(f"{abi.metadata_signature(self.prefix)}")
        out.append("{")
        out.append("    static const char text[] =")
        out += [f"        {piece}" for piece in c_string_literals(metadata_json)]
        out[-1] += ";"
        out.append("    return text;")
        out.append("}")
        out.append("#endif")
        out.append("")
        out += self._emit_nla()

        rhs = [(f"dydt[{i}]", e) for i, e in enumerate(ir.rates)]
        rhs_b = [(f"dydt[{i}*n + c]", e) for i, e in enumerate(ir.rates)]
        jv = [(f"jv[{k}]", e) for k, e in enumerate(jac.values)] if jac is not None else []
        jv_b = [(f"jv[{k}*n + c]", e) for k, e in enumerate(jac.values)] if jac is not None else []
        outs = [(f"out[{k}]", v.symbol) for k, v in enumerate(ir.outputs)]
        inter = [(f"out[{k}]", sym) for k, (sym, _) in enumerate(ir.assignments)]
        pv = list(jac.p_values) if jac is not None else []
        ov = list(jac.out_values) if jac is not None else []
        self.lu_one = []
        lu = self._emit_lu(sig["lu_factor_batch"], sig["lu_solve_batch"])
        if sig["lu_solve_batch"] in lu and not lu[0].startswith("/* LU plan as tables"):
            k = lu.index(sig["lu_solve_batch"])
            lu_blocks = [(lu[:k], True), (lu[k:], True)]
        else:
            lu_blocks = [(lu, True)]
        blocks = [  # (lines, vectorised cell loop?)
            (self._emit(sig["rhs"], rhs, False), False),
            (self._emit(sig["jac"], jv, False), False),
            (self._emit(sig["outputs"], outs, False), False),
            (self._emit_defaults(sig["inputs_default"]), False),
            (self._emit(sig["rhs_batch"], rhs_b, True), True),
            (self._emit(sig["jac_batch"], jv_b, True), True),
            *lu_blocks,
            *([(self.lu_one, False)] if self.lu_one else []),
            (self._emit_breakpoints(sig["time_breakpoints"]), False),
            (["/* every named intermediate, in dependency order: what a failure report looks through */"]
             + self._emit(sig["intermediates"], inter, False, attribute="MF_RARELY_CALLED"), False),
            (["/* d rate / d parameter (CSC over the declared parameters): forward sensitivities */"]
             + self._emit(sig["dfdp"], [(f"dv[{k}]", e) for k, e in enumerate(pv)], False), False),
            (self._emit(sig["dfdp_batch"], [(f"dv[{k}*n + c]", e) for k, e in enumerate(pv)], True), True),
            (["/* d output / d (states, parameters) (CSR over the outputs) */"]
             + self._emit(sig["output_derivatives"], [(f"dv[{k}]", e) for k, e in enumerate(ov)], False), False),
        ]
        unit_of, n_units = translation_units([_compile_cost(lines, simd) for lines, simd in blocks])
        if n_units == 1:
            return "\n".join(out + [line for lines, _ in blocks for line in lines]) + "\n"
        out.insert(1, f"/* {UNITS_MARKER} {n_units} */")
        out += ["#ifndef MF_TU", "#define MF_TU -1  /* -DMF_TU=k compiles unit k only; undefined: all of them */",
                "#endif", ""]
        for (lines, _), unit in zip(blocks, unit_of):
            out += [f"#if MF_TU < 0 || MF_TU == {unit}"] + lines + ["#endif", ""]
        return "\n".join(out) + "\n"

    def _emit_lu(self, factor_sig, solve_sig):
        """Factorisation and solve of I - gamma*J by the static plan: straight-line code in one cell
        loop, or, for a plan too long for the C compiler, the same operations as a table run one
        operation at a time over all cells (:meth:`_lu_tables`)."""
        lu = self.ir.lu
        if lu is None or self.ir.n_states == 0:
            return [factor_sig, "{", "    (void)n; (void)gamma; (void)jv; (void)lu;", "}", "",
                    solve_sig, "{", "    (void)n; (void)lu; (void)x;", "}", ""]
        index = lu.slot_map()
        from_jac = {s: k for k, s in enumerate(lu.jac_slot)}
        diag = set(lu.diag_slot)
        ops = []  # factorisation: (INV, d, d, d) d = 1/d; (SCALE, l, d, d) l *= d; (UPDATE, t, l, u) t -= l*u
        for piv, below, right in lu.steps():
            d = index[(piv, piv)]
            ops.append((_INV, d, d, d))
            for r in below:
                lrk = index[(r, piv)]
                ops.append((_SCALE, lrk, d, d))
                ops += [(_UPDATE, index[(r, cc)], lrk, index[(piv, cc)]) for cc in right]
        steps = lu.steps()
        solve = []  # (UPDATE, i, slot, j) x_i -= lu[slot]*x_j; (SCALE, i, slot, i) x_i *= lu[slot]
        for piv, below, _ in steps:  # forward: L z = x (unit diagonal)
            solve += [(_UPDATE, r, index[(r, piv)], piv) for r in below]
        for piv, _, right in reversed(steps):  # backward: U x = z
            solve += [(_UPDATE, piv, index[(piv, cc)], cc) for cc in right]
            solve.append((_SCALE, piv, index[(piv, piv)], piv))
        if 2 * lu.nnz + len(ops) > SPLIT_LU or 2 * self.ir.n_states + len(solve) > SPLIT_LU:
            return self._lu_tables(factor_sig, solve_sig, lu.nnz, from_jac, diag, ops, solve)
        a = [f"a{s}" for s in range(lu.nnz)]
        lines = [factor_sig, "{", "    #pragma omp simd", "    for (int c = 0; c < n; ++c) {",
                 "        const double g = gamma[c];"]
        for s in range(lu.nnz):
            k = from_jac.get(s)
            term = f"-g*jv[{k}*n + c]" if k is not None else ""
            if s in diag:
                term = "1.0" + (f" {term[0]} {term[1:]}" if term else "")
            lines.append(f"        double {a[s]} = {term or '0.0'};")
        for kind, t, l, u in ops:
            lines.append(f"        {a[t]} = 1.0/{a[t]};" if kind == _INV else
                         f"        {a[t]} *= {a[u]};" if kind == _SCALE else f"        {a[t]} -= {a[l]}*{a[u]};")
        lines += [f"        lu[{s}*n + c] = {a[s]};" for s in range(lu.nnz)]
        lines += ["    }", "}", ""]
        x = [f"x{i}" for i in range(self.ir.n_states)]
        lines += [solve_sig, "{", "    #pragma omp simd", "    for (int c = 0; c < n; ++c) {"]
        lines += [f"        double x{i} = x[{i}*n + c];" for i in range(self.ir.n_states)]
        for kind, i, slot, j in solve:  # x_i = (x_i - a*x_j - ...)*d, one operation a statement
            lines.append(f"        {x[i]} *= lu[{slot}*n + c];" if kind == _SCALE else
                         f"        {x[i]} -= lu[{slot}*n + c]*{x[j]};")
        lines += [f"        x[{i}*n + c] = x{i};" for i in range(self.ir.n_states)]
        lines += ["    }", "}", ""]
        return lines

    def _lu_tables(self, factor_sig, solve_sig, nnz, from_jac, diag, ops, solve):
        """The LU plan as tables of operations, each run as a vectorised loop over the cells.

        Used where the straight-line form is too long for the C compiler (a 2000-line cell loop took
        it minutes); the operations and their order are those of the straight-line form, so the
        results are the same to the last bit, at the price of reading and writing ``lu`` (or ``x``)
        once per operation instead of keeping the values in registers."""
        pre = self.prefix

        def table(name, values):
            return f"static const int {pre}_{name}[{max(len(values), 1)}] = {{{', '.join(map(str, values or [0]))}}};"

        jac_of = [from_jac.get(s, -1) for s in range(nnz)]
        one = nnz + len(ops) + len(solve) <= SPLIT_LU_ONE
        lines = [f"/* LU plan as tables ({len(ops)} factorisation and {len(solve)} solve operations): "
                 "too long to be straight-line code */",
                 table("lu_jac_of", jac_of), table("lu_is_diag", [int(s in diag) for s in range(nnz)]),
                 table("lu_op", [k for k, *_ in ops]), table("lu_op_t", [t for _, t, _, _ in ops]),
                 table("lu_op_l", [lv for _, _, lv, _ in ops]), table("lu_op_u", [u for *_, u in ops]),
                 table("lu_solve_op", [k for k, *_ in solve]), table("lu_solve_i", [i for _, i, _, _ in solve]),
                 table("lu_solve_slot", [sl for _, _, sl, _ in solve]), table("lu_solve_j", [j for *_, j in solve]),
                 "", *([f"void {pre}_lu_factor_one(const double g, const double *restrict jv, double *restrict lu);",
                        f"void {pre}_lu_solve_one(const double *restrict lu, double *restrict x);"] if one else []),
                 factor_sig, "{",
                 *([f"    if (n == 1) {{ {pre}_lu_factor_one(gamma[0], jv, lu); return; }}"] if one else []),
                 "    if (n == 1) {  /* one cell (CVODE's Newton matrix): the same operations, no cell loops */",
                 "        const double g = gamma[0];",
                 f"        for (int s = 0; s < {nnz}; ++s) {{",
                 f"            const int k = {pre}_lu_jac_of[s];",
                 f"            lu[s] = k >= 0 ? ({pre}_lu_is_diag[s] ? 1.0 - g*jv[k] : -g*jv[k]) "
                 f": ({pre}_lu_is_diag[s] ? 1.0 : 0.0);",
                 "        }",
                 f"        for (int o = 0; o < {len(ops)}; ++o) {{",
                 f"            double *t = lu + {pre}_lu_op_t[o];",
                 f"            switch ({pre}_lu_op[o]) {{",
                 f"            case {_INV}: *t = 1.0/(*t); break;",
                 f"            case {_SCALE}: *t *= lu[{pre}_lu_op_u[o]]; break;",
                 f"            default: *t -= lu[{pre}_lu_op_l[o]]*lu[{pre}_lu_op_u[o]]; break;",
                 "            }", "        }",
                 "        return;", "    }",
                 f"    for (int s = 0; s < {nnz}; ++s) {{",
                 f"        double *restrict a = lu + (long)s*n;",
                 f"        const int k = {pre}_lu_jac_of[s];",
                 f"        if (k >= 0 && {pre}_lu_is_diag[s]) {{",
                 "            const double *restrict j = jv + (long)k*n;",
                 "            #pragma omp simd",
                 "            for (int c = 0; c < n; ++c) a[c] = 1.0 - gamma[c]*j[c];",
                 "        } else if (k >= 0) {",
                 "            const double *restrict j = jv + (long)k*n;",
                 "            #pragma omp simd",
                 "            for (int c = 0; c < n; ++c) a[c] = -gamma[c]*j[c];",
                 "        } else {",
                 f"            const double v = {pre}_lu_is_diag[s] ? 1.0 : 0.0;",
                 "            for (int c = 0; c < n; ++c) a[c] = v;",
                 "        }", "    }",
                 f"    for (int o = 0; o < {len(ops)}; ++o) {{",
                 f"        double *t = lu + (long){pre}_lu_op_t[o]*n;",
                 f"        const double *l = lu + (long){pre}_lu_op_l[o]*n, *u = lu + (long){pre}_lu_op_u[o]*n;",
                 f"        switch ({pre}_lu_op[o]) {{",
                 f"        case {_INV}: for (int c = 0; c < n; ++c) t[c] = 1.0/t[c]; break;",
                 f"        case {_SCALE}: for (int c = 0; c < n; ++c) t[c] *= u[c]; break;",
                 f"        default: for (int c = 0; c < n; ++c) t[c] -= l[c]*u[c]; break;",
                 "        }", "    }", "}", "",
                 solve_sig, "{",
                 *([f"    if (n == 1) {{ {pre}_lu_solve_one(lu, x); return; }}"] if one else []),
                 "    if (n == 1) {",
                 f"        for (int o = 0; o < {len(solve)}; ++o) {{",
                 f"            const int i = {pre}_lu_solve_i[o], a = {pre}_lu_solve_slot[o];",
                 f"            if ({pre}_lu_solve_op[o] == {_SCALE}) x[i] *= lu[a];",
                 f"            else x[i] -= lu[a]*x[{pre}_lu_solve_j[o]];",
                 "        }",
                 "        return;", "    }",
                 f"    for (int o = 0; o < {len(solve)}; ++o) {{",
                 f"        double *xi = x + (long){pre}_lu_solve_i[o]*n;",
                 f"        const double *a = lu + (long){pre}_lu_solve_slot[o]*n, *xj = x + (long){pre}_lu_solve_j[o]*n;",
                 f"        if ({pre}_lu_solve_op[o] == {_SCALE}) {{",
                 "            for (int c = 0; c < n; ++c) xi[c] *= a[c];",
                 "        } else {",
                 "            for (int c = 0; c < n; ++c) xi[c] -= a[c]*xj[c];",
                 "        }", "    }", "}", ""]
        self.lu_one = self._lu_one(nnz, from_jac, diag, ops, solve) if one else []
        return lines

    def _lu_one(self, nnz, from_jac, diag, ops, solve):
        """The one-cell factorisation and solve as straight-line scalar code on ``lu`` and ``x`` in place:
        the table form's operations in its order (the same bits), without its loads of the tables and
        its branch per operation.  Scalar code is cheap for gcc, unlike the vectorised cell loops; a
        block of its own (external functions the tables' n == 1 branches call), so that the units are
        balanced by its scalar cost."""
        pre = self.prefix
        lines = [f"void {pre}_lu_factor_one(const double g, const double *restrict jv, double *restrict lu)",
                 "{"]
        for s in range(nnz):
            k = from_jac.get(s)
            value = (f"1.0 - g*jv[{k}]" if s in diag else f"-g*jv[{k}]") if k is not None else (
                "1.0" if s in diag else "0.0")
            lines.append(f"    lu[{s}] = {value};")
        for kind, t, l, u in ops:
            lines.append(f"    lu[{t}] = 1.0/lu[{t}];" if kind == _INV else
                         f"    lu[{t}] *= lu[{u}];" if kind == _SCALE else f"    lu[{t}] -= lu[{l}]*lu[{u}];")
        lines += ["}", "", f"void {pre}_lu_solve_one(const double *restrict lu, double *restrict x)", "{"]
        for kind, i, slot, j in solve:
            lines.append(f"    x[{i}] *= lu[{slot}];" if kind == _SCALE else f"    x[{i}] -= lu[{slot}]*x[{j}];")
        lines += ["}", ""]
        return lines

    def _emit(self, signature, results, batch, attribute=None):
        """A kernel computing ``results``: one function, or parts when it is too long for the C compiler."""
        name = _kernel_name(signature, self.prefix)
        stmts = self._statements(results, batch)
        if len(stmts) > (SPLIT_BATCH if batch else SPLIT_SCALAR):
            grouped = self._statements(results, batch, grouped=True)
            return self._emit_parts(name, signature, grouped, batch, attribute, len(results))
        lines = ([attribute] if attribute else []) + [signature, "{", "    (void)t; (void)y; (void)p; (void)u;"]
        if batch:
            lines.append("    #pragma omp simd")
            lines.append("    for (int c = 0; c < n; ++c) {")
            lines += ["        " + line for _, line, _ in stmts]
            lines.append("    }")
        else:
            lines += ["    " + line for _, line, _ in stmts]
        lines += ["}", ""]
        return lines

    def _emit_parts(self, name, signature, stmts, batch, attribute, n_results):
        """A long kernel as parts, each a function of its own, called in turn: the same statements in
        the same order.  An intermediate that a later part uses travels through the scratch array
        ``mf_w``: on the stack for a scalar kernel; for a batch kernel a row of ``n`` cells per
        intermediate in a per-thread buffer (:c:func:`mf_scratch`), each part a loop over the cells."""
        size = PART_BATCH if batch else PART_SCALAR
        parts = [stmts[i:i + size] for i in range(0, len(stmts), size)]
        where = {s: k for k, part in enumerate(parts) for s, _, _ in part if s is not None}
        slot = {}  # intermediate -> its row of mf_w, for those a later part uses
        for k, part in enumerate(parts):
            for _, _, used in part:
                for d in used:
                    if where[d] != k and d not in slot:
                        slot[d] = len(slot)
        # a batch kernel's scratch holds a row of n cells per intermediate, like the kernel's own arrays:
        # with any other stride (a tile's constant 64, or an argument) gcc's dependence analysis of these
        # accesses took 25 s on Shorten's Jacobian, 1.8 s with n
        at = (lambda k: f"mf_w[{k}*n + c]") if batch else (lambda k: f"mf_w[{k}]")
        args = abi.BY_NAME[name].args if batch else abi.BY_NAME[name].plain_args()
        extra = ", double *restrict mf_w"
        call = ", ".join(_arg_name(a) for a in args.split(",")) + ", mf_w"
        attrs = "noinline, cold, optimize(\"O1\")" if attribute else "noinline"
        lines = [f"/* {name}: {len(stmts)} statements in {len(parts)} parts, {len(slot)} intermediates passed "
                 "between them */"]
        names = []
        pad = "        " if batch else "    "
        for k, part in enumerate(parts):
            fn = f"{self.prefix}_{name}_part{k}"
            names.append(fn)
            lines += [f"static __attribute__(({attrs})) void {fn}({args}{extra})", "{",
                      "    (void)t; (void)y; (void)p; (void)u; (void)mf_w;"]
            if batch:
                lines += ["    #pragma omp simd", "    for (int c = 0; c < n; ++c) {"]
            imported = sorted({d for _, _, used in part for d in used if where[d] != k}, key=slot.get)
            for d in imported:
                ctype = "const int" if _is_logical(self._definition(d)) else "const double"
                lines.append(f"{pad}{ctype} {self.locals[d]} = {at(slot[d])};")
            for s, line, _ in part:
                lines.append(pad + line)
                if s in slot:
                    lines.append(f"{pad}{at(slot[s])} = {self.locals[s]};")
            lines += ["    }"] if batch else []
            lines += ["}", ""]
        if attribute:
            lines.append(attribute)
        lines += [signature, "{"]
        if batch:
            self._uses_scratch = True
            dest = _arg_name(args.split(",")[-1])
            lines += [f"    double *mf_w = mf_scratch((size_t){max(len(slot), 1)}*(size_t)n);",
                      f"    if (!mf_w) {{  /* out of memory: NaN results, which the integrator reports */",
                      f"        for (long k = 0; k < {n_results}L*n; ++k) {dest}[k] = NAN;",
                      "        return;", "    }"]
        else:
            lines.append(f"    double mf_w[{max(len(slot), 1)}];")
        lines += [f"    {fn}({call});" for fn in names]
        lines += ["}", ""]
        return lines

    def _definition(self, s):
        if self._defs_by_symbol is None:
            self._defs_by_symbol = dict(self._definitions())
        return self._defs_by_symbol[s]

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
