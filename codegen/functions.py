"""Sympy functions of the IR that have no sympy equivalent we can use.

- :class:`IfElse` replaces ``sympy.Piecewise``: Piecewise canonicalises its
  conditions on every construction (``cond_i & ~cond_<i``), which turned the
  Shorten model's 9-pulse stimulus into a condition of ~100 kB and made
  substitution take minutes.  ``IfElse(c, a, b)`` is a plain ternary.
- :class:`ZOverExpm1` is ``z/(exp(z) - 1)``, finite and smooth at ``z = 0``
  (value 1); :class:`DZOverExpm1` is its derivative (value -1/2 at 0).  The
  singularity pass rewrites Hodgkin-Huxley/GHK removable singularities into
  them; the C printer maps them to helpers in the kernel preamble.
- :class:`PowInt` is ``b**n`` for a product ``b`` and a large integer ``n``,
  kept as one power: sympy distributes ``(y/K)**85`` into ``y**85 * K**-85``,
  whose factors overflow a double (``K**-85`` folded to ``inf``) where the
  power itself does not.
"""
from __future__ import annotations

import sympy as sp

POWINT_MIN = 9  # |n| below this: c**n of any coefficient a model carries stays inside double range


class PowInt(sp.Function):
    """``b**n``, ``n`` an integer, not distributed over the factors of ``b``."""

    nargs = 2

    @classmethod
    def eval(cls, b, n):
        if not b.is_Mul or (b.is_Number and n.is_Number):
            return b ** n
        return None

    def fdiff(self, argindex=1):
        b, n = self.args
        if argindex == 1:
            return n * PowInt(b, n - 1)
        raise sp.ArgumentIndexError(self, argindex)

    def _eval_evalf(self, prec):
        b = self.args[0].evalf(prec)
        return (b ** self.args[1]).evalf(prec) if b.is_Number else None

    def _eval_is_real(self):
        return self.args[0].is_real


def power(b, e):
    """``b**e`` as the lifter builds it: :class:`PowInt` where sympy would distribute a large integer power."""
    if e.is_Integer and abs(int(e)) >= POWINT_MIN and b.is_Mul:
        return PowInt(b, e)
    return b ** e


class IfElse(sp.Function):
    """``a if c else b``; ``c`` is a sympy relational or boolean."""

    nargs = 3

    @classmethod
    def eval(cls, c, a, b):
        if c is sp.true:
            return a
        if c is sp.false:
            return b
        if a == b:
            return a
        return None

    def _eval_derivative(self, s):
        c, a, b = self.args
        return IfElse(c, sp.diff(a, s), sp.diff(b, s))

    def _eval_is_real(self):
        return self.args[1].is_real and self.args[2].is_real


class ZOverExpm1(sp.Function):
    """``z / (exp(z) - 1)``, continued by 1 at ``z = 0``."""

    nargs = 1

    @classmethod
    def eval(cls, z):
        if z.is_zero:
            return sp.Integer(1)
        if z.is_Number:
            return z / sp.expm1(z) if hasattr(sp, "expm1") else z / (sp.exp(z) - 1)
        return None

    def fdiff(self, argindex=1):
        return DZOverExpm1(self.args[0])

    def _eval_evalf(self, prec):
        z = self.args[0]._eval_evalf(prec)
        if z is None:
            return None
        return (z / (sp.exp(z) - 1))._eval_evalf(prec) if z != 0 else sp.Float(1, prec)

    def _eval_is_real(self):
        return self.args[0].is_real


class DZOverExpm1(sp.Function):
    """Derivative of :class:`ZOverExpm1`: ``(exp(z)-1 - z exp(z)) / (exp(z)-1)**2``, -1/2 at 0."""

    nargs = 1

    @classmethod
    def eval(cls, z):
        if z.is_zero:
            return sp.Rational(-1, 2)
        return None

    def fdiff(self, argindex=1):
        z = sp.Dummy("z")
        expr = sp.diff((sp.exp(z) - 1 - z * sp.exp(z)) / (sp.exp(z) - 1) ** 2, z)
        return expr.subs(z, self.args[0])

    def _eval_is_real(self):
        return self.args[0].is_real


class Exp(sp.exp):
    """``exp`` that keeps its argument whole.

    sympy's ``exp(x + 2.0)`` evaluates to ``7.389*exp(x)``.  After constant
    folding that turns the Hund-Rudy model's ``exp(-9.97*(V + 44.6))`` into
    ``7.7e-194*exp(-9.97*V)``, which overflows to inf at rest (inf*0 = NaN in
    the Jacobian) where the original is finite.  The IR keeps exponents as the
    model wrote them.
    """

    @classmethod
    def eval(cls, arg):
        if arg.is_Add and not arg.is_number:
            return None
        return super().eval(arg)

    def _eval_evalf(self, prec):
        return sp.exp(self.args[0])._eval_evalf(prec)


class NlaSolveBase(sp.Function):
    """The root ``z`` of a model's scalar nonlinear algebraic loop ``R(z, a_1, ..., a_n) = 0``.

    One subclass per loop (:func:`nla_solver`) holds the residual in dummy
    symbols; the call's arguments are the known quantities ``a_i`` the loop
    depends on.  Its derivative is the implicit-function rule
    ``dz/da_i = -(dR/da_i) / (dR/dz)`` at the root, so the chain-rule
    Jacobian pass differentiates through the loop analytically.  The C printer
    emits a damped Newton iteration on ``R`` with the analytic ``dR/dz``.
    """

    residual: sp.Expr = None  # in z and params
    z: sp.Dummy = None
    params: tuple = ()
    guess: float = 0.0
    index: int = 0
    unknown: str = ""

    def fdiff(self, argindex=1):
        a = self.params[argindex - 1]
        sub = {self.z: self, **dict(zip(self.params, self.args))}
        return (-sp.diff(self.residual, a) / sp.diff(self.residual, self.z)).xreplace(sub)

    def _eval_evalf(self, prec):
        # all arguments numeric (a loop in constants only): solve numerically
        sub = dict(zip(self.params, self.args))
        if any(not v.is_number for v in sub.values()):
            return None
        r = self.residual.xreplace(sub)
        return sp.Float(sp.nsolve(r, self.z, self.guess, prec=max(prec, 30)), prec)

    def _eval_is_real(self):
        return True


def nla_solver(index: int, unknown, residual: sp.Expr, guess: float):
    """``NlaSolveBase`` subclass and call for the loop ``residual(unknown, ...) = 0``.

    Returns the call expression ``NlaSolve<index>(a_1, ..., a_n)`` whose
    arguments are the residual's other free symbols, in name order.
    """
    knowns = sorted(residual.free_symbols - {unknown}, key=lambda s: s.name)
    z = sp.Dummy("z")
    params = tuple(sp.Dummy(f"a{k}") for k in range(len(knowns)))
    r = residual.xreplace({unknown: z, **dict(zip(knowns, params))})
    cls = type(f"NlaSolve{index}", (NlaSolveBase,), {
        "residual": r, "z": z, "params": params, "guess": float(guess), "index": index,
        "unknown": unknown.name, "nargs": len(knowns),
    })
    return cls(*knowns)
