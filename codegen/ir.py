"""The sympy intermediate representation of a cell model.

A model is a list of *assignments* (intermediate variables, in dependency
order), one *rate* expression per state, and metadata.  Every symbol is named
``component/variable`` and described by a :class:`Var` (units, role, initial
or default value).  Passes take a :class:`ModelIR` and return a new one; they
never mutate their input.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import sympy as sp

ROLES = ("voi", "state", "parameter", "input", "output", "algebraic", "constant")


@dataclass(frozen=True)
class Var:
    """Metadata of one model variable."""

    qname: str
    units: str
    role: str
    value: float | None = None  # initial value (state), default (parameter/input)

    @property
    def symbol(self) -> sp.Symbol:
        return sp.Symbol(self.qname, real=True)

    @property
    def component(self) -> str:
        return self.qname.rsplit("/", 1)[0]

    @property
    def name(self) -> str:
        return self.qname.rsplit("/", 1)[1]


@dataclass(frozen=True)
class Jacobian:
    """Sparse analytic Jacobian df/dy in CSR order.

    ``derivatives`` are extra assignments (d a_k / d y_j of intermediates by
    the chain rule); ``values[k]`` is the entry at row ``rows[k]``, column
    ``cols[k]``; entries are sorted by row, then column.
    """

    derivatives: tuple[tuple[sp.Symbol, sp.Expr], ...]
    rows: tuple[int, ...]
    cols: tuple[int, ...]
    values: tuple[sp.Expr, ...]
    # df/dp of the declared parameters, by the same chain rule: entry k is d rate[p_rows[k]] / d parameter
    # p_cols[k]; sorted by parameter, then row (CSC over the parameters)
    p_rows: tuple[int, ...] = ()
    p_cols: tuple[int, ...] = ()
    p_values: tuple[sp.Expr, ...] = ()
    # d output / d (states, parameters): column j < n_states is state j, n_states + k parameter k;
    # sorted by output, then column (CSR over the outputs)
    out_rows: tuple[int, ...] = ()
    out_cols: tuple[int, ...] = ()
    out_values: tuple[sp.Expr, ...] = ()

    @property
    def nnz(self) -> int:
        return len(self.values)

    @property
    def p_nnz(self) -> int:
        return len(self.p_values)

    @property
    def out_nnz(self) -> int:
        return len(self.out_values)

    def with_values(self, values, p_values, out_values, derivatives=()) -> "Jacobian":
        return dataclasses.replace(self, derivatives=tuple(derivatives), values=tuple(values),
                                   p_values=tuple(p_values), out_values=tuple(out_values))

    @staticmethod
    def pointers(keys, n: int) -> list[int]:
        """CSR/CSC pointers of length n + 1 for entries grouped by ``keys`` (sorted)."""
        ptr = [0] * (n + 1)
        for r in keys:
            ptr[r + 1] += 1
        for i in range(n):
            ptr[i + 1] += ptr[i]
        return ptr

    def indptr(self, n: int) -> list[int]:
        return self.pointers(self.rows, n)


@dataclass(frozen=True)
class ModelIR:
    """Everything the printers need to emit kernels for one model."""

    name: str
    source: str
    voi: Var
    states: tuple[Var, ...]
    parameters: tuple[Var, ...]
    inputs: tuple[Var, ...]
    outputs: tuple[Var, ...]
    assignments: tuple[tuple[sp.Symbol, sp.Expr], ...]
    rates: tuple[sp.Expr, ...]
    constants: dict = field(default_factory=dict)  # Symbol -> float, folded by fold_constants
    variables: dict = field(default_factory=dict)  # Symbol -> Var for every named symbol
    input_defaults: tuple = ()  # per input: sympy expr in t/parameters (built-in stimulus) or None
    jacobian: Jacobian | None = None
    lu: object | None = None  # passes.sparse_lu.SparseLU: the plan of I - gamma*J's factorisation
    breakpoints: tuple = ()  # finite time breakpoints: sympy expressions in the parameters
    periodic_breakpoints: tuple = ()  # (offset, period) expression pairs: offset + k*period for all k
    breakpoint_owners: tuple = ()  # per finite breakpoint: -1 (the model's equations) or the input's index
    periodic_owners: tuple = ()  # the same per periodic family
    unrecognised_switches: tuple = ()  # messages: switches in time the integrators cannot cut at
    cse: tuple[tuple[sp.Symbol, sp.Expr], ...] | None = None  # joint CSE replacements, if run
    passes_run: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()  # repairs and libcellml warnings, as text
    roles: dict = field(default_factory=dict)  # role -> {name, kind, index, units, runtime_units, factor, source}
    role_candidates: dict = field(default_factory=dict)  # role not given -> [(name, units)] that would convert
    role_notes: tuple[str, ...] = ()  # file annotations that could not be used as roles, and why

    def replace(self, **changes) -> "ModelIR":
        return dataclasses.replace(self, **changes)

    @property
    def state_symbols(self) -> list[sp.Symbol]:
        return [v.symbol for v in self.states]

    @property
    def n_states(self) -> int:
        return len(self.states)

    def assignment_map(self) -> dict:
        return dict(self.assignments)


def dependency_order(assignments, roots) -> list:
    """Return the assignments needed by ``roots`` (expressions), in order."""
    defined = {s: i for i, (s, _) in enumerate(assignments)}
    needed: set[int] = set()
    stack = []
    for e in roots:
        stack.extend(e.free_symbols)
    while stack:
        s = stack.pop()
        i = defined.get(s)
        if i is None or i in needed:
            continue
        needed.add(i)
        stack.extend(assignments[i][1].free_symbols)
    return [assignments[i] for i in sorted(needed)]


def topological_sort(assignments, label=str) -> list:
    """Order assignments so each symbol is defined before it is used."""
    defined = {s: e for s, e in assignments}
    order: list = []
    state: dict = {}

    for root, _ in assignments:
        if root in state:
            continue
        stack = [(root, iter(sorted(defined[root].free_symbols & defined.keys(), key=str)))]
        state[root] = 1
        while stack:
            sym, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                state[sym] = 2
                order.append((sym, defined[sym]))
            elif state.get(nxt) == 1:
                cycle = [label(s) for s, _ in stack] + [label(nxt)]
                from .errors import UnsupportedModelError

                raise UnsupportedModelError(
                    "algebraic loop among variables: " + " -> ".join(cycle)
                )
            elif nxt not in state:
                state[nxt] = 1
                stack.append((nxt, iter(sorted(defined[nxt].free_symbols & defined.keys(), key=str))))
    return order
