"""Stage 2: analysed libcellml model -> sympy IR.

Walks each analysed equation's AST (libcellml's ``AnalyserEquationAst``) into
a sympy expression.  Unit conversion factors that libcellml's analyser
inserted are part of the AST and so part of the IR.  Every symbol is named
``component/variable`` after the variable libcellml chose to represent its
equivalence set.
"""
from __future__ import annotations

import math

import libcellml
import sympy as sp

from .errors import CellMLError, Issue, UnsupportedModelError
from .functions import Exp, IfElse, nla_solver, power
from .frontend import AnalysedModel, find_variable
from .ir import ModelIR, Var, dependency_order, topological_sort

A = libcellml.AnalyserEquationAst.Type
EQ = libcellml.AnalyserEquation.Type
VT = libcellml.AnalyserVariable.Type


def symbol(qname: str) -> sp.Symbol:
    """The IR symbol for ``component/variable``."""
    return sp.Symbol(qname, real=True)


def qname_of(variable: libcellml.Variable) -> str:
    parent = variable.parent()
    return f"{parent.name() if parent is not None else ''}/{variable.name()}"


_UNARY = {
    A.EXP: Exp, A.LN: sp.log, A.ABS: sp.Abs, A.FLOOR: sp.floor, A.CEILING: sp.ceiling,
    A.SIN: sp.sin, A.COS: sp.cos, A.TAN: sp.tan, A.SEC: sp.sec, A.CSC: sp.csc, A.COT: sp.cot,
    A.SINH: sp.sinh, A.COSH: sp.cosh, A.TANH: sp.tanh, A.SECH: sp.sech, A.CSCH: sp.csch,
    A.COTH: sp.coth, A.ASIN: sp.asin, A.ACOS: sp.acos, A.ATAN: sp.atan, A.ASEC: sp.asec,
    A.ACSC: sp.acsc, A.ACOT: sp.acot, A.ASINH: sp.asinh, A.ACOSH: sp.acosh, A.ATANH: sp.atanh,
    A.ASECH: sp.asech, A.ACSCH: sp.acsch, A.ACOTH: sp.acoth, A.NOT: sp.Not,
}
_RELATION = {A.EQ: sp.Eq, A.NEQ: sp.Ne, A.LT: sp.Lt, A.LEQ: sp.Le, A.GT: sp.Gt, A.GEQ: sp.Ge}
_LOGIC = {A.AND: sp.And, A.OR: sp.Or, A.XOR: sp.Xor}


def parse_number(text: str) -> sp.Expr:
    value = float(text)
    if math.isfinite(value) and value == int(value) and abs(value) < 2**53 and "." not in text and "e" not in text.lower():
        return sp.Integer(int(value))
    return sp.Float(repr(value), 17) if math.isfinite(value) else (sp.oo if value > 0 else -sp.oo)


def _is_logical(expr) -> bool:
    return expr is sp.true or expr is sp.false or isinstance(
        expr, (sp.logic.boolalg.BooleanFunction, sp.core.relational.Relational)
    )


class AstLifter:
    """Translate libcellml equation ASTs to sympy, resolving variables."""

    def __init__(self, analysed: AnalysedModel, voi_symbol: sp.Symbol):
        self.am = analysed.analyser_model
        self.file = str(analysed.path)
        self.voi = voi_symbol
        self.rates_used: dict = {}  # rate symbol -> state symbol, for derivatives used in equations

    def variable_symbol(self, variable: libcellml.Variable) -> sp.Symbol:
        av = self.am.analyserVariable(variable)
        if av is None:
            raise CellMLError(f"{self.file}: variable '{qname_of(variable)}' is not known to the analyser")
        return symbol(qname_of(av.variable()))

    def number(self, node) -> sp.Expr:
        try:
            return parse_number(node.value())
        except ValueError:
            raise CellMLError(f"{self.file}: a <cn> element holds '{node.value()}', which is not a number") from None

    def boolean(self, expr):
        """Relations used as numbers become 1/0, numbers used as conditions become != 0."""
        if _is_logical(expr):
            return expr
        return sp.Ne(expr, 0)

    def numeric(self, expr):
        if _is_logical(expr):
            if expr is sp.true:
                return sp.Integer(1)
            if expr is sp.false:
                return sp.Integer(0)
            return IfElse(expr, 1, 0)
        return expr

    def lift(self, node):
        t = node.type()
        left, right = node.leftChild(), node.rightChild()
        if t == A.CI:
            return self.variable_symbol(node.variable())
        if t == A.CN:
            return self.number(node)
        if t == A.PLUS:
            if right is None:
                return self.numeric(self.lift(left))
            return self.numeric(self.lift(left)) + self.numeric(self.lift(right))
        if t == A.MINUS:
            if right is None:
                return -self.numeric(self.lift(left))
            return self.numeric(self.lift(left)) - self.numeric(self.lift(right))
        if t == A.TIMES:
            return self.numeric(self.lift(left)) * self.numeric(self.lift(right))
        if t == A.DIVIDE:
            return self.numeric(self.lift(left)) / self.numeric(self.lift(right))
        if t == A.POWER:
            return power(self.numeric(self.lift(left)), self.numeric(self.lift(right)))
        if t == A.ROOT:
            kids = [k for k in (left, right) if k is not None]
            degree = [k for k in kids if k.type() == A.DEGREE]
            base = [k for k in kids if k.type() != A.DEGREE][0]
            n = self.lift(degree[0].leftChild()) if degree else sp.Integer(2)
            return self.numeric(self.lift(base)) ** (1 / n)
        if t == A.LOG:
            kids = [k for k in (left, right) if k is not None]
            base_nodes = [k for k in kids if k.type() == A.LOGBASE]
            arg = [k for k in kids if k.type() != A.LOGBASE][0]
            b = self.lift(base_nodes[0].leftChild()) if base_nodes else sp.Integer(10)
            return sp.log(self.numeric(self.lift(arg))) / sp.log(b)
        if t == A.DIFF:
            # a derivative used inside another equation: refer to the rate as a named intermediate
            target = right if right is not None and right.type() == A.CI else left
            state = self.variable_symbol(target.variable())
            rate = sp.Symbol(f"{state.name}'", real=True)
            self.rates_used[rate] = state
            return rate
        if t in (A.DEGREE, A.LOGBASE, A.BVAR):
            return self.lift(left)
        if t in _UNARY:
            arg = self.lift(left)
            return _UNARY[t](self.boolean(arg) if t == A.NOT else self.numeric(arg))
        if t in (A.MIN, A.MAX):
            a, b = self.numeric(self.lift(left)), self.numeric(self.lift(right))
            return IfElse(sp.Lt(a, b) if t == A.MIN else sp.Gt(a, b), a, b)
        if t == A.REM:
            return sp.Mod(self.numeric(self.lift(left)), self.numeric(self.lift(right)))
        if t in _RELATION:
            return _RELATION[t](self.numeric(self.lift(left)), self.numeric(self.lift(right)), evaluate=False)
        if t in _LOGIC:
            return _LOGIC[t](self.boolean(self.lift(left)), self.boolean(self.lift(right)))
        if t in (A.PIECEWISE, A.PIECE, A.OTHERWISE):
            pieces = []
            self._pieces(node, pieces)
            if not pieces or pieces[-1][1] is not sp.true:
                pieces.append((sp.nan, sp.true))  # no <otherwise>: NaN, as MathML leaves it undefined
            expr = pieces[-1][0]
            for value, cond in reversed(pieces[:-1]):
                expr = IfElse(cond, value, expr)
            return expr
        if t == A.TRUE:
            return sp.true
        if t == A.FALSE:
            return sp.false
        if t == A.E:
            return sp.E
        if t == A.PI:
            return sp.pi
        if t == A.INF:
            return sp.oo
        if t == A.NAN:
            return sp.nan
        raise UnsupportedModelError(
            f"{self.file}: MathML element '{libcellml.AnalyserEquationAst.typeAsString(t)}' is not supported"
        )

    def _pieces(self, node, out):
        if node is None:
            return
        t = node.type()
        if t == A.PIECEWISE:
            self._pieces(node.leftChild(), out)
            self._pieces(node.rightChild(), out)
        elif t == A.PIECE:
            out.append((self.numeric(self.lift(node.leftChild())), self.boolean(self.lift(node.rightChild()))))
        elif t == A.OTHERWISE:
            out.append((self.numeric(self.lift(node.leftChild())), sp.true))
        else:
            raise UnsupportedModelError(f"{self.file}: unexpected element inside <piecewise>")


def _initial_value(am_var, lifter: AstLifter, constants: dict, file: str) -> float | None:
    var = am_var.initialisingVariable() or am_var.variable()
    text = var.initialValue()
    if text == "":
        return None
    try:
        return float(text)
    except ValueError:
        pass
    # CellML 2.0: the initial value names a constant variable of the same component.
    ref = var.parent().variable(text)
    if ref is None:
        raise CellMLError(
            f"{file}: initial value '{text}' of '{qname_of(var)}' is neither a number nor a variable"
        )
    return constants.get(lifter.variable_symbol(ref))


def _equation_target(eq, lifter: AstLifter, file: str):
    ast = eq.ast()
    lhs, rhs = ast.leftChild(), ast.rightChild()
    if lhs.type() == A.DIFF:
        ci = lhs.rightChild() if lhs.rightChild() is not None and lhs.rightChild().type() == A.CI else lhs.leftChild()
        return "rate", lifter.variable_symbol(ci.variable()), lifter.lift(rhs)
    if lhs.type() == A.CI:
        return "value", lifter.variable_symbol(lhs.variable()), lifter.lift(rhs)
    if rhs.type() == A.CI:
        return "value", lifter.variable_symbol(rhs.variable()), lifter.lift(lhs)
    raise UnsupportedModelError(f"{file}: an equation is not in explicit form (variable = expression)")


def _solve_nla_system(index: int, equations, lifter: "AstLifter", file: str) -> list:
    """Explicit assignments for one algebraic loop (NLA system) found by libcellml's analyser.

    Linear loops (any size) are solved exactly (sympy LU); a nonlinear loop in
    one unknown becomes a :class:`~.functions.NlaSolveBase` call (Newton in the
    kernel, derivative by the implicit-function rule).  Nonlinear loops in
    several unknowns are not handled yet: the error names them.
    """
    unknowns, guesses, residuals = [], [], []
    for eq in equations:
        for j in range(eq.algebraicVariableCount()):
            v = eq.algebraicVariable(j).variable()
            sym = lifter.variable_symbol(v)
            if sym not in unknowns:
                unknowns.append(sym)
                try:
                    guesses.append(float(v.initialValue()))
                except ValueError:
                    guesses.append(0.0)
        ast = eq.ast()
        residuals.append(lifter.lift(ast.leftChild()) - lifter.lift(ast.rightChild()))
    names = ", ".join(s.name for s in unknowns)
    if len(unknowns) != len(residuals):
        raise UnsupportedModelError(
            f"{file}: algebraic loop {index} has {len(residuals)} equations in {len(unknowns)} unknowns ({names})")
    try:
        A, b = sp.linear_eq_to_matrix(residuals, unknowns)
        linear = not any(A.has(u) or b.has(u) for u in unknowns)
    except (sp.polys.polyerrors.PolynomialError, ValueError):
        linear = False
    if linear:
        if len(unknowns) == 1:
            solution = [b[0] / A[0, 0]]
        else:
            solution = list(A.LUsolve(b))
        return list(zip(unknowns, solution))
    if len(unknowns) == 1:
        return [(unknowns[0], nla_solver(index, unknowns[0], residuals[0], guesses[0]))]
    raise UnsupportedModelError(
        f"{file}: nonlinear algebraic loop in {len(unknowns)} unknowns ({names}); myoforge solves linear "
        "loops of any size and nonlinear loops in one unknown")


def _lift_equations(analysed: AnalysedModel):
    """Return (voi, states, constants, assignments, rates, var metadata)."""
    am = analysed.analyser_model
    file = str(analysed.path)
    voi_av = am.voi()
    voi = Var(qname_of(voi_av.variable()), voi_av.variable().units().name(), "voi") if voi_av is not None else Var("/t", "dimensionless", "voi")
    lifter = AstLifter(analysed, voi.symbol)

    constants: dict = {}
    meta: dict = {voi.symbol: voi}
    for i in range(am.constantCount()):
        av = am.constant(i)
        v = av.variable()
        val = _initial_value(av, lifter, constants, file)
        var = Var(qname_of(v), v.units().name() if v.units() else "", "constant", val)
        constants[var.symbol] = val
        meta[var.symbol] = var

    rates: dict = {}
    assignments = []
    nla: dict = {}
    for i in range(am.analyserEquationCount()):
        eq = am.analyserEquation(i)
        et = eq.type()
        if et == EQ.EXTERNAL:
            continue
        if et == EQ.NLA:
            nla.setdefault(eq.nlaSystemIndex(), []).append(eq)
            continue
        kind, target, expr = _equation_target(eq, lifter, file)
        if kind == "rate":
            rates[target] = expr
        else:
            assignments.append((target, expr))

    for index in sorted(nla):
        assignments += _solve_nla_system(index, nla[index], lifter, file)

    states = []
    for i in range(am.stateCount()):
        av = am.state(i)
        v = av.variable()
        sym = lifter.variable_symbol(v)
        states.append(Var(qname_of(av.variable()), v.units().name(), "state", None))
        meta[sym] = states[-1]
    for i in range(am.computedConstantCount()):
        v = am.computedConstant(i).variable()
        meta[symbol(qname_of(v))] = Var(qname_of(v), v.units().name(), "algebraic")
    for i in range(am.algebraicVariableCount()):
        v = am.algebraicVariable(i).variable()
        meta[symbol(qname_of(v))] = Var(qname_of(v), v.units().name(), "algebraic")
    for i in range(am.externalVariableCount()):
        v = am.externalVariable(i).variable()
        meta[symbol(qname_of(v))] = Var(qname_of(v), v.units().name(), "input")

    for rate_sym, state_sym in lifter.rates_used.items():
        # d(state)/dt used in another equation: compute it once, before its users (libcellml's own
        # generated code reads rates[j] before assigning it in such models).
        assignments.append((rate_sym, rates[state_sym]))
        rates[state_sym] = rate_sym
        meta[rate_sym] = Var(rate_sym.name, "", "algebraic")
    label = lambda s: s.name  # noqa: E731
    assignments = topological_sort(assignments, label)
    # Initial values of states, possibly referring to constants or computed constants.
    numeric = dict(constants)
    for sym, expr in assignments:
        if meta[sym].role == "algebraic" and expr.free_symbols <= numeric.keys():
            try:  # xreplace of its own symbols: one pass (subs with every constant took 11 s on Heijman 2011)
                numeric[sym] = float(expr.xreplace({s: numeric[s] for s in expr.free_symbols}))
            except (TypeError, ValueError):
                pass
    for k, var in enumerate(states):
        av = am.state(k)
        val = _initial_value(av, lifter, numeric, file)
        if val is None:
            raise CellMLError(
                f"{file}: variable '{var.name}' in component '{var.component}' is a state "
                "(it has an ODE) but has no initial value",
                [Issue("error", "state without initial value", file, var.component, var.name)],
            )
        states[k] = Var(var.qname, var.units, "state", val)
        meta[var.symbol] = states[k]
    missing = [s for s in states if s.symbol not in rates]
    if missing:
        raise CellMLError(f"{file}: no rate equation for states {', '.join(s.qname for s in missing)}")
    return voi, states, constants, assignments, [rates[s.symbol] for s in states], meta


def _time_only_definition(assignments, target, states, constants):
    """The model's own equation for ``target``, inlined, if it depends on time (and constants) only."""
    amap = dict(assignments)
    expr = amap[target]
    for s, e in reversed(dependency_order(assignments, [expr])):
        expr = expr.subs(s, e)
    if expr.free_symbols & {s.symbol for s in states}:
        return None
    return expr  # its constants are substituted once the parameters are known (lift_model)


ALL_PARAMETERS = "all"  # parameters=["all"]: keep every literal constant a run-time parameter


def lift_model(
    analysed: AnalysedModel,
    inputs=(),
    parameters=(),
    outputs=(),
    name: str | None = None,
    roles=None,
) -> ModelIR:
    """Stage 2 of the chain: the IR of an analysed model (:func:`.frontend.front_end`) with these roles.

    ``parameters`` may hold ``"all"``: every literal constant (not an input)
    stays a parameter, settable at run time without recompiling.

    ``inputs`` are supplied from outside at run time (their own equation, if
    it depends on time only, is kept as the built-in default, e.g. a model's
    stimulus); ``parameters`` are constants kept symbolic; ``outputs`` are
    algebraic variables the ``outputs`` kernel computes.  Names are
    ``component/variable``.  The front end must have been given the same
    ``inputs`` (it analyses the model again with them as external variables
    when the model cannot be analysed without).

    ``roles`` (a dict or ``[(source, dict), ...]``, see :mod:`.roles`) name the
    variables the tissue runtimes couple to; a stimulus role becomes an input
    and a capacitance role a parameter if they are not already."""
    if not isinstance(analysed, AnalysedModel):
        raise TypeError(f"lift_model takes the front end's AnalysedModel (frontend.front_end(path, inputs)), "
                        f"not {type(analysed).__name__}")
    externalised = bool(analysed.externals)
    file = str(analysed.path)
    voi, states, constants, assignments, rates, meta = _lift_equations(analysed)
    from .roles import resolve

    resolved, role_notes = resolve(analysed, roles, analysed.text)
    inputs, parameters = list(inputs), list(parameters)
    given = {"input": {_canonical(analysed, q) for q in inputs},
             "parameter": {_canonical(analysed, q) for q in parameters if q != ALL_PARAMETERS}}
    for role, r in list(resolved.items()):
        problem = _role_problem(role, _canonical(analysed, r.name), meta, voi, given, assignments, states, constants)
        if problem is None:
            continue
        message = f"role {role} (from {r.source}) is {r.name}, {problem}"
        if r.source.startswith("oxmeta:"):  # a file's annotation that does not fit is ignored, and said so
            role_notes.append(message + "; the annotation is ignored")
            del resolved[role]
        else:
            raise CellMLError(f"{file}: {message}")
    for role, listed, kind in (("stimulus", inputs, "input"), ("capacitance", parameters, "parameter")):
        r = resolved.get(role)
        if r is not None and _canonical(analysed, r.name) not in given[kind]:
            listed.append(r.name)

    input_vars, defaults = [], []
    for q in inputs:
        sym = _canonical(analysed, q)
        var = meta[sym]
        default_value, builtin = 0.0, None
        if var.role == "state":
            raise CellMLError(f"{file}: '{q}' is a state variable; it cannot be an input here")
        if var.role == "constant":
            default_value = constants.pop(sym)
        elif not externalised and var.role == "algebraic":
            builtin = _time_only_definition(assignments, sym, states, constants)
            assignments = [(s, e) for s, e in assignments if s != sym]
        input_vars.append(Var(var.qname, var.units, "input", default_value))
        meta[sym] = input_vars[-1]
        defaults.append(builtin)

    param_vars = []
    if ALL_PARAMETERS in parameters:
        # every literal constant left (not an input) becomes a parameter, the explicitly named ones first
        named = [q for q in parameters if q != ALL_PARAMETERS]
        seen = {_canonical(analysed, q) for q in named}
        parameters = named + [meta[s].qname for s, v in constants.items() if v is not None and s not in seen]
    for q in parameters:
        sym = _canonical(analysed, q)
        var = meta.get(sym)
        if var is None or var.role != "constant":
            role = var.role if var else "unknown"
            raise CellMLError(
                f"{file}: '{q}' cannot be a parameter: it is a {role} variable, not a constant "
                "with an initial value"
            )
        param_vars.append(Var(var.qname, var.units, "parameter", var.value))
        meta[sym] = param_vars[-1]
        del constants[sym]

    # the constants of the built-in input equations, now that the parameters are taken out of them: a
    # parameter stays a symbol there (a stimulus amplitude set at run time acts on the built-in stimulus)
    known = {k: v for k, v in constants.items() if v is not None}
    defaults = [None if d is None else d.subs(known) for d in defaults]

    output_vars = []
    defined = {s for s, _ in assignments}
    if not states and not outputs:
        # an algebraic model: its algebraic variables are its only results
        outputs = [meta[s].qname for s, _ in assignments]
    for q in outputs:
        sym = _canonical(analysed, q)
        var = meta.get(sym)
        if sym not in defined:
            role = var.role if var else "unknown"
            raise CellMLError(f"{file}: '{q}' cannot be an output: it is a {role} variable, not an algebraic one")
        output_vars.append(Var(var.qname, var.units, "output"))

    undefined = [meta[s].qname for s, v in constants.items() if v is None]
    if undefined:
        raise CellMLError(f"{file}: constants without a value: {', '.join(undefined)}")
    role_table, role_candidates = _role_table(analysed, resolved, meta, voi, states, param_vars, input_vars,
                                              constants, assignments)

    return ModelIR(
        name=name or analysed.model.name(),
        source=file,
        voi=voi,
        states=tuple(states),
        parameters=tuple(param_vars),
        inputs=tuple(input_vars),
        outputs=tuple(output_vars),
        assignments=tuple(assignments),
        rates=tuple(rates),
        constants=constants,
        variables=meta,
        input_defaults=tuple(defaults),
        passes_run=("lift",),
        warnings=tuple(str(w) for w in analysed.warnings),
        roles=role_table,
        role_candidates=role_candidates,
        role_notes=tuple(role_notes),
    )


def _state_free(assignments, states) -> set:
    """The algebraic symbols whose definitions, followed back, reach no state (assignments in order)."""
    tainted = {v.symbol for v in states}
    free = set()
    for sym, expr in assignments:
        if expr.free_symbols & tainted:
            tainted.add(sym)
        else:
            free.add(sym)
    return free


def _role_problem(role, sym, meta, voi, given, assignments, states, constants):
    """Why variable ``sym`` cannot play ``role`` (None: it can)."""
    from .roles import ROLE_KINDS

    var = meta[sym]
    want = ROLE_KINDS[role].kind
    if want == "voi":
        return None if sym == voi.symbol else f"a {var.role} variable; it must be the variable of integration"
    if want == "state":
        return None if var.role == "state" else f"a {var.role} variable; it must be a state"
    if want == "parameter":
        return None if var.role == "constant" or sym in given["parameter"] else \
            f"a {var.role} variable; it must be a constant"
    # input: a constant, or an algebraic variable defined by time alone (its equation is the default)
    if sym in given["input"] or var.role == "constant":
        return None
    if var.role == "algebraic" and _time_only_definition(assignments, sym, states, constants) is not None:
        return None
    return f"a {var.role} variable that depends on the state; a stimulus must be a constant or a function of time"


def _role_table(analysed, resolved, meta, voi, states, params, inputs, constants, assignments):
    """The IR's roles {role: {...}} (names as the IR knows them, kind, index, units, factor, source) and,
    for each role not given, the candidates [(name, units)] whose units convert."""
    from .roles import ROLE_KINDS, candidates, conversion

    file = str(analysed.path)
    lists = {"state": states, "parameter": params, "input": inputs, "voi": [voi]}
    table = {}
    for role, r in resolved.items():
        want = ROLE_KINDS[role].kind
        var = meta[_canonical(analysed, r.name)]
        names = [v.qname for v in lists[want]]
        if var.qname not in names:
            raise CellMLError(f"{file}: role {role} (from {r.source}) is {r.name}, a {var.role} variable; "
                              f"it must be {'the variable of integration' if want == 'voi' else 'a ' + want}")
        # the IR's symbol is the analyser's variable of the equivalence set: its units, not the given one's
        canonical = find_variable(analysed.model, var.qname, file)
        rt, factor = conversion(analysed.model, canonical, role)
        if rt is None and ROLE_KINDS[role].required_units:
            raise CellMLError(f"{file}: role {role} (from {r.source}) is {r.name}, stored as {var.qname} in "
                              f"'{var.units}', which does not convert to {' or '.join(ROLE_KINDS[role].units)}")
        table[role] = {"name": var.qname, "given": r.name, "kind": want, "units": var.units,
                       "runtime_units": rt, "factor": factor, "source": r.source}
    if "time" not in table and voi.qname != "/t":
        var = find_variable(analysed.model, voi.qname, file)
        rt, factor = conversion(analysed.model, var, "time")
        if rt is not None:
            table["time"] = {"name": voi.qname, "given": voi.qname, "kind": "voi", "units": voi.units,
                             "runtime_units": rt, "factor": factor, "source": "the variable of integration"}
    pools = role_pools(states, inputs, params, constants, assignments, meta)
    missing = {role: candidates(analysed, role, pool)[:20] for role, pool in pools.items() if role not in table}
    return table, missing


def role_pools(states, inputs, params, constants, assignments, meta) -> dict:
    """The variables that may play each role the fibre needs, by the test :func:`_role_problem` applies: a
    state for the voltage; an input, a constant or an algebraic variable whose definition reaches no state
    for the stimulus; a parameter or a constant for the capacitance.  The IR's candidate lists and
    ``myoforge info`` both come from here (units are filtered afterwards, by :func:`.roles.candidates`)."""
    free = _state_free(assignments, states)
    consts = [meta[s].qname for s in constants]
    return {"voltage": [v.qname for v in states],
            "stimulus": [v.qname for v in inputs] + [meta[s].qname for s, _ in assignments if s in free] + consts,
            "capacitance": [v.qname for v in params] + consts}


def _canonical(analysed: AnalysedModel, qname: str) -> sp.Symbol:
    var = find_variable(analysed.model, qname, str(analysed.path))
    av = analysed.analyser_model.analyserVariable(var)
    if av is None:
        raise CellMLError(f"{analysed.path}: variable '{qname}' is not used by the model's equations")
    return symbol(qname_of(av.variable()))
