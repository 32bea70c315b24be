"""A static sparse LU factorisation of the Newton matrix I - gamma*J.

The Jacobian's pattern is known at code-generation time, so the
factorisation of ``A = I - gamma*J`` can be planned once: a pivot order that
keeps the fill small, the pattern of L+U with fill-in, and the exact list of
eliminations.  The C printer turns the plan into straight-line code (no
index arrays, no branches), which gcc vectorises over the cells of a batch.

There is no numerical pivoting: the pivots are the diagonal entries in the
planned order.  For the Newton matrix of an implicit step that is the usual
choice (``A -> I`` as ``gamma -> 0``, and each state's own decay rate sits on
the diagonal); a zero or non-finite pivot shows up as a non-finite Newton
update, which the integrator treats as a failed step and retries with a
smaller one.

The plan: ``order[k]`` is the state eliminated at step ``k``.  ``slots`` are
the (row, column) positions of L+U in state indices, one stored value each;
``jac_slot[k]`` is the slot of Jacobian entry ``k`` and ``diag_slot[i]`` that
of ``(i, i)``.  Stored after factorisation: the multipliers of L (unit
diagonal implied), U above the diagonal, and ``1/U[i, i]`` on the diagonal.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SparseLU:
    order: tuple[int, ...]
    slots: tuple[tuple[int, int], ...]
    jac_slot: tuple[int, ...]
    diag_slot: tuple[int, ...]

    @property
    def nnz(self) -> int:
        return len(self.slots)

    def slot_map(self) -> dict:
        return {rc: s for s, rc in enumerate(self.slots)}

    def steps(self):
        """Per pivot position k: (pivot state, [rows below], [columns right]) in state indices."""
        pos = {s: k for k, s in enumerate(self.order)}
        below: dict = {s: [] for s in self.order}
        right: dict = {s: [] for s in self.order}
        for r, c in self.slots:
            if pos[r] > pos[c]:
                below[c].append(r)
            elif pos[r] < pos[c]:
                right[r].append(c)
        for s in self.order:
            below[s].sort(key=pos.get)
            right[s].sort(key=pos.get)
        return [(s, below[s], right[s]) for s in self.order]

    def flops(self) -> int:
        """Multiply-adds of one factorisation (divisions counted as one)."""
        return sum(len(b) + len(b) * len(r) + 1 for _, b, r in self.steps())


def symbolic_fill(n: int, pattern: set, order) -> set:
    """The pattern of L+U (pairs of state indices) when eliminating in ``order``."""
    pos = {s: k for k, s in enumerate(order)}
    rows: dict = {i: set() for i in range(n)}  # row -> columns present
    cols: dict = {j: set() for j in range(n)}  # column -> rows present
    for r, c in pattern:
        rows[r].add(c)
        cols[c].add(r)
    for k in order:
        lower = [i for i in cols[k] if pos[i] > pos[k]]
        upper = [j for j in rows[k] if pos[j] > pos[k]]
        for i in lower:
            for j in upper:
                if j not in rows[i]:
                    rows[i].add(j)
                    cols[j].add(i)
    return {(r, c) for r in range(n) for c in rows[r]}


def minimum_degree_order(n: int, pattern: set) -> list:
    """Greedy minimum degree on the graph of A + A^T (ties by index, so deterministic)."""
    adj = {i: set() for i in range(n)}
    for r, c in pattern:
        if r != c:
            adj[r].add(c)
            adj[c].add(r)
    order = []
    alive = set(range(n))
    while alive:
        v = min(alive, key=lambda i: (len(adj[i]), i))
        nbrs = adj[v]
        for a in nbrs:
            adj[a] |= nbrs - {a}
            adj[a].discard(v)
        alive.discard(v)
        order.append(v)
        del adj[v]
    return order


def plan_lu(n: int, rows, cols) -> SparseLU:
    pattern = set(zip(rows, cols)) | {(i, i) for i in range(n)}
    best = None
    for order in (list(range(n)), minimum_degree_order(n, pattern)):
        fill = symbolic_fill(n, pattern, order)
        if best is None or len(fill) < len(best[1]):
            best = (order, fill)
    order, fill = best
    slots = tuple(sorted(fill))
    index = {rc: s for s, rc in enumerate(slots)}
    return SparseLU(
        order=tuple(order),
        slots=slots,
        jac_slot=tuple(index[rc] for rc in zip(rows, cols)),
        diag_slot=tuple(index[(i, i)] for i in range(n)),
    )


def plan_sparse_lu(ir):
    """IR pass: attach the LU plan of I - gamma*J (needs ``build_jacobian``)."""
    if ir.jacobian is None:
        return ir
    return ir.replace(lu=plan_lu(ir.n_states, ir.jacobian.rows, ir.jacobian.cols))
