"""Find the times at which piecewise expressions in the variable of integration switch.

The runtime stops and restarts the integrator at every breakpoint, so no step
straddles a stimulus edge (a step-size controller can step over a 0.5 ms pulse
and never see it).  Two kinds are found:

* **finite** breakpoints: a relational ``g(t) op h(t)`` whose difference is
  linear in ``t`` gives one time, ``t = -b/a``;
* **periodic** families ``offset + k * period`` (all integers ``k``): the
  periodic stimulus most CellML files write with ``floor`` or ``rem``, e.g.
  ``t - start - floor((t - start)/period)*period <= duration``.  A ``floor``
  (``ceiling``, ``frac``, ``Mod``) of an argument linear in ``t`` jumps every
  ``1/|a|``: that is one family; with the floor held at an integer ``K`` the
  difference is linear in ``t`` and its root is linear in ``K``: a second
  family (the pulse's other edge).  A spurious member of a family (a root that
  lies outside its floor's interval) only cuts the span once more: harmless.

Breakpoints are kept as expressions in the parameters (computed constants
substituted), so a parameter changed at run time moves its breakpoints: the
C printer emits ``<prefix>_time_breakpoints(p, out)``.  A relational in time
that fits neither form is reported in ``ir.warnings`` (the integration is then
not cut there), never dropped silently.
"""
from __future__ import annotations

import sympy as sp

_K = sp.Dummy("K", integer=True)


def _linear(expr, t):
    """``(a, b)`` with ``expr == a*t + b`` and ``a``, ``b`` free of ``t``, else None."""
    a = sp.diff(expr, t)
    if t in a.free_symbols or a.has(sp.Derivative, sp.Subs):
        return None
    b = sp.expand(expr - a * t)
    if t in b.free_symbols:
        return None
    return a, b


def _floors_of(expr):
    """``expr`` with ``Mod``/``frac``/``ceiling`` written through ``floor``."""
    def mod(x, y):
        return x - y * sp.floor(x / y)

    expr = expr.replace(lambda e: isinstance(e, sp.Mod), lambda e: mod(*e.args))
    expr = expr.replace(lambda e: isinstance(e, sp.frac), lambda e: e.args[0] - sp.floor(e.args[0]))
    expr = expr.replace(lambda e: isinstance(e, sp.ceiling), lambda e: -sp.floor(-e.args[0]))
    return expr


def _classify(diff, t):
    """(finite roots, periodic (offset, period) pairs) of ``diff(t) = 0``, or None if not understood."""
    diff = _floors_of(diff)
    floors = [f for f in diff.atoms(sp.floor) if t in f.free_symbols]
    if not floors:
        lin = _linear(diff, t)
        if lin is None or lin[0] == 0:
            return None
        return [-lin[1] / lin[0]], []
    finite, periodic = [], []
    for f in floors:
        lin = _linear(f.args[0], t)
        if lin is None or lin[0] == 0 or any(t in g.free_symbols for g in f.args[0].atoms(sp.floor)):
            return None
        a, b = lin
        periodic.append((-b / a, sp.Abs(1 / a)))  # the floor itself jumps here
    if len(floors) == 1:
        lin = _linear(diff.xreplace({floors[0]: _K}), t)
        if lin is None or lin[0] == 0:
            return None
        root = -lin[1] / lin[0]
        step = sp.diff(root, _K)
        if _K in step.free_symbols:
            return None
        origin = root.subs(_K, 0)
        if step == 0:
            finite.append(origin)
        else:
            periodic.append((origin, sp.Abs(step)))
    return finite, periodic


def _time_constant_map(ir, symbols):
    """Assignments that depend on no state, input or time, among ``symbols`` and the assignments they depend
    on (the conditions' own symbols: inlining every assignment took 8 s on a 145-state model)."""
    t = ir.voi.symbol
    varying = {t} | {v.symbol for v in ir.states} | {v.symbol for v in ir.inputs}
    defs = dict(ir.assignments)
    wanted, todo = set(), [s for s in symbols if s in defs]
    while todo:
        sym = todo.pop()
        if sym not in wanted:
            wanted.add(sym)
            todo.extend(s for s in defs[sym].free_symbols if s in defs)
    subs: dict = {}
    for sym, expr in ir.assignments:  # in dependency order: what an assignment uses comes before it
        if sym in wanted:
            e = expr.xreplace(subs)
            if not (e.free_symbols & varying):
                subs[sym] = e
    return subs


def _relationals(ir):
    """(owner, relational): owner -1 for the model's own equations, k for input k's built-in equation
    (whose switches apply only while that input follows its built-in equation)."""
    rel = sp.core.relational.Relational
    for _, e in ir.assignments:
        for r in e.atoms(rel):
            yield -1, r
    for e in ir.rates:
        for r in e.atoms(rel):
            yield -1, r
    for k, e in enumerate(ir.input_defaults):
        if e is not None:
            for r in e.atoms(rel):
                yield k, r


def _order(item):
    owner, e = item[0], item[1]
    return (owner, 0, float(e), "") if e.is_number else (owner, 1, 0.0, str(e))


def find_time_breakpoints(ir):
    t = ir.voi.symbol
    allowed = {t} | {v.symbol for v in ir.parameters}
    relationals = set(_relationals(ir))
    consts = _time_constant_map(ir, set().union(*[r.free_symbols for _, r in relationals]))
    finite: dict = {}
    periodic: dict = {}
    warnings = set()
    for owner, rel in relationals:
        diff = (rel.lhs - rel.rhs).xreplace(consts)
        if t not in diff.free_symbols:
            continue
        if not diff.free_symbols <= allowed:
            continue  # depends on a state or an input: a state event, not a time switch
        found = _classify(diff, t)
        if found is None:
            warnings.add(f"a switch in time was not recognised, so the integration is not cut there "
                         f"(a step may straddle it): {rel}")
            continue
        for r in found[0]:
            finite.setdefault((owner, sp.srepr(r)), (owner, r))
        for off, per in found[1]:
            periodic.setdefault((owner, sp.srepr(off), sp.srepr(per)), (owner, off, per))
    ordered = sorted(finite.values(), key=_order)
    fams = sorted(periodic.values(), key=lambda op: (op[0], str(op[1:])))
    return ir.replace(
        breakpoints=tuple(e for _, e in ordered),
        breakpoint_owners=tuple(o for o, _ in ordered),
        periodic_breakpoints=tuple((off, per) for _, off, per in fams),
        periodic_owners=tuple(o for o, _, _ in fams),
        warnings=ir.warnings + tuple(sorted(warnings)),
        unrecognised_switches=tuple(sorted(warnings)),
    )


def evaluate_breakpoints(ir):
    """The breakpoints at the parameters' default values: (finite floats, [(offset, period)])."""
    values = {v.symbol: v.value for v in ir.parameters} | dict(ir.constants)  # constants kept unfolded
    finite = [float(sp.sympify(e).xreplace(values)) for e in ir.breakpoints]
    periodic = [(float(sp.sympify(o).xreplace(values)), float(sp.sympify(p).xreplace(values)))
                for o, p in ir.periodic_breakpoints]
    return finite, periodic
